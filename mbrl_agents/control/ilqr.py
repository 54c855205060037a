"""iLQR / DDP-style trajectory optimisation with control limits, batched over independent problems.

Notation: ``x0 (..., n)``, ``U (..., T, m)``, ``X (..., T+1, n)``, gains ``K (..., T, m, n)``,
feed-forward ``k (..., T, m)``; ``...`` are independent problems solved in one call, each with its
own regularisation, line search and convergence.

One iteration: linearise the dynamics and quadratise the cost along the current trajectory
(:mod:`mbrl_agents.control.derivatives`, all time steps in one call), run the backward pass
(Gauss-Newton iLQR: the dynamics' second derivatives are dropped), then a forward pass with a
backtracking line search on the expected improvement, all step sizes rolled out in one batch.

Backward pass, from ``V_x = phi_x(x_T)``, ``V_xx = phi_xx(x_T)``::

    Q_x  = l_x  + A^T V_x            Q_u  = l_u  + B^T V_x
    Q_xx = l_xx + A^T V_xx A         Q_uu = l_uu + B^T V_xx B       Q_ux = l_ux + B^T V_xx A
    k, K = argmin_du 1/2 du^T (Q_uu + mu I) du + du^T (Q_u + Q_ux dx)    within the control box
    V_x  = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K

Control limits: box-DDP (Tassa, Mansard & Todorov, ICRA 2014). ``k`` solves the box-constrained
QP for the step ``du`` in ``[u_min - u_t, u_max - u_t]`` by projected Newton (closed form for one
action dimension); the rows of ``K`` of clamped dimensions are zero, the free rows are
``-Q_uu,ff^-1 Q_ux,f``. Chosen over clamping the unconstrained solution because clamping breaks
the quadratic model exactly where a swing-up lives (at the torque limit) and stalls the line
search; box-DDP keeps the expected-improvement test valid.

Regularisation (Levenberg-Marquardt on ``Q_uu``): ``mu`` rises by the factor ``delta`` (itself
growing) when ``Q_uu + mu I`` is not positive definite on the free set or no step size is
accepted, and falls after every accepted step; a problem whose ``mu`` exceeds ``mu_max`` stops.
Convergence: relative cost change below ``tol`` after an accepted step, or an expected
improvement below ``tol`` times the cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from mbrl_agents.control.derivatives import Method, linearize, quadratize, quadratize_final
from mbrl_agents.control.rollout import rollout, trajectory_cost
from mbrl_agents.types import Dynamics, FinalCost, PlanResult, StepCost

Bound = float | Sequence[float] | Tensor | None


@dataclass(frozen=True)
class ILQRConfig:
    """Settings of :func:`ilqr`."""

    max_iterations: int = 100
    """Iterations at most (each: derivatives, backward pass, line search)."""
    tol: float = 1e-6
    """Relative cost change (or expected improvement) below which a problem has converged."""
    u_min: Bound = None
    """Lower control bound, scalar or ``(m,)`` (None: unbounded)."""
    u_max: Bound = None
    """Upper control bound, scalar or ``(m,)`` (None: unbounded)."""
    mu_init: float = 0.0
    """Initial regularisation of Q_uu (0: plain Newton steps, exact in one iteration on LQ)."""
    mu_min: float = 1e-6
    """Smallest nonzero regularisation; below it mu is set to 0."""
    mu_max: float = 1e10
    """A problem whose regularisation would exceed this stops (reported as not converged)."""
    delta0: float = 2.0
    """Base factor of the regularisation schedule."""
    alphas: tuple[float, ...] = tuple(10.0 ** (-3.0 * i / 10) for i in range(11))
    """Line-search step sizes, tried all at once; the largest accepted one wins."""
    min_ratio: float = 1e-4
    """Accept a step when actual / expected improvement exceeds this (Armijo-like)."""
    derivatives: Method = "autograd"
    """How to differentiate dynamics and cost: ``autograd``, ``func`` or ``fd``."""
    box_qp_iterations: int = 20
    """Projected-Newton iterations of the box QP (two or more action dims)."""
    final_gains: bool = True
    """Recompute K, k at the returned trajectory (else they belong to the last linearisation)."""
    convexify: bool = False
    """Project each step's cost Hessian in ``z = (x, u)`` and the final cost's onto the positive
    semi-definite cone (eigenvalues clipped at 0) before the backward pass. With Gauss-Newton
    dynamics ``V_xx`` then stays PSD and ``Q_uu >= l_uu``, so a cost that is concave somewhere
    (a Gaussian-bump reward, ``-w exp(-r^2)`` beyond ``|r| > 1/sqrt(2)``) can no longer drive
    ``Q_uu`` indefinite or to the edge of singularity, where the gains blow up backwards in time
    and every iteration's step is rejected; the price is Newton's curvature where the cost is
    concave."""

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if not self.alphas or any(not (0 < a <= 1) for a in self.alphas):
            raise ValueError("alphas must be a non-empty sequence in (0, 1]")
        if not (self.tol > 0 and self.delta0 > 1 and self.mu_init >= 0 and self.mu_max > 0):
            raise ValueError("need tol > 0, delta0 > 1, mu_init >= 0, mu_max > 0")


def _bounds(config: ILQRConfig, m: int, like: Tensor) -> tuple[Tensor | None, Tensor | None]:
    def conv(b: Bound, name: str) -> Tensor | None:
        if b is None:
            return None
        t = torch.as_tensor(b, dtype=like.dtype, device=like.device)
        if t.numel() not in (1, m):
            raise ValueError(f"{name} must be a scalar or have {m} entries (one per action), got {t.numel()}")
        t = t.reshape(-1).expand(m).clone()
        if not torch.isfinite(t).all() and not torch.isinf(t).all():
            raise ValueError(f"{name} must be finite (or None), got {t.tolist()}")
        return t

    lo, hi = conv(config.u_min, "u_min"), conv(config.u_max, "u_max")
    if lo is not None and hi is not None and bool((lo > hi).any()):
        raise ValueError(f"u_min {lo.tolist()} exceeds u_max {hi.tolist()}")
    return lo, hi


def _clip(U: Tensor, lo: Tensor | None, hi: Tensor | None) -> Tensor:
    if lo is None and hi is None:
        return U
    return torch.clamp(U, min=lo, max=hi)


def _psd_part(H: Tensor) -> Tensor:
    """The nearest positive semi-definite matrices (Frobenius norm) to symmetric ``H (..., d, d)``:
    the eigen-decomposition with negative eigenvalues set to 0."""
    H = 0.5 * (H + H.transpose(-1, -2))
    w, V = torch.linalg.eigh(H)
    return (V * w.clamp_min(0.0)[..., None, :]) @ V.transpose(-1, -2)


#: A matrix counts as positive definite when its smallest eigenvalue (or squared Cholesky pivot)
#: exceeds this share of its largest diagonal entry: nearer to singular, solving with it is noise
#: (or raises), and the gains it gives blow up.
PD_RTOL = 1e-12


def _positive_definite(H: np.ndarray) -> np.ndarray:
    """Whether each matrix of ``H (..., m, m)`` is (numerically) positive definite: ``(...)`` bool."""
    finite = np.isfinite(H).all(axis=(-1, -2))
    H = np.where(finite[..., None, None], H, np.eye(H.shape[-1], dtype=H.dtype))
    floor = PD_RTOL * np.abs(np.diagonal(H, axis1=-2, axis2=-1)).max(-1)
    try:
        pivots = np.diagonal(np.linalg.cholesky(H), axis1=-2, axis2=-1)
        return finite & ((pivots * pivots).min(-1) > floor)
    except np.linalg.LinAlgError:
        return finite & (np.linalg.eigvalsh(H)[..., 0] > floor)


def _solve_pd(H: np.ndarray, ok: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``H^-1 rhs`` for ``H (..., m, m)``, ``rhs (..., m, k)``; identity where ``ok (...)`` is False."""
    eye = np.eye(H.shape[-1], dtype=H.dtype)
    return np.linalg.solve(np.where(ok[..., None, None], H, eye), rhs)


