"""Linear-quadratic regulators: finite horizon (batched, time-varying, affine) and infinite horizon.

Notation: state ``x (n,)``, action ``u (m,)``, horizon ``T``, leading ``...`` batch dims
(independent problems). The finite-horizon problem is

    x_{t+1} = A_t x_t + B_t u_t + c_t,                                  t = 0, ..., T-1,
    J = sum_{t<T} (x_t' Q_t x_t + u_t' R_t u_t + 2 x_t' N_t u_t + 2 q_t' x_t + 2 r_t' u_t)
        + x_T' Qf x_T,

with the optimal policy ``u_t = K_t x_t + k_t`` and the cost-to-go ``V_t(x) = x' P_t x + 2 p_t' x
+ s_t`` (``V_0(x_0)`` is the optimal ``J``). Gains follow the sign convention ``u = K x``: ``K`` is
*minus* the gain of the textbook law ``u = -K x``.

Shapes of the arguments of :func:`finite_horizon_lqr` and :func:`lqr_rollout`:

* a matrix (``A (n, n)``, ``B (n, m)``, ``Q (n, n)``, ``R (m, m)``, ``N (n, m)``) of ndim 2 is
  time-invariant and unbatched; of ndim >= 3 its dim -3 is time, of size ``T`` or ``1``
  (broadcast over time), and the dims before it are batch dims;
* a vector (``c (n,)``, ``q (n,)``, ``r (m,)``) of ndim 1 is time-invariant and unbatched; of
  ndim >= 2 its dim -2 is time (``T`` or ``1``), and the dims before it are batch dims;
* ``Qf`` is ``(n, n)`` or ``(..., n, n)``: batch dims only, no time dim;
* all batch dims broadcast together; ``None`` means zero.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["InfiniteLQRResult", "LQRResult", "finite_horizon_lqr", "infinite_horizon_lqr", "lqr_rollout"]

#: What the solvers accept for a matrix or vector: a torch tensor, or a numpy array (converted).
TensorLike = Tensor | np.ndarray


class LQRResult(NamedTuple):
    """The solution of a finite-horizon LQR problem (all tensors share the batch dims ``...``)."""

    K: Tensor
    """``(..., T, m, n)`` feedback gains of the optimal policy ``u_t = K_t x_t + k_t``."""
    k: Tensor
    """``(..., T, m)`` feed-forward terms of the optimal policy."""
    P: Tensor
    """``(..., T+1, n, n)`` quadratic term of ``V_t(x) = x' P_t x + 2 p_t' x + s_t`` (``P_T = Qf``)."""
    p: Tensor
    """``(..., T+1, n)`` linear term of the cost-to-go (``p_T = 0``)."""
    s: Tensor
    """``(..., T+1)`` constant term of the cost-to-go (``s_T = 0``)."""


class InfiniteLQRResult(NamedTuple):
    """The solution of an infinite-horizon, time-invariant LQR problem."""

    K: Tensor
    """``(m, n)`` stationary gain of the optimal policy ``u = K x``."""
    P: Tensor
    """``(n, n)`` the stabilising solution of the discrete algebraic Riccati equation,
    ``V(x) = x' P x``."""


# ----------------------------------------------------------------------------------------------
# validation and conversion


def _reference_dtype_device(A: TensorLike) -> tuple[torch.dtype, torch.device]:
    """The dtype and device every tensor is computed in: A's (float64 for non-float A)."""
    A_t = _from_numpy(A)
    dtype = A_t.dtype if A_t.is_floating_point() else torch.float64
    return dtype, A_t.device


def _from_numpy(value: TensorLike) -> Tensor:
    """``value`` as a tensor; numpy arrays (and array-likes) converted, read-only ones copied."""
    if isinstance(value, Tensor):
        return value
    arr = np.asarray(value)
    return torch.as_tensor(arr if arr.flags.writeable else arr.copy())


def _as_tensor(value: TensorLike, name: str, dtype: torch.dtype, device: torch.device) -> Tensor:
    t = _from_numpy(value)
    if t.is_complex():
        raise ValueError(f"{name} must be real, got dtype {t.dtype}")
    t = t.to(dtype=dtype, device=device)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite (it has NaN or infinite entries)")
    return t


