"""Linearisation of dynamics and quadratisation of costs along whole trajectories.

Notation: ``X (..., T+1, n)`` or ``(..., T, n)`` states, ``U (..., T, m)`` actions; the functions
evaluate every (batch, time) point at once, never with a Python loop over time. Three methods:

- ``"autograd"`` (default): the points are replicated once per output dimension (n for the
  dynamics, n+m for the cost Hessian) and evaluated in one batched forward pass; one reverse pass
  of the sum of "copy i's output i" then gives every row: as the points are independent rows,
  the gradient of a sum with respect to row j is row j's own derivative. Measured on this
  project's 2-core CPU it is 5-10x faster than ``torch.func``'s ``vmap(jacfwd)`` for the small
  systems of model-based RL (``scripts/bench.py``), whose per-call overhead dominates there. It
  requires the callable to treat rows independently (true of dynamics and costs; not of, e.g.,
  batch normalisation in training mode).
- ``"func"``: ``torch.func`` ``vmap(jacfwd)`` / ``vmap(jacfwd(jacrev))``, exact per point.
- ``"fd"``: central finite differences in one batched call, for black-box dynamics.

A dynamics object with a method ``jacobians(x (N, n), u (N, m)) -> (A (N, n, n), B (N, n, m))``
supplies its own derivatives, used by ``"autograd"`` and ``"func"`` (``"fd"`` always
differences): e.g. the ensemble's mean (:class:`~mbrl_agents.models.ensemble.MeanDynamics`),
whose forward-mode pass costs less than a reverse pass.

Returned Jacobians: ``A (..., T, n, n) = df/dx``, ``B (..., T, n, m) = df/du``. Cost expansions:
``l_x (..., T, n)``, ``l_u (..., T, m)``, ``l_xx (..., T, n, n)``, ``l_uu (..., T, m, m)``,
``l_ux (..., T, m, n)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import torch
from torch import Tensor
from torch.func import jacfwd, jacrev, vmap

from mbrl_agents.types import Dynamics, FinalCost, StepCost

Method = Literal["autograd", "func", "fd"]
METHODS: tuple[str, ...] = ("autograd", "func", "fd")


class Linearization(NamedTuple):
    """Jacobians of the dynamics along a trajectory."""

    A: Tensor
    """``(..., T, n, n)`` df/dx."""
    B: Tensor
    """``(..., T, n, m)`` df/du."""


class Quadratization(NamedTuple):
    """Second-order expansion of the step cost along a trajectory."""

    l_x: Tensor
    """``(..., T, n)``."""
    l_u: Tensor
    """``(..., T, m)``."""
    l_xx: Tensor
    """``(..., T, n, n)``."""
    l_uu: Tensor
    """``(..., T, m, m)``."""
    l_ux: Tensor
    """``(..., T, m, n)``."""


def _flat(X: Tensor, U: Tensor) -> tuple[Tensor, tuple[int, ...]]:
    """Broadcasts X (..., T, n) with U (..., T, m) and flattens to z (N, n+m)."""
    batch = torch.broadcast_shapes(X.shape[:-1], U.shape[:-1])
    X = X.expand(*batch, X.shape[-1])
    U = U.expand(*batch, U.shape[-1])
    z = torch.cat((X, U), dim=-1).reshape(-1, X.shape[-1] + U.shape[-1])
    return z, batch


def _replicas(z: Tensor, copies: int) -> Tensor:
    """``copies`` independent leaf copies ``(copies, N, d)`` of the points ``z (N, d)``.

    Row-independent functions evaluated on the copies give every Jacobian (or Hessian) row in a
    single reverse pass, copy ``i`` yielding row ``i``: one pass instead of one per row, which at
    these sizes is almost all per-op overhead.
    """
    return z.detach().expand(copies, *z.shape).clone().requires_grad_(True)


def _fd_step(dtype: torch.dtype) -> float:
    return 1e-6 if dtype == torch.float64 else 3e-3


def linearize(
    dynamics: Dynamics, X: Tensor, U: Tensor, method: Method = "autograd", eps: float | None = None
) -> Linearization:
    """Jacobians of ``dynamics`` at every ``(x_t, u_t)`` of a trajectory.

    Args:
        dynamics: batched ``(..., n), (..., m) -> (..., n)``, differentiable torch code for
            ``"autograd"`` and ``"func"`` (``"func"`` also needs code that ``vmap`` can trace).
        X: ``(..., T, n)`` states (pass ``X[..., :-1, :]`` of a ``T+1`` trajectory).
        U: ``(..., T, m)`` actions.
        method: ``"autograd"``, ``"func"`` or ``"fd"`` (see the module docstring).
        eps: finite-difference step (default 1e-6 in float64, 3e-3 in float32).

    Returns:
        ``Linearization(A (..., T, n, n), B (..., T, n, m))``.
    """
    n = X.shape[-1]
    z, batch = _flat(X, U)

    def f(zz: Tensor) -> Tensor:
        return dynamics(zz[..., :n], zz[..., n:])

    own = getattr(dynamics, "jacobians", None)
    if own is not None and method in ("autograd", "func"):
        A, B = own(z[..., :n], z[..., n:])
        return Linearization(A=A.reshape(*batch, n, n), B=B.reshape(*batch, n, B.shape[-1]))
    if method == "autograd":
        with torch.enable_grad():
            zz = _replicas(z, n)
            out = f(zz)  # (n, N, n): copy i's output i, summed, has copy i's Jacobian row i as gradient
            (rows,) = torch.autograd.grad(out.diagonal(dim1=0, dim2=-1).sum(), zz)
        J = rows.transpose(0, 1)  # (N, n, n+m)
    elif method == "func":
        # cast back: under vmap(jacfwd), 0-dim tensor * Python float promotes to float64 in torch 2.13
        J = vmap(jacfwd(f))(z).to(z.dtype)
    elif method == "fd":
        J = _central_differences(f, z, eps or _fd_step(z.dtype))
    else:
        raise ValueError(f"unknown derivative method {method!r}; valid: {', '.join(METHODS)}")
    J = J.reshape(*batch, n, z.shape[-1])
    return Linearization(A=J[..., :n], B=J[..., n:])


def _central_differences(f: Callable[[Tensor], Tensor], z: Tensor, eps: float) -> Tensor:
    """Jacobian of a batched f at every row of z (N, d), with one call of f on (N, 2d, d)."""
    d = z.shape[-1]
    eye = torch.eye(d, dtype=z.dtype, device=z.device) * eps
    pts = torch.cat((z[:, None, :] + eye, z[:, None, :] - eye), dim=1)  # (N, 2d, d)
    out = f(pts)
    return ((out[:, :d] - out[:, d:]) / (2 * eps)).transpose(-1, -2)  # (N, out, d)


def quadratize(
    cost: StepCost, X: Tensor, U: Tensor, method: Method = "autograd", eps: float | None = None
) -> Quadratization:
    """Gradient and Hessian of the step cost at every ``(x_t, u_t)``.

    Args:
        cost: batched ``(..., n), (..., m) -> (...)``.
        X: ``(..., T, n)`` states.
        U: ``(..., T, m)`` actions.
        method: ``"autograd"``, ``"func"`` or ``"fd"`` (see the module docstring).
        eps: finite-difference step.

    Returns:
        ``Quadratization(l_x, l_u, l_xx, l_uu, l_ux)``.
    """
    n = X.shape[-1]
    z, batch = _flat(X, U)

    def c(zz: Tensor) -> Tensor:
        return cost(zz[..., :n], zz[..., n:])

    g, H = _grad_hess(c, z, method, eps)
    d = z.shape[-1]
    g = g.reshape(*batch, d)
    H = H.reshape(*batch, d, d)
    return Quadratization(
        l_x=g[..., :n], l_u=g[..., n:], l_xx=H[..., :n, :n], l_uu=H[..., n:, n:], l_ux=H[..., n:, :n]
    )


def quadratize_final(
    final_cost: FinalCost, x: Tensor, method: Method = "autograd", eps: float | None = None
) -> tuple[Tensor, Tensor]:
    """Gradient ``(..., n)`` and Hessian ``(..., n, n)`` of the final cost at ``x (..., n)``."""
    z = x.reshape(-1, x.shape[-1])
    g, H = _grad_hess(final_cost, z, method, eps)
    return g.reshape(x.shape), H.reshape(*x.shape, x.shape[-1])


def _grad_hess(
    c: Callable[[Tensor], Tensor], z: Tensor, method: Method, eps: float | None
) -> tuple[Tensor, Tensor]:
    """Gradient (N, d) and Hessian (N, d, d) of a scalar function at every row of z (N, d)."""
    if method == "autograd":
        d = z.shape[-1]
        with torch.enable_grad():
            zz = _replicas(z, d)
            (g,) = torch.autograd.grad(c(zz).sum(), zz, create_graph=True)  # (d, N, d), equal copies
            if not g.requires_grad:  # the cost is linear in z: zero Hessian
                return g[0].detach(), z.new_zeros(*z.shape, d)
            # copy i's gradient entry i, summed: its gradient w.r.t. copy i is Hessian row i
            (rows,) = torch.autograd.grad(g.diagonal(dim1=0, dim2=-1).sum(), zz, allow_unused=True)
        if rows is None:
            return g[0].detach(), z.new_zeros(*z.shape, d)
        H = rows.transpose(0, 1)
        return g[0].detach(), 0.5 * (H + H.transpose(-1, -2))
    if method == "func":

        def grad_aux(zz: Tensor) -> tuple[Tensor, Tensor]:
            gr = jacrev(c)(zz)
            return gr, gr

        H, g = vmap(jacfwd(grad_aux, has_aux=True))(z)
        H, g = H.to(z.dtype), g.to(z.dtype)
        return g, 0.5 * (H + H.transpose(-1, -2))
    if method == "fd":
        step = eps or (1e-4 if z.dtype == torch.float64 else 3e-2)
        d = z.shape[-1]
        eye = torch.eye(d, dtype=z.dtype, device=z.device) * step
        # f(z + e_i + e_j) style second differences, all points in one call
        zp = z[:, None, None, :] + eye[None, :, None, :] + eye[None, None, :, :]
        zm = z[:, None, None, :] - eye[None, :, None, :] - eye[None, None, :, :]
        zpm = z[:, None, None, :] + eye[None, :, None, :] - eye[None, None, :, :]
        zmp = z[:, None, None, :] - eye[None, :, None, :] + eye[None, None, :, :]
        H = (c(zp) - c(zpm) - c(zmp) + c(zm)) / (4 * step * step)
        g = (c(z[:, None, :] + eye) - c(z[:, None, :] - eye)) / (2 * step)
        return g, 0.5 * (H + H.transpose(-1, -2))
    raise ValueError(f"unknown derivative method {method!r}; valid: {', '.join(METHODS)}")