def _box_qp(
    H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray, iterations: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NumPy core of :func:`box_qp` (same arguments and results, as arrays)."""
    m = g.shape[-1]
    if m == 1:
        h = H[..., 0, 0]
        ok = h > 0
        x = np.clip(-g[..., 0] / np.where(ok, h, 1.0), lower[..., 0], upper[..., 0])[..., None]
        return x, (x > lower) & (x < upper), ok
    eye = np.eye(m, dtype=g.dtype)
    # fast path, the common case in MPC: the unconstrained Newton step is inside the box
    ok0 = _positive_definite(H)
    x_free = -_solve_pd(H, ok0, g[..., None])[..., 0]
    inside = ((x_free > lower) & (x_free < upper)).all(-1) & ok0
    if bool(inside.all()):
        return x_free, np.ones(g.shape, dtype=bool), ok0
    x = np.clip(np.zeros_like(g), lower, upper)
    steps = (0.5 ** np.arange(12, dtype=g.dtype)).reshape(-1, *([1] * x.ndim))
    ok = np.ones(g.shape[:-1], dtype=bool)
    free = np.ones(g.shape, dtype=bool)

    def value(v: np.ndarray) -> np.ndarray:
        return 0.5 * np.einsum("...i,...ij,...j->...", v, H, v) + (g * v).sum(-1)

    for _ in range(iterations):
        grad = g + (H @ x[..., None])[..., 0]
        free = ~(((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0)))
        Hf = np.where(free[..., :, None] & free[..., None, :], H, eye)
        ok = _positive_definite(Hf)
        gf = np.where(free, grad, 0.0)
        if bool((np.abs(gf).max(-1) < 1e-12).all()):
            break
        d = -_solve_pd(Hf, ok, gf[..., None])[..., 0]
        d = np.where(free & ok[..., None], d, 0.0)
        cand = np.clip(x[None] + steps * d[None], lower, upper)
        accept = value(cand) <= value(x) + 0.1 * (grad * (cand - x)).sum(-1)
        first = np.argmax(accept, axis=0)  # the largest accepted step
        chosen = np.take_along_axis(cand, first[None, ..., None], axis=0)[0]
        x = np.where(accept.any(axis=0)[..., None], chosen, x)
    return x, free, ok


def box_qp(
    H: Tensor, g: Tensor, lower: Tensor, upper: Tensor, iterations: int = 20
) -> tuple[Tensor, Tensor, Tensor]:
    """Solves ``min 1/2 x^T H x + g^T x`` s.t. ``lower <= x <= upper`` by projected Newton.

    Args:
        H: ``(..., m, m)`` symmetric matrices.
        g: ``(..., m)`` linear terms.
        lower: ``(..., m)`` lower bounds (may be -inf).
        upper: ``(..., m)`` upper bounds (may be +inf).
        iterations: Newton iterations at most.

    Returns:
        ``(x (..., m), free (..., m) bool, ok (...) bool)``: the solution, which dimensions are
        not clamped at a bound, and whether the free block of H was positive definite.
    """
    lower, upper = torch.broadcast_tensors(lower, upper, g)[:2]
    x, free, ok = _box_qp(_np(H), _np(g), _np(lower), _np(upper), iterations)
    return _tensor(x, g.device), _tensor(free, g.device), _tensor(ok, g.device)


def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _tensor(a: np.ndarray, device: torch.device) -> Tensor:
    """A C-contiguous copy of ``a`` (any shape, 0-d included) as a tensor on ``device``."""
    return torch.from_numpy(np.array(a, order="C", copy=True)).to(device)


@dataclass
class _Backward:
    """One backward pass: the local feedback law and the expected improvement of its step."""

    K: Tensor
    """``(..., T, m, n)`` feedback gains (zero rows in clamped action dims)."""
    k: Tensor
    """``(..., T, m)`` feed-forward steps."""
    dV1: Tensor
    """``(...)`` first-order term of the expected cost change, ``sum_t k_t^T Q_u,t``."""
    dV2: Tensor
    """``(...)`` second-order term, ``1/2 sum_t k_t^T Q_uu,t k_t``."""
    ok: Tensor
    """``(...)`` bool: ``Q_uu + mu I`` was positive definite (on the free set) at every step."""


def _backward(
    dynamics: Dynamics, cost: StepCost, final_cost: FinalCost | None, X: Tensor, U: Tensor, mu: Tensor,
    lo: Tensor | None, hi: Tensor | None, config: ILQRConfig,
) -> _Backward:
    """Derivatives along ``(X, U)`` and the box-DDP backward recursion (module docstring).

    Args:
        dynamics, cost, final_cost: as in :func:`ilqr`.
        X: ``(..., T+1, n)`` nominal states.
        U: ``(..., T, m)`` nominal actions.
        mu: ``(...)`` regularisation of ``Q_uu``, per problem.
        lo, hi: ``(m,)`` control bounds or None.
        config: solver settings (derivative method, box-QP iterations).

    Returns:
        The gains, feed-forward steps and expected improvement, on ``X``'s device.
    """
    # The derivatives come in one batched torch call; the recursion over t is inherently
    # sequential and, at model-based-RL sizes, pure per-op overhead, so it runs in NumPy (about
    # 1 us per small op against torch's 5-10 us), in the joint variable z = (x, u) so that one
    # step costs few ops. Results go back to the caller's device.
    n, m, T = X.shape[-1], U.shape[-1], U.shape[-2]
    lin = linearize(dynamics, X[..., :-1, :], U, config.derivatives)
    quad = quadratize(cost, X[..., :-1, :], U, config.derivatives)
    batch = tuple(U.shape[:-2])
    if final_cost is not None:
        Vx_t, Vxx_t = quadratize_final(final_cost, X[..., -1, :], config.derivatives)
        if config.convexify:
            Vxx_t = _psd_part(Vxx_t)
        Vx, Vxx = _np(Vx_t), _np(Vxx_t)
    else:
        Vx = np.zeros((*batch, n), dtype=_np(X).dtype)
        Vxx = np.zeros((*batch, n, n), dtype=Vx.dtype)
    top = torch.cat((quad.l_xx, quad.l_ux.transpose(-1, -2)), dim=-1)
    l_zz_t = torch.cat((top, torch.cat((quad.l_ux, quad.l_uu), dim=-1)), dim=-2)  # (..., T, n+m, n+m)
    if config.convexify:
        l_zz_t = _psd_part(l_zz_t)
    # time first, so that each step reads a contiguous block
    F = np.ascontiguousarray(np.moveaxis(_np(torch.cat((lin.A, lin.B), dim=-1)), -3, 0))  # (T, ..., n, n+m)
    FT = np.ascontiguousarray(np.swapaxes(F, -1, -2))
    l_z = np.ascontiguousarray(np.moveaxis(_np(torch.cat((quad.l_x, quad.l_u), dim=-1)), -2, 0))
    l_zz = np.ascontiguousarray(np.moveaxis(_np(l_zz_t), -3, 0))
    dtype = F.dtype
    eye_m = np.eye(m, dtype=dtype)
    eye_n = np.broadcast_to(np.eye(n, dtype=dtype), (*batch, n, n))
    reg = _np(mu)[..., None, None] * eye_m
    bounded = lo is not None or hi is not None
    if bounded:
        Un = np.moveaxis(_np(U), -2, 0)  # (T, ..., m)
        lower = Un * 0 - np.inf if lo is None else _np(lo) - Un
        upper = Un * 0 + np.inf if hi is None else _np(hi) - Un
    K = np.empty((T, *batch, m, n), dtype=dtype)
    k = np.empty((T, *batch, m), dtype=dtype)
    ok = np.ones(batch, dtype=bool)
    Qu_all = np.empty((T, *batch, m), dtype=dtype)
    Quuk_all = np.empty((T, *batch, m), dtype=dtype)
    reg1 = reg[..., 0, 0]  # (...): mu, for one action dim
    for t in range(T - 1, -1, -1):
        FTt = FT[t]
        Qz = l_z[t] + (FTt @ Vx[..., None])[..., 0]
        Qzz = l_zz[t] + FTt @ (Vxx @ F[t])
        Qu, Qux = Qz[..., n:], Qzz[..., n:, :n]
        if m == 1:  # scalar Q_uu: no matrix ops
            h = Qzz[..., n, n] + reg1
            ok_t = h > 0
            neg_inv = (ok_t / np.where(ok_t, -h, 1.0))[..., None]  # -1 / h, 0 where not positive
            kt = Qu * neg_inv
            Kt = Qux * neg_inv[..., None]
            if bounded:  # np.minimum/maximum: np.clip's dispatch costs several us per call
                kc = np.minimum(np.maximum(kt, lower[t]), upper[t])
                Kt = np.where((kc == kt)[..., None], Kt, 0.0)
                kt = kc
        elif not bounded:
            Quu_r = Qzz[..., n:, n:] + reg
            ok_t = _positive_definite(Quu_r)
            sol = -_solve_pd(Quu_r, ok_t, np.concatenate((Qu[..., None], Qux), axis=-1))
            kt, Kt = sol[..., 0], sol[..., 1:]
        else:
            Quu_r = Qzz[..., n:, n:] + reg
            kt, free, ok_t = _box_qp(Quu_r, Qu, lower[t], upper[t], config.box_qp_iterations)
            Hf = np.where(free[..., :, None] & free[..., None, :], Quu_r, eye_m)
            ok_t = ok_t & _positive_definite(Hf)
            Kt = -_solve_pd(Hf, ok_t, np.where(free[..., None], Qux, 0.0))
            Kt = np.where(free[..., None], Kt, 0.0)
        # V(dx) = Q(dx, k + K dx): with M = [I; K], V_xx = M^T Q_zz M, V_x = M^T (Q_z + Q_zu k)
        M = np.concatenate((eye_n, Kt), axis=-2)  # (..., n+m, n)
        MT = M.swapaxes(-1, -2)
        Qzu_k = (Qzz[..., :, n:] @ kt[..., None])[..., 0]
        Vx = (MT @ (Qz + Qzu_k)[..., None])[..., 0]
        Vxx = MT @ Qzz @ M
        Vxx = 0.5 * (Vxx + Vxx.swapaxes(-1, -2))
        Qu_all[t], Quuk_all[t] = Qu, Qzu_k[..., n:]  # the expected improvement, summed after the loop
        K[t], k[t] = Kt, kt
        ok &= ok_t

    dV1 = (k * Qu_all).sum(axis=(0, -1))
    dV2 = 0.5 * (k * Quuk_all).sum(axis=(0, -1))

    def back(a: np.ndarray, time_axis: int | None = None) -> Tensor:
        if time_axis is not None:
            a = np.moveaxis(a, 0, time_axis)
        return _tensor(a, X.device)

    return _Backward(K=back(K, -3), k=back(k, -2), dV1=back(dV1), dV2=back(dV2), ok=back(ok))


class _Rollouts(NamedTuple):
    """The line search's candidate trajectories, one per step size ``a`` (``A`` of them)."""

    X: Tensor
    """``(A, ..., T+1, n)`` states."""
    U: Tensor
    """``(A, ..., T, m)`` actions."""
    J: Tensor
    """``(A, ...)`` costs."""


def _forward(
    dynamics: Dynamics, cost: StepCost, final_cost: FinalCost | None, x0: Tensor, X: Tensor, U: Tensor,
    K: Tensor, k: Tensor, alphas: Tensor, lo: Tensor | None, hi: Tensor | None,
) -> _Rollouts:
    """Rolls out ``u = U + a k + K (x - X)`` from ``x0 (..., n)`` for every step size ``a`` at once.

    Args:
        dynamics, cost, final_cost: as in :func:`ilqr`.
        x0: ``(..., n)`` initial states.
        X: ``(..., T+1, n)`` nominal states.
        U: ``(..., T, m)`` nominal actions.
        K: ``(..., T, m, n)`` feedback gains.
        k: ``(..., T, m)`` feed-forward steps.
        alphas: ``(A,)`` step sizes.
        lo, hi: ``(m,)`` control bounds or None.

    Returns:
        The ``A`` rolled-out trajectories and their costs.
    """
    batch, (T, m), n, A = U.shape[:-2], U.shape[-2:], X.shape[-1], alphas.shape[0]
    P = math.prod(batch)
    # Rows (problem, step size): each step's feedback is then one batched product per problem,
    # u_t = (U_t + a k_t - K_t X_t) + x_t K_t^T, with the bracket made for all steps at once and
    # per-step views made once (indexing in the loop would cost a tensor op per operand and step).
    Kp = K.reshape(P, T, m, n)
    fixed = U.reshape(P, 1, T, m) - (Kp @ X.reshape(P, T + 1, n)[:, :-1, :, None])[:, None, ..., 0]
    offsets = (fixed + alphas.view(1, A, 1, 1) * k.reshape(P, 1, T, m)).unbind(-2)  # T x (P, A, m)
    gains = Kp.transpose(-1, -2).unbind(1)  # T x (P, n, m)
    x = x0.reshape(P, 1, n).expand(P, A, n)
    xs, us = [x], []
    for KTt, ct in zip(gains, offsets, strict=True):
        u = _clip(torch.baddbmm(ct, x, KTt), lo, hi)
        x = dynamics(x, u)
        xs.append(x)
        us.append(u)
    Xn, Un = torch.stack(xs, dim=-2), torch.stack(us, dim=-2)  # (P, A, T+1, n), (P, A, T, m)
    Jn = trajectory_cost(cost, Xn, Un, final_cost)  # (P, A)
    return _Rollouts(Xn.transpose(0, 1).reshape(A, *batch, T + 1, n),
                     Un.transpose(0, 1).reshape(A, *batch, T, m), Jn.transpose(0, 1).reshape(A, *batch))


def _checked_cost(
    cost: StepCost | None, final_cost: FinalCost | None, X: Tensor, U: Tensor, n: int,
    batch: torch.Size, J: Tensor | None = None,
) -> Tensor:
    """The cost ``J (batch)`` of the initial trajectory (computed unless given), validated."""
    if X.shape[-1] != n:
        raise ValueError(f"dynamics returned states of size {X.shape[-1]}, expected {n}")
    if J is None:
        assert cost is not None
        J = trajectory_cost(cost, X, U, final_cost)
    if J.shape != batch:
        raise ValueError(f"cost must return one value per problem {tuple(batch)}, got {tuple(J.shape)}")
    if not torch.isfinite(J).all():
        raise ValueError("the initial trajectory has a non-finite cost (check x0, U0 and the dynamics)")
    return J


def _check_problem(x0: Tensor, U0: Tensor) -> None:
    """Validates the shapes and values of ``x0 (..., n)`` and ``U0 (..., T, m)``.

    Raises:
        ValueError: for mismatched batch dims, ``T < 1`` or non-finite entries.
    """
    if x0.dim() < 1 or U0.dim() < 2:
        raise ValueError(
            f"x0 must be (..., n) and U0 (..., T, m), got {tuple(x0.shape)} and {tuple(U0.shape)}"
        )
    if x0.shape[:-1] != U0.shape[:-2]:
        raise ValueError(
            f"batch dims of x0 {tuple(x0.shape[:-1])} and U0 {tuple(U0.shape[:-2])} must match"
        )
    if U0.shape[-2] < 1:
        raise ValueError("U0 must have a horizon T >= 1")
    if not torch.isfinite(x0).all():
        raise ValueError("x0 must be finite")
    if not torch.isfinite(U0).all():
        raise ValueError("U0 must be finite")


def _initial_trajectory(
    dynamics: Dynamics, cost: StepCost, final_cost: FinalCost | None, x0: Tensor, U: Tensor,
    X0: Tensor | None,
) -> tuple[Tensor, Tensor | None]:
    """The nominal the first iteration linearises around, and its cost.

    Args:
        dynamics, cost, final_cost: as in :func:`ilqr`.
        x0: ``(..., n)`` initial states.
        U: ``(..., T, m)`` initial actions, already clipped into the bounds.
        X0: ``(..., T+1, n)`` given nominal states (real-time iteration), or None.

    Returns:
        Without ``X0``: the rollout ``X (..., T+1, n)`` of ``U`` from ``x0`` and its validated cost
        ``J (...)``. With ``X0``: ``X0`` (detached, in ``x0``'s dtype and device) and None, as its
        reference cost comes from the first iteration's rollout of the step size 0.

    Raises:
        ValueError: for a misshapen or non-finite ``X0`` or an invalid initial cost.
    """
    batch, n = x0.shape[:-1], x0.shape[-1]
    if X0 is None:
        with torch.no_grad():
            X = rollout(dynamics, x0.detach(), U)
            return X, _checked_cost(cost, final_cost, X, U, n, batch)
    if X0.shape != (*batch, U.shape[-2] + 1, n):
        want = (*batch, U.shape[-2] + 1, n)
        raise ValueError(f"X0 must be (..., T+1, n) = {want}, got {tuple(X0.shape)}")
    if not torch.isfinite(X0).all():
        raise ValueError("X0 must be finite")
    return X0.detach().to(x0), None


def _reference_rollout(
    dynamics: Dynamics, cost: StepCost, final_cost: FinalCost | None, x0: Tensor, X: Tensor, U: Tensor,
    bw: _Backward, alphas: Tensor, lo: Tensor | None, hi: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor, _Rollouts]:
    """Real-time iteration's first forward pass: the step sizes and the reference ``a = 0`` at once.

    Args:
        dynamics, cost, final_cost: as in :func:`ilqr`.
        x0: ``(..., n)`` initial states.
        X: ``(..., T+1, n)`` the given nominal ``X0``.
        U: ``(..., T, m)`` its actions.
        bw: the backward pass around ``(X, U)``.
        alphas: ``(A,)`` step sizes.
        lo, hi: ``(m,)`` control bounds or None.

    Returns:
        The reference ``X (..., T+1, n)``, ``U (..., T, m)`` (the nominal's feedback law rolled
        out from ``x0``), its validated cost ``J (...)``, and the ``A`` step sizes' rollouts.
    """
    # a failed backward pass (Q_uu not positive definite, gains overflowed) has no feedback law to
    # roll out: those problems' reference is the plain re-simulation of U0 (zero gains)
    usable = bw.ok & torch.isfinite(bw.K).flatten(-3).all(-1) & torch.isfinite(bw.k).flatten(-2).all(-1)
    K = torch.where(usable[..., None, None, None], bw.K, torch.zeros_like(bw.K))
    k = torch.where(usable[..., None, None], bw.k, torch.zeros_like(bw.k))
    with torch.no_grad():
        Xa, Ua, Ja = _forward(dynamics, cost, final_cost, x0.detach(), X, U, K, k,
                              torch.cat((alphas, alphas.new_zeros(1))), lo, hi)
    J = _checked_cost(None, None, Xa[-1], Ua[-1], x0.shape[-1], x0.shape[:-1], Ja[-1])
    return Xa[-1], Ua[-1], J, _Rollouts(Xa[:-1], Ua[:-1], Ja[:-1])


def _small_expected_improvement(bw: _Backward, J: Tensor, active: Tensor, tol: float) -> Tensor:
    """``(...)`` bool: active problems whose expected improvement is below ``tol`` times the cost.

    Such a problem is already at a (local) optimum: it has converged. ``J`` and ``active`` are
    ``(...)``.
    """
    return (-(bw.dV1 + bw.dV2) <= tol * J.abs().clamp_min(1e-12)) & bw.ok & active


class _Step(NamedTuple):
    """The line search's choice per problem (the first step size's where none is accepted)."""

    X: Tensor
    """``(..., T+1, n)`` states of the chosen step size."""
    U: Tensor
    """``(..., T, m)`` its actions."""
    J: Tensor
    """``(...)`` its cost."""
    accepted: Tensor
    """``(...)`` bool: some step size was accepted."""


def _line_search(
    J: Tensor, trials: _Rollouts, bw: _Backward, alphas: Tensor, active: Tensor, min_ratio: float
) -> _Step:
    """Picks per problem the first step size whose actual improvement is close to the expected one.

    A step size ``a`` is accepted when its cost is finite, the expected improvement
    ``-(a dV1 + a^2 dV2)`` is positive and the ratio of actual to expected improvement exceeds
    ``min_ratio``, for active problems with a valid backward pass only.

    Args:
        J: ``(...)`` the current costs.
        trials: the ``A`` rolled-out step sizes, ``X (A, ..., T+1, n)`` etc.
        bw: the backward pass the trials came from.
        alphas: ``(A,)`` step sizes in the order tried (the defaults: largest first).
        active: ``(...)`` bool, problems neither converged nor stopped.
        min_ratio: the acceptance threshold on actual / expected improvement.

    Returns:
        The chosen trajectories (index 0's where none is accepted) and which problems accepted one.
    """
    batch = J.shape
    a = alphas.view(-1, *([1] * len(batch)))
    expected = -(a * bw.dV1 + a**2 * bw.dV2)
    ratio = (J - trials.J) / expected.clamp_min(1e-300)
    accept = (ratio > min_ratio) & torch.isfinite(trials.J) & (expected > 0) & bw.ok & active
    first = torch.argmax(accept.to(torch.int8), dim=0)  # the first accepted step size
    pick = first.view(1, *batch)
    state_shape, action_shape = trials.X.shape[1:], trials.U.shape[1:]
    return _Step(
        X=torch.gather(trials.X, 0, pick.view(1, *batch, 1, 1).expand(1, *state_shape))[0],
        U=torch.gather(trials.U, 0, pick.view(1, *batch, 1, 1).expand(1, *action_shape))[0],
        J=torch.gather(trials.J, 0, pick)[0],
        accepted=accept.any(dim=0),
    )


def _take_step(
    X: Tensor, U: Tensor, J: Tensor, step: _Step, tol: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Moves the problems that accepted a step to it.

    Args:
        X: ``(..., T+1, n)`` current states.
        U: ``(..., T, m)`` current actions.
        J: ``(...)`` current costs.
        step: the line search's choice.
        tol: relative cost change below which an accepted step means convergence.

    Returns:
        The new ``X``, ``U``, ``J`` and ``(...)`` bool: converged by a small relative cost change.
    """
    upd = step.accepted
    rel = (J - step.J).abs() / J.abs().clamp_min(1e-12)
    X = torch.where(upd[..., None, None], step.X, X)
    U = torch.where(upd[..., None, None], step.U, U)
    return X, U, torch.where(upd, step.J, J), upd & (rel < tol)


def _update_regularisation(
    mu: Tensor, delta: Tensor, accepted: Tensor, failed: Tensor, config: ILQRConfig
) -> tuple[Tensor, Tensor]:
    """Tassa et al.'s schedule: ``mu`` down after an accepted step, up after a failed iteration.

    Args:
        mu: ``(...)`` regularisation of ``Q_uu``.
        delta: ``(...)`` its current factor (grows with consecutive failures).
        accepted: ``(...)`` bool, problems that accepted a step.
        failed: ``(...)`` bool, active problems that accepted none.
        config: ``delta0``, ``mu_min``.

    Returns:
        The new ``mu (...)`` and ``delta (...)``.
    """
    d0 = config.delta0
    delta = torch.where(accepted, torch.clamp(delta / d0, max=1.0 / d0), delta)
    mu = torch.where(accepted, mu * delta, mu)
    mu = torch.where(accepted & (mu < config.mu_min), torch.zeros_like(mu), mu)
    delta = torch.where(failed, torch.clamp(delta * d0, min=d0), delta)
    mu = torch.where(failed, torch.clamp(mu * delta, min=config.mu_min), mu)
    return mu, delta


def ilqr(
    dynamics: Dynamics,
    cost: StepCost,
    x0: Tensor,
    U0: Tensor,
    config: ILQRConfig = ILQRConfig(),
    final_cost: FinalCost | None = None,
    X0: Tensor | None = None,
) -> PlanResult:
    """Minimises ``sum_t cost(x_t, u_t) + final_cost(x_T)`` over ``U`` subject to the dynamics.

    With ``X0`` (real-time iteration, for MPC): the first iteration linearises around the given
    nominal ``(X0, U0)`` -- typically the previous plan, shifted -- instead of rolling ``U0`` out
    from ``x0`` first, which saves one sequential rollout per re-plan. ``X0[0]`` is the state the
    previous plan predicted, not ``x0``: the nominal stays a trajectory of the model (but for its
    repeated tail), and the new state enters as the deviation ``x0 - X0[0]`` through the feedback
    gains (the initial-value embedding of real-time iteration schemes). Overwriting ``X0[0]`` with
    ``x0`` instead would put a defect between the first two states that the backward pass, which
    assumes a consistent nominal, cannot see (it also controlled worse with learned swing-up
    models: ``results/mbrl/README.md``, History). The line search also rolls out the step size 0
    (the nominal's feedback law ``u = U0 + K (x - X0)`` from ``x0``), a trajectory of the model
    from ``x0`` that serves as the reference cost; a step is accepted against it exactly as in the
    other iterations, and the reference is kept when none is.

    Args:
        dynamics: batched differentiable ``(..., n), (..., m) -> (..., n)`` (the true model, or a
            learned model's mean).
        cost: per-step cost ``(..., n), (..., m) -> (...)``, twice differentiable.
        x0: ``(..., n)`` initial states, one per problem.
        U0: ``(..., T, m)`` initial action sequences (clipped into the bounds).
        config: solver settings, control bounds among them.
        final_cost: ``(..., n) -> (...)`` cost of ``x_T``, or None.
        X0: ``(..., T+1, n)`` nominal states to linearise the first iteration around (with
            ``U0``), or None to roll ``U0`` out from ``x0``.

    Returns:
        ``PlanResult`` with ``X (..., T+1, n)``, ``U (..., T, m)``, ``K (..., T, m, n)``,
        ``k (..., T, m)``, ``cost (...)``, ``iterations``, ``converged (...)`` and ``info``:
        ``cost_history`` (list of ``(...)`` costs, one per iteration, starting with the initial
        one, with ``X0`` the reference rollout's), ``mu (...)`` final regularisation,
        ``stopped (...)`` problems that hit ``mu_max``.

    Raises:
        ValueError: for mismatched shapes, non-finite inputs, or a non-finite initial cost.
    """
    _check_problem(x0, U0)
    batch = x0.shape[:-1]
    lo, hi = _bounds(config, U0.shape[-1], U0)
    U = _clip(U0.detach(), lo, hi)
    alphas = torch.tensor(config.alphas, dtype=U.dtype, device=U.device)
    X, J = _initial_trajectory(dynamics, cost, final_cost, x0, U, X0)
    mu = torch.full(batch, config.mu_init, dtype=U.dtype, device=U.device)
    delta = torch.ones(batch, dtype=U.dtype, device=U.device)
    converged = torch.zeros(batch, dtype=torch.bool, device=U.device)
    stopped = torch.zeros_like(converged)
    history: list[Tensor] = [] if J is None else [J.clone()]
    bw: _Backward | None = None
    fresh = False  # whether bw belongs to the current (X, U)
    iterations = 0
    for it in range(1, config.max_iterations + 1):
        iterations = it
        active = ~(converged | stopped)
        bw = _backward(dynamics, cost, final_cost, X, U, mu, lo, hi, config)
        fresh = True
        if J is None:  # real-time iteration: the reference is the step size 0, rolled out too
            X, U, J, trials = _reference_rollout(dynamics, cost, final_cost, x0, X, U, bw, alphas, lo, hi)
            history.append(J.clone())
            fresh = False  # the gains belong to X0, no longer the current trajectory
        else:
            with torch.no_grad():
                trials = _forward(dynamics, cost, final_cost, x0.detach(), X, U, bw.K, bw.k, alphas, lo, hi)
        small = _small_expected_improvement(bw, J, active, config.tol)
        converged = converged | small
        active = active & ~small
        step = _line_search(J, trials, bw, alphas, active, config.min_ratio)
        X, U, J, newly = _take_step(X, U, J, step, config.tol)
        if bool(step.accepted.any()):
            fresh = False
        failed = active & ~step.accepted
        mu, delta = _update_regularisation(mu, delta, step.accepted, failed, config)
        stopped = stopped | (failed & (mu > config.mu_max))
        converged = converged | newly
        history.append(J.clone())
        if bool((converged | stopped).all()):
            break
    assert bw is not None and J is not None
    if config.final_gains and not fresh:
        bw = _backward(dynamics, cost, final_cost, X, U, mu, lo, hi, config)
    return PlanResult(
        X=X, U=U, K=bw.K, k=bw.k, cost=J, iterations=iterations, converged=converged,
        info={"cost_history": history, "mu": mu, "stopped": stopped},
    )