#: The symbolic shape of each argument, for error messages.
_DIMS = {"A": "n, n", "B": "n, m", "Q": "n, n", "R": "m, m", "N": "n, m", "Qf": "n, n",
         "c": "n,", "q": "n,", "r": "m,"}


def _timed(
    value: TensorLike,
    name: str,
    tail: tuple[int, ...],
    T: int | None,
    where: str,
    dtype: torch.dtype,
    device: torch.device,
) -> Tensor:
    """Converts a matrix (``len(tail) == 2``) or vector (``len(tail) == 1``) argument.

    Returns it as ``(*batch, T or 1, *tail)``. ``T=None`` means "batch dims only, no time dim" (Qf).
    """
    t = _as_tensor(value, name, dtype, device)
    dims = _DIMS[name]
    if T is None:
        expected = f"({dims}) or (..., {dims})"
    else:
        expected = f"({dims}) or (..., T or 1, {dims})"
    if t.ndim < len(tail) or tuple(t.shape[t.ndim - len(tail):]) != tail:
        raise ValueError(f"{name} must have shape {expected}{where}, got {tuple(t.shape)}")
    if T is None:
        return t
    if t.ndim == len(tail):
        return t.unsqueeze(0)
    steps = t.shape[-len(tail) - 1]
    if steps not in (T, 1):
        raise ValueError(
            f"{name} has a time dimension (dim {-len(tail) - 1}) of size {steps}, expected T={T} or 1 "
            f"(shape {expected}, got {tuple(t.shape)})"
        )
    return t


def _symmetric(M: Tensor, name: str) -> Tensor:
    """Checks that ``M (..., k, k)`` is symmetric up to rounding and returns its symmetric part."""
    scale = max(1.0, float(M.abs().amax()))
    if float((M - M.mT).abs().amax()) > math.sqrt(torch.finfo(M.dtype).eps) * scale:
        raise ValueError(f"{name} must be symmetric")
    return 0.5 * (M + M.mT)


def _check_positive_definite(M: Tensor, name: str) -> None:
    """Raises if some ``M (..., k, k)`` (symmetric) is not positive definite, naming the index."""
    info = torch.linalg.cholesky_ex(M).info
    bad = (info > 0).nonzero()
    if bad.shape[0] > 0:
        at = "" if M.ndim == 2 else f" (first failure at {name}[{', '.join(map(str, bad[0].tolist()))}])"
        raise ValueError(f"{name} is not positive definite: {name} must be symmetric positive definite{at}")


def _batch_shape(named: dict[str, tuple[Tensor, int]]) -> torch.Size:
    """Broadcasts the batch dims of ``{name: (tensor, number of non-batch dims)}``."""
    shapes = {name: t.shape[: t.ndim - core] for name, (t, core) in named.items()}
    try:
        return torch.broadcast_shapes(*shapes.values())
    except RuntimeError as err:
        listed = ", ".join(f"{name} {tuple(s)}" for name, s in shapes.items())
        raise ValueError(f"the batch dims do not broadcast: {listed}") from err


def _check_horizon(T: int) -> int:
    if isinstance(T, bool) or not isinstance(T, int | np.integer):
        raise ValueError(f"T must be an int >= 1, got {T!r}")
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    return int(T)


def _mat_at(M: Tensor, t: int) -> Tensor:
    """``M (..., T or 1, a, b)`` at step ``t``: ``(..., a, b)``."""
    return M[..., t if M.shape[-3] > 1 else 0, :, :]


def _vec_at(v: Tensor, t: int) -> Tensor:
    """``v (..., T or 1, a)`` at step ``t``: ``(..., a)``."""
    return v[..., t if v.shape[-2] > 1 else 0, :]


