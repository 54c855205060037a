"""Linearisation and quadratisation against central finite differences and torch.func."""

from __future__ import annotations

import pytest
import torch

from envs.pendulum_swingup import dynamics, reward
from mbrl_agents.control import linearize, quadratize, quadratize_final


def _cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return -reward(x, u) + 0.3 * x[..., 0] * u[..., 0] + torch.sin(x[..., 1]) * u[..., 0] ** 2


def _fd_jacobian(f, z: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Plain per-point, per-coordinate central differences (a loop: the slow independent reference)."""
    cols = []
    for i in range(z.shape[-1]):
        e = torch.zeros_like(z)
        e[i] = eps
        cols.append((f(z + e) - f(z - e)) / (2 * eps))
    return torch.stack(cols, dim=-1)


@pytest.fixture
def traj() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(3, 7, 2, generator=gen, dtype=torch.float64)
    U = torch.rand(3, 7, 1, generator=gen, dtype=torch.float64) * 4 - 2  # inside the torque limit
    return X, U


@pytest.mark.parametrize("method", ["autograd", "func", "fd"])
def test_linearize_matches_finite_differences(traj, method: str) -> None:
    X, U = traj
    lin = linearize(dynamics, X, U, method=method)  # type: ignore[arg-type]
    assert lin.A.shape == (3, 7, 2, 2) and lin.B.shape == (3, 7, 2, 1)
    for b in range(3):
        for t in range(7):
            z = torch.cat((X[b, t], U[b, t]))
            J = _fd_jacobian(lambda zz: dynamics(zz[:2], zz[2:]), z)
            torch.testing.assert_close(lin.A[b, t], J[:, :2], rtol=1e-7, atol=1e-7)
            torch.testing.assert_close(lin.B[b, t], J[:, 2:], rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("method", ["autograd", "func", "fd"])
def test_quadratize_matches_finite_differences(traj, method: str) -> None:
    X, U = traj
    q = quadratize(_cost, X, U, method=method)  # type: ignore[arg-type]
    tol = 1e-5 if method == "fd" else 1e-7
    for b in range(3):
        for t in range(7):
            z = torch.cat((X[b, t], U[b, t]))

            def grad(zz: torch.Tensor) -> torch.Tensor:
                return _fd_jacobian(lambda w: _cost(w[:2], w[2:])[None], zz)[0]

            g = grad(z)
            H = _fd_jacobian(grad, z, eps=1e-4)
            torch.testing.assert_close(q.l_x[b, t], g[:2], rtol=tol, atol=tol)
            torch.testing.assert_close(q.l_u[b, t], g[2:], rtol=tol, atol=tol)
            torch.testing.assert_close(q.l_xx[b, t], H[:2, :2], rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(q.l_uu[b, t], H[2:, 2:], rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(q.l_ux[b, t], H[2:, :2], rtol=1e-4, atol=1e-4)


def test_methods_agree_and_final_cost() -> None:
    gen = torch.Generator().manual_seed(1)
    X = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    U = torch.randn(5, 1, generator=gen, dtype=torch.float64)
    a, f = quadratize(_cost, X, U, "autograd"), quadratize(_cost, X, U, "func")
    for x, y in zip(a, f):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)
    g, H = quadratize_final(lambda x: (x**2).sum(-1) * x[..., 0], X)
    assert g.shape == (5, 2) and H.shape == (5, 2, 2)
    torch.testing.assert_close(g[:, 0], 3 * X[:, 0] ** 2 + X[:, 1] ** 2)
    torch.testing.assert_close(H[:, 0, 1], 2 * X[:, 1])


def test_linear_cost_has_zero_hessian() -> None:
    X, U = torch.randn(4, 3, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)
    q = quadratize(lambda x, u: x.sum(-1) + 2 * u.sum(-1), X, U)
    assert torch.equal(q.l_xx, torch.zeros(4, 3, 3, dtype=torch.float64))
    assert torch.equal(q.l_u, torch.full((4, 2), 2.0, dtype=torch.float64))


def test_unknown_method() -> None:
    with pytest.raises(ValueError, match="autograd, func, fd"):
        linearize(dynamics, torch.zeros(1, 2), torch.zeros(1, 1), method="magic")  # type: ignore[arg-type]


@pytest.mark.parametrize("method", ["autograd", "func", "fd"])
def test_float32_stays_float32(method: str) -> None:
    X, U = torch.zeros(4, 2), torch.zeros(4, 1)
    lin = linearize(dynamics, X, U, method=method)  # type: ignore[arg-type]
    q = quadratize(_cost, X, U, method=method)  # type: ignore[arg-type]
    assert lin.A.dtype == lin.B.dtype == q.l_xx.dtype == q.l_u.dtype == torch.float32