def _mv(M: Tensor, v: Tensor) -> Tensor:
    """Batched matrix-vector product ``(..., a, b), (..., b) -> (..., a)``."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _system(
    A: TensorLike, B: TensorLike, c: TensorLike | None, T: int, n_from: str, n: int | None,
    m: int | None, dtype: torch.dtype, device: torch.device,
) -> tuple[Tensor, Tensor, Tensor]:
    """Validates and converts the dynamics ``A, B, c`` to ``(..., T or 1, n, n)``, ``(..., T or 1, n,
    m)``, ``(..., T or 1, n)``; ``n``/``m`` None means "taken from A / B"."""
    A_t = _as_tensor(A, "A", dtype, device)
    if n is None:
        if A_t.ndim < 2 or A_t.shape[-1] != A_t.shape[-2] or A_t.shape[-1] < 1:
            raise ValueError(
                f"A must be square with n >= 1, shape (n, n) or (..., T or 1, n, n), got {tuple(A_t.shape)}"
            )
        n = A_t.shape[-1]
    A_t = _timed(A_t, "A", (n, n), T, f" with n={n} from {n_from}", dtype, device)
    B_t = _as_tensor(B, "B", dtype, device)
    if m is None:
        if B_t.ndim < 2 or B_t.shape[-1] < 1:
            raise ValueError(
                f"B must have shape (n, m) or (..., T or 1, n, m) with m >= 1, got {tuple(B_t.shape)}"
            )
        m = B_t.shape[-1]
        B_t = _timed(B_t, "B", (n, m), T, f" with n={n} from {n_from}", dtype, device)
    else:
        B_t = _timed(B_t, "B", (n, m), T, f" with n={n}, m={m} from {n_from}", dtype, device)
    c_t = (
        torch.zeros(1, n, dtype=dtype, device=device)
        if c is None
        else _timed(c, "c", (n,), T, f" with n={n} from {n_from}", dtype, device)
    )
    return A_t, B_t, c_t


# ----------------------------------------------------------------------------------------------
# the finite-horizon recursion


class _Problem(NamedTuple):
    """The arguments of :func:`finite_horizon_lqr`, validated, in one dtype and on one device.

    Every per-step tensor has a time dim of size ``T`` or 1 (dim -3 of matrices, -2 of vectors);
    the batch dims are as given and broadcast to ``batch``.
    """

    A: Tensor
    """``(..., T or 1, n, n)``."""
    B: Tensor
    """``(..., T or 1, n, m)``."""
    c: Tensor
    """``(..., T or 1, n)``."""
    Q: Tensor
    """``(..., T or 1, n, n)``, symmetrised."""
    R: Tensor
    """``(..., T or 1, m, m)``, symmetrised and positive definite."""
    N: Tensor
    """``(..., T or 1, n, m)``."""
    q: Tensor
    """``(..., T or 1, n)``."""
    r: Tensor
    """``(..., T or 1, m)``."""
    Qf: Tensor
    """``(..., n, n)``, symmetrised (batch dims only)."""
    batch: torch.Size
    """The broadcast batch dims ``...``."""

    def at(self, t: int) -> tuple[Tensor, ...]:
        """The stage ``t``'s ``A, B, c, Q, R, N, q, r``, each with the time dim dropped."""
        return (_mat_at(self.A, t), _mat_at(self.B, t), _vec_at(self.c, t), _mat_at(self.Q, t),
                _mat_at(self.R, t), _mat_at(self.N, t), _vec_at(self.q, t), _vec_at(self.r, t))


def _finite_horizon_problem(
    A: TensorLike, B: TensorLike, Q: TensorLike, R: TensorLike, T: int, c: TensorLike | None,
    Qf: TensorLike | None, q: TensorLike | None, r: TensorLike | None, N: TensorLike | None,
) -> _Problem:
    """Validates and converts :func:`finite_horizon_lqr`'s arguments (same shapes, None for zero).

    Raises:
        ValueError: for the input errors of :func:`finite_horizon_lqr` (``H_uu`` is checked later).
    """
    dtype, device = _reference_dtype_device(A)
    A_t, B_t, c_t = _system(A, B, c, T, "A", None, None, dtype, device)
    n, m = A_t.shape[-1], B_t.shape[-1]
    from_n, from_m = f" with n={n} from A", f" with m={m} from B"
    from_nm = f" with n={n} from A, m={m} from B"
    Q_t = _symmetric(_timed(Q, "Q", (n, n), T, from_n, dtype, device), "Q")
    R_t = _symmetric(_timed(R, "R", (m, m), T, from_m, dtype, device), "R")
    _check_positive_definite(R_t[0] if R_t.shape[:-2] == (1,) else R_t, "R")
    zeros = torch.zeros((), dtype=dtype, device=device)
    N_t = zeros.expand(1, n, m) if N is None else _timed(N, "N", (n, m), T, from_nm, dtype, device)
    q_t = zeros.expand(1, n) if q is None else _timed(q, "q", (n,), T, from_n, dtype, device)
    r_t = zeros.expand(1, m) if r is None else _timed(r, "r", (m,), T, from_m, dtype, device)
    Qf_t = (
        zeros.expand(n, n)
        if Qf is None
        else _symmetric(_timed(Qf, "Qf", (n, n), None, from_n, dtype, device), "Qf")
    )
    batch = _batch_shape(
        {"A": (A_t, 3), "B": (B_t, 3), "Q": (Q_t, 3), "R": (R_t, 3), "N": (N_t, 3), "Qf": (Qf_t, 2),
         "c": (c_t, 2), "q": (q_t, 2), "r": (r_t, 2)}
    )
    return _Problem(A_t, B_t, c_t, Q_t, R_t, N_t, q_t, r_t, Qf_t, batch)


class _RiccatiStep(NamedTuple):
    """One step of the backward recursion: the cost-to-go ``V_t`` and the policy at ``t``."""

    P: Tensor
    """``(..., n, n)`` quadratic term of ``V_t``."""
    p: Tensor
    """``(..., n)`` linear term of ``V_t``."""
    s: Tensor
    """``(...)`` constant term of ``V_t``."""
    K: Tensor
    """``(..., m, n)`` feedback gain ``K_t``."""
    k: Tensor
    """``(..., m)`` feed-forward term ``k_t``."""
    info: Tensor
    """``(...)`` int, the Cholesky factorisation's status of ``H_uu`` (> 0: not positive definite)."""


def _riccati_step(
    P: Tensor, p: Tensor, s: Tensor, A: Tensor, B: Tensor, c: Tensor, Q: Tensor, R: Tensor, N: Tensor,
    q: Tensor, r: Tensor,
) -> _RiccatiStep:
    """From ``V_{t+1}`` to ``V_t`` and the optimal policy at ``t`` (equations: :func:`finite_horizon_lqr`).

    Args:
        P: ``(..., n, n)`` quadratic term of ``V_{t+1}``.
        p: ``(..., n)`` its linear term.
        s: ``(...)`` its constant term.
        A: ``(..., n, n)`` stage ``t``'s state matrix.
        B: ``(..., n, m)`` input matrix.
        c: ``(..., n)`` drift.
        Q: ``(..., n, n)`` state cost.
        R: ``(..., m, m)`` action cost.
        N: ``(..., n, m)`` cross cost.
        q: ``(..., n)`` linear state cost.
        r: ``(..., m)`` linear action cost.

    Returns:
        ``V_t``, ``K_t``, ``k_t`` and the status of ``H_uu``'s Cholesky factorisation (where it
        failed, ``K_t`` and ``k_t`` are meaningless).
    """
    n = A.shape[-1]
    PA, PB = P @ A, P @ B
    g = _mv(P, c) + p
    H_xx = Q + A.mT @ PA
    H_uu = R + B.mT @ PB
    H_ux = N.mT + B.mT @ PA
    h_x = q + _mv(A.mT, g)
    h_u = r + _mv(B.mT, g)
    L, info = torch.linalg.cholesky_ex(0.5 * (H_uu + H_uu.mT))
    # one solve for [K | k]: H_uu [K | k] = -[H_ux | h_u]
    Kk = -torch.cholesky_solve(torch.cat([H_ux, h_u.unsqueeze(-1)], dim=-1), L)
    K, k = Kk[..., :n], Kk[..., n]
    s = s + (c * (_mv(P, c) + 2.0 * p)).sum(-1) + (h_u * k).sum(-1)
    P = H_xx + H_ux.mT @ K
    P = 0.5 * (P + P.mT)
    p = h_x + _mv(H_ux.mT, k)
    return _RiccatiStep(P, p, s, K, k, info)


def _riccati_recursion(problem: _Problem, T: int) -> tuple[LQRResult, Tensor]:
    """Runs :func:`_riccati_step` for ``t = T-1, ..., 0`` from ``P_T = Qf``, ``p_T = 0``, ``s_T = 0``.

    Returns:
        The stacked solution (valid only where nothing failed) and ``failed (T, ...)`` bool, whose
        index ``i`` is step ``T-1-i``: ``H_uu`` was not positive definite there.
    """
    Qf, batch = problem.Qf, problem.batch
    n = Qf.shape[-1]
    zeros = torch.zeros((), dtype=Qf.dtype, device=Qf.device)
    P = Qf.expand(*batch, n, n)
    p = zeros.expand(*batch, n)
    s = zeros.expand(batch)
    Ps, ps, ss, Ks, ks, infos = [P], [p], [s], [], [], []
    for t in reversed(range(T)):
        P, p, s, K, k, info = _riccati_step(P, p, s, *problem.at(t))
        Ps.append(P)
        ps.append(p)
        ss.append(s)
        Ks.append(K)
        ks.append(k)
        infos.append(info)
    result = LQRResult(
        K=torch.stack(Ks[::-1], dim=-3),
        k=torch.stack(ks[::-1], dim=-2),
        P=torch.stack(Ps[::-1], dim=-3),
        p=torch.stack(ps[::-1], dim=-2),
        s=torch.stack(ss[::-1], dim=-1),
    )
    return result, torch.stack(infos) > 0


def _check_H_uu(failed: Tensor, T: int) -> None:
    """Raises at the latest step whose ``H_uu`` was not positive definite (``failed (T, ...)``, reversed).

    Raises:
        ValueError: naming the step and, for batched problems, the batch index.
    """
    if bool(failed.any()):
        i, *where = (failed.nonzero()[0]).tolist()  # the latest step: earlier failures follow from it
        at = f" (batch index {tuple(where)})" if where else ""
        raise ValueError(
            f"H_uu = R_t + B_t'P_{{t+1}}B_t is not positive definite at step t={T - 1 - i}{at}: the cost "
            "is unbounded below in u. R must be positive definite, and Q, N, Qf such that every H_uu "
            "stays positive definite (e.g. the joint stage cost [[Q, N], [N', R]] PSD and Qf PSD)"
        )


# ----------------------------------------------------------------------------------------------
# solvers


def finite_horizon_lqr(
    A: TensorLike,
    B: TensorLike,
    Q: TensorLike,
    R: TensorLike,
    T: int,
    c: TensorLike | None = None,
    Qf: TensorLike | None = None,
    q: TensorLike | None = None,
    r: TensorLike | None = None,
    N: TensorLike | None = None,
) -> LQRResult:
    """Solves the affine, time-varying, batched finite-horizon LQR problem exactly.

    Minimises ``sum_{t<T} (x_t'Q_t x_t + u_t'R_t u_t + 2 x_t'N_t u_t + 2 q_t'x_t + 2 r_t'u_t)
    + x_T'Qf x_T`` subject to ``x_{t+1} = A_t x_t + B_t u_t + c_t`` by the backward Riccati
    recursion (with ``P_T = Qf, p_T = 0, s_T = 0``), for ``t = T-1, ..., 0``::

        H_xx = Q_t + A_t'P_{t+1}A_t          H_uu = R_t + B_t'P_{t+1}B_t
        H_ux = N_t' + B_t'P_{t+1}A_t         g    = P_{t+1}c_t + p_{t+1}
        h_x  = q_t + A_t'g                   h_u  = r_t + B_t'g
        K_t  = -H_uu^{-1} H_ux               k_t  = -H_uu^{-1} h_u
        P_t  = H_xx + H_ux'K_t  (symmetrised)
        p_t  = h_x + H_ux'k_t
        s_t  = s_{t+1} + c_t'P_{t+1}c_t + 2 p_{t+1}'c_t + h_u'k_t

    Shapes (see the module docstring): a matrix of ndim 2 is time-invariant and unbatched, of
    ndim >= 3 its dim -3 is time (size ``T`` or 1) and the dims before it batch dims; a vector of
    ndim 1 is time-invariant and unbatched, of ndim >= 2 its dim -2 is time (``T`` or 1); ``Qf``
    has batch dims only. All batch dims broadcast to ``...``. Everything is computed in A's dtype
    and on A's device (float64 for a non-float A); numpy arrays are converted.

    Args:
        A: ``(n, n)`` or ``(..., T or 1, n, n)`` state matrices.
        B: ``(n, m)`` or ``(..., T or 1, n, m)`` input matrices.
        Q: ``(n, n)`` or ``(..., T or 1, n, n)`` symmetric state costs (need not be PSD, as long as
            every ``H_uu`` stays positive definite).
        R: ``(m, m)`` or ``(..., T or 1, m, m)`` symmetric positive definite action costs.
        T: horizon, ``>= 1``.
        c: ``(n,)`` or ``(..., T or 1, n)`` drift; None for zero.
        Qf: ``(n, n)`` or ``(..., n, n)`` symmetric terminal cost; None for zero.
        q: ``(n,)`` or ``(..., T or 1, n)`` linear state costs; None for zero.
        r: ``(m,)`` or ``(..., T or 1, m)`` linear action costs; None for zero.
        N: ``(n, m)`` or ``(..., T or 1, n, m)`` state-action cross costs; None for zero.

    Returns:
        :class:`LQRResult` with ``K (..., T, m, n)``, ``k (..., T, m)``, ``P (..., T+1, n, n)``,
        ``p (..., T+1, n)``, ``s (..., T+1)``.

    Raises:
        ValueError: on a shape mismatch, a time dim neither ``T`` nor 1, batch dims that do not
            broadcast, non-finite entries, ``T < 1``, a non-symmetric ``Q``/``R``/``Qf``, an ``R``
            that is not positive definite, or an ``H_uu`` that is not positive definite at some step
            (the problem is then unbounded below in ``u``).
    """
    T = _check_horizon(T)
    problem = _finite_horizon_problem(A, B, Q, R, T, c, Qf, q, r, N)
    result, failed = _riccati_recursion(problem, T)
    _check_H_uu(failed, T)
    return result


def lqr_rollout(
    result: LQRResult, A: TensorLike, B: TensorLike, x0: TensorLike, c: TensorLike | None = None
) -> tuple[Tensor, Tensor]:
    """Runs the policy ``u_t = K_t x_t + k_t`` of ``result`` on ``x_{t+1} = A_t x_t + B_t u_t + c_t``.

    ``A``, ``B``, ``c`` follow the shape rules of :func:`finite_horizon_lqr`; ``T``, ``n``, ``m``,
    the dtype and the device come from ``result.K``. All batch dims (of ``result``, the system and
    ``x0``) broadcast to ``...``.

    Args:
        result: the policy, ``K (..., T, m, n)``, ``k (..., T, m)``.
        A: ``(n, n)`` or ``(..., T or 1, n, n)`` state matrices.
        B: ``(n, m)`` or ``(..., T or 1, n, m)`` input matrices.
        x0: ``(..., n)`` initial states.
        c: ``(n,)`` or ``(..., T or 1, n)`` drift; None for zero.

    Returns:
        ``X (..., T+1, n)`` the states (``X[..., 0, :]`` the broadcast ``x0``) and ``U (..., T, m)``
        the actions.

    Raises:
        ValueError: on a shape mismatch, non-finite entries or batch dims that do not broadcast.
    """
    K, k = result.K, result.k
    if K.ndim < 3 or k.ndim < 2 or k.shape[-2:] != K.shape[-3:-1]:
        raise ValueError(
            f"result must have K (..., T, m, n) and k (..., T, m), got {tuple(K.shape)} and {tuple(k.shape)}"
        )
    T, m, n = K.shape[-3:]
    dtype, device = K.dtype, K.device
    A_t, B_t, c_t = _system(A, B, c, T, "result.K", n, m, dtype, device)
    x = _as_tensor(x0, "x0", dtype, device)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"x0 must have shape (..., n) with n={n} from result.K, got {tuple(x.shape)}")
    batch = _batch_shape(
        {"result.K": (K, 3), "result.k": (k, 2), "A": (A_t, 3), "B": (B_t, 3), "c": (c_t, 2), "x0": (x, 1)}
    )
    x = x.expand(*batch, n)
    X, U = [x], []
    for t in range(T):
        u = _mv(K[..., t, :, :], x) + k[..., t, :]
        x = _mv(_mat_at(A_t, t), x) + _mv(_mat_at(B_t, t), u) + _vec_at(c_t, t)
        X.append(x)
        U.append(u.expand(*batch, m))
    return torch.stack(X, dim=-2), torch.stack(U, dim=-2)


def infinite_horizon_lqr(
    A: TensorLike, B: TensorLike, Q: TensorLike, R: TensorLike, N: TensorLike | None = None
) -> InfiniteLQRResult:
    """The stationary LQR law for ``x' = A x + B u``, cost ``sum_t x'Qx + u'Ru + 2 x'Nu``.

    Solves the discrete algebraic Riccati equation with :func:`scipy.linalg.solve_discrete_are`
    (in float64 on the CPU) for its stabilising solution ``P`` and returns
    ``K = -(R + B'PB)^{-1} (B'PA + N')``, so that ``u = K x`` (minus the textbook gain).

    Args:
        A: ``(n, n)`` state matrix.
        B: ``(n, m)`` input matrix.
        Q: ``(n, n)`` symmetric state cost.
        R: ``(m, m)`` symmetric positive definite action cost.
        N: ``(n, m)`` state-action cross cost; None for zero.

    Returns:
        :class:`InfiniteLQRResult` with ``K (m, n)`` and ``P (n, n)``, in A's dtype and on A's
        device (float64 on the CPU for numpy input).

    Raises:
        ValueError: on a shape mismatch, non-finite entries, a non-symmetric ``Q``/``R``, an ``R``
            that is not positive definite, or when no stabilising solution exists (e.g. ``(A, B)``
            not stabilisable), with scipy's message.
    """
    dtype, device = _reference_dtype_device(A)
    f64, cpu = torch.float64, torch.device("cpu")
    A_t = _as_tensor(A, "A", f64, cpu)
    if A_t.ndim != 2 or A_t.shape[0] != A_t.shape[1] or A_t.shape[0] < 1:
        raise ValueError(f"A must be square with shape (n, n), n >= 1, got {tuple(A_t.shape)}")
    n = A_t.shape[0]
    B_t = _as_tensor(B, "B", f64, cpu)
    if B_t.ndim != 2 or B_t.shape[0] != n or B_t.shape[1] < 1:
        raise ValueError(f"B must have shape (n, m) with n={n} from A, m >= 1, got {tuple(B_t.shape)}")
    m = B_t.shape[1]
    tensors = {"A": A_t, "B": B_t}
    for name, value, shape, origin in (
        ("Q", Q, (n, n), f"n={n} from A"),
        ("R", R, (m, m), f"m={m} from B"),
        ("N", N, (n, m), f"n={n} from A, m={m} from B"),
    ):
        if value is None:
            tensors[name] = torch.zeros(shape, dtype=f64)
            continue
        t = _as_tensor(value, name, f64, cpu)
        if tuple(t.shape) != shape:
            dims = {"Q": "n, n", "R": "m, m", "N": "n, m"}[name]
            raise ValueError(f"{name} must have shape ({dims}) with {origin}, got {tuple(t.shape)}")
        tensors[name] = _symmetric(t, name) if name in ("Q", "R") else t
    _check_positive_definite(tensors["R"], "R")
    import scipy.linalg  # here, not at the top: it costs ~0.35 s, and only the DARE needs it

    a, b, q, r, s = (tensors[name].numpy() for name in ("A", "B", "Q", "R", "N"))
    try:
        P = scipy.linalg.solve_discrete_are(a, b, q, r, s=s)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ValueError(
            f"no stabilising solution of the discrete algebraic Riccati equation (is (A, B) "
            f"stabilisable?); scipy.linalg.solve_discrete_are: {err}"
        ) from err
    P = 0.5 * (P + P.T)
    K = -scipy.linalg.cho_solve(scipy.linalg.cho_factor(r + b.T @ P @ b), b.T @ P @ a + s.T)
    radius = float(np.max(np.abs(np.linalg.eigvals(a + b @ K))))
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(K)) and radius < 1.0):
        raise ValueError(
            f"no stabilising solution of the discrete algebraic Riccati equation (is (A, B) "
            f"stabilisable?): the closed loop A + B K has spectral radius {radius:.6g} >= 1"
        )
    return InfiniteLQRResult(
        K=torch.as_tensor(K, dtype=dtype, device=device), P=torch.as_tensor(P, dtype=dtype, device=device)
    )
