"""iLQR against LQR (exact on LQ problems), scipy's L-BFGS-B, brute-force box QPs; bad input."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.optimize
import torch

from envs.linear_quadratic import LQParams
from envs.pendulum_swingup import dynamics as pendulum_dynamics
from envs.pendulum_swingup import reward as pendulum_reward
from envs.pendulum_swingup import wrap_angle
from mbrl_agents.control import (
    ILQRConfig,
    box_qp,
    finite_horizon_lqr,
    ilqr,
    lqr_rollout,
    rollout,
    trajectory_cost,
)

F64 = torch.float64


def _lq():
    p = LQParams()
    A, B, c = (torch.tensor(np.array(v), dtype=F64) for v in (p.A, p.B, p.c))
    Q, R = torch.tensor(np.array(p.Q), dtype=F64), torch.tensor(np.array(p.R), dtype=F64)

    def dyn(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ A.T + u @ B.T + c

    def cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...i,ij,...j->...", x, Q, x) + torch.einsum("...i,ij,...j->...", u, R, u)

    return A, B, c, Q, R, dyn, cost


def test_one_iteration_solves_an_lq_problem_exactly() -> None:
    A, B, c, Q, R, dyn, cost = _lq()
    T = 25
    x0 = torch.tensor([0.7, -0.2, -0.9, 0.4], dtype=F64)
    ref = finite_horizon_lqr(A, B, Q, R, T, c=c)
    X_ref, U_ref = lqr_rollout(ref, A, B, x0, c=c)
    res = ilqr(dyn, cost, x0, torch.zeros(T, 2, dtype=F64), ILQRConfig(max_iterations=1))
    torch.testing.assert_close(res.U, U_ref, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(res.X, X_ref, rtol=1e-8, atol=1e-10)
    v0 = x0 @ ref.P[0] @ x0 + 2 * ref.p[0] @ x0 + ref.s[0]
    assert float(res.cost) == pytest.approx(float(v0), rel=1e-10)
    # the returned feedback gains are LQR's: the policy u = U_t + K_t (x - X_t) equals K x + k
    torch.testing.assert_close(res.K, ref.K, rtol=1e-8, atol=1e-10)
    # a second iteration finds nothing to improve
    res2 = ilqr(dyn, cost, x0, torch.zeros(T, 2, dtype=F64), ILQRConfig(max_iterations=5))
    assert bool(res2.converged) and res2.iterations <= 2


def test_batched_equals_per_problem() -> None:
    A, B, c, Q, R, dyn, cost = _lq()
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(5, 4, generator=gen, dtype=F64) * 2 - 1
    U0 = torch.randn(5, 12, 2, generator=gen, dtype=F64)
    cfg = ILQRConfig(u_min=-1.0, u_max=1.0, max_iterations=30)
    batched = ilqr(dyn, cost, x0, U0, cfg)
    assert batched.U.shape == (5, 12, 2) and batched.K is not None and batched.K.shape == (5, 12, 2, 4)
    for i in range(5):
        single = ilqr(dyn, cost, x0[i], U0[i], cfg)
        torch.testing.assert_close(batched.U[i], single.U, rtol=1e-9, atol=1e-9)
        assert float(batched.cost[i]) == pytest.approx(float(single.cost), rel=1e-10)


def _swing_up_problem(T: int = 80):
    def cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return -pendulum_reward(x, u)

    def final(x: torch.Tensor) -> torch.Tensor:
        return 100.0 * (wrap_angle(x[..., 0]) ** 2 + 0.1 * x[..., 1] ** 2)

    return cost, final, torch.tensor([math.pi, 0.0], dtype=F64), T


def _lbfgs(cost, final, x0: torch.Tensor, U0: np.ndarray) -> float:
    def f(u: np.ndarray) -> tuple[float, np.ndarray]:
        U = torch.tensor(u, dtype=F64, requires_grad=True)[:, None]
        J = trajectory_cost(cost, rollout(pendulum_dynamics, x0, U), U, final)
        (g,) = torch.autograd.grad(J, U)
        return float(J.detach()), g[:, 0].numpy()

    r = scipy.optimize.minimize(f, U0, jac=True, method="L-BFGS-B", bounds=[(-3.0, 3.0)] * len(U0),
                                options={"maxiter": 3000})
    return float(r.fun)


@pytest.mark.parametrize("u0", [1.0, 0.0])
def test_pendulum_swing_up_from_hanging(u0: float) -> None:
    cost, final, x0, T = _swing_up_problem()
    U0 = np.full(T, u0)
    res = ilqr(pendulum_dynamics, cost, x0, torch.tensor(U0, dtype=F64)[:, None],
               ILQRConfig(u_min=-3.0, u_max=3.0, max_iterations=200), final_cost=final)
    assert bool(res.converged)
    assert float(res.U.abs().max()) <= 3.0
    phi, phi_dot = float(wrap_angle(res.X[-1, 0])), float(res.X[-1, 1])
    assert abs(phi) < 0.05 and abs(phi_dot) < 0.1
    # the constraint is active somewhere: the swing-up needs the full torque
    assert float(res.U.abs().max()) == pytest.approx(3.0)
    reference = _lbfgs(cost, final, x0, U0)
    # Both are local methods on a non-convex problem. From U0 = 1 both find the same optimum;
    # from U0 = 0 L-BFGS-B lands in a neighbouring one 0.27 % lower (measured: 506.44 vs 507.78).
    assert float(res.cost) <= reference * 1.003


def test_real_time_iteration_from_given_nominal_states() -> None:
    """``X0``: linearise around given states instead of rolling ``U0`` out first.

    With the states of ``U0``'s own rollout it is the plain solve; with stale ones (a shifted,
    perturbed plan, as in MPC) the result is still a trajectory of the model from ``x0``, and
    never costs more than the reference: the nominal's feedback law rolled out from ``x0``.
    """
    cost, final, x0, T = _swing_up_problem(T=40)
    cfg = ILQRConfig(u_min=-3.0, u_max=3.0, max_iterations=1)
    U0 = torch.full((T, 1), 1.0, dtype=F64)
    X_own = rollout(pendulum_dynamics, x0, U0)
    plain = ilqr(pendulum_dynamics, cost, x0, U0, cfg, final_cost=final)
    rti = ilqr(pendulum_dynamics, cost, x0, U0, cfg, final_cost=final, X0=X_own)
    torch.testing.assert_close(rti.U, plain.U, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(rti.X, plain.X, rtol=1e-10, atol=1e-12)
    first = float(plain.info["cost_history"][0])
    assert float(rti.info["cost_history"][0]) == pytest.approx(first, rel=1e-12)

    gen = torch.Generator().manual_seed(0)
    stale = X_own + 0.3 * torch.randn(X_own.shape, generator=gen, dtype=F64)
    for iterations in (1, 4):
        box = ILQRConfig(u_min=-3.0, u_max=3.0, max_iterations=iterations)
        res = ilqr(pendulum_dynamics, cost, x0, U0, box, final_cost=final, X0=stale)
        torch.testing.assert_close(res.X[0], x0)
        torch.testing.assert_close(res.X, rollout(pendulum_dynamics, x0, res.U), rtol=1e-12, atol=1e-12)
        assert float(res.cost) == pytest.approx(float(trajectory_cost(cost, res.X, res.U, final)), rel=1e-12)
        history = [float(j) for j in res.info["cost_history"]]
        assert len(history) == iterations + 1 and all(b <= a for a, b in zip(history, history[1:]))
        assert float(res.U.abs().max()) <= 3.0
    assert history[-1] < 0.9 * history[0]  # four iterations improve on the stale plan's tube
    # no step accepted: the plan is the reference rollout itself (not the stale states)
    none = ilqr(pendulum_dynamics, cost, x0, U0, ILQRConfig(u_min=-3.0, u_max=3.0, max_iterations=1,
                                                           min_ratio=1e300), final_cost=final, X0=stale)
    torch.testing.assert_close(none.X, rollout(pendulum_dynamics, x0, none.U), rtol=1e-12, atol=1e-12)
    assert float(none.cost) == pytest.approx(float(none.info["cost_history"][0]), rel=1e-12)
    # batched: each problem's own nominal
    xb = torch.stack((x0, torch.tensor([2.0, 1.0], dtype=F64)))
    Ub = U0.expand(2, T, 1)
    Xb = torch.stack((stale, rollout(pendulum_dynamics, xb[1], U0)))
    batched = ilqr(pendulum_dynamics, cost, xb, Ub, cfg, final_cost=final, X0=Xb)
    for i in range(2):
        single = ilqr(pendulum_dynamics, cost, xb[i], U0, cfg, final_cost=final, X0=Xb[i])
        torch.testing.assert_close(batched.U[i], single.U, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="X0 must be"):
        ilqr(pendulum_dynamics, cost, x0, U0, cfg, X0=X_own[:-1])
    with pytest.raises(ValueError, match="X0 must be finite"):
        ilqr(pendulum_dynamics, cost, x0, U0, cfg, X0=torch.full_like(X_own, math.nan))


def test_box_qp_against_enumerated_active_sets() -> None:
    gen = torch.Generator().manual_seed(3)
    for m in (2, 3):
        M = torch.randn(64, m, m, generator=gen, dtype=F64)
        H = M @ M.transpose(-1, -2) + 0.1 * torch.eye(m, dtype=F64)
        g = torch.randn(64, m, generator=gen, dtype=F64) * 3
        lo, hi = -torch.ones(64, m, dtype=F64), torch.ones(64, m, dtype=F64)
        x, free, ok = box_qp(H, g, lo, hi)
        assert bool(ok.all())
        for b in range(64):
            best = math.inf
            # brute force: every choice of (free / at lower / at upper) per coordinate
            for pattern in itertools.product((0, -1, 1), repeat=m):
                fixed = {i: float(p) for i, p in enumerate(pattern) if p != 0}
                fr = [i for i in range(m) if i not in fixed]
                z = torch.zeros(m, dtype=F64)
                for i, v in fixed.items():
                    z[i] = v
                if fr:
                    Hff = H[b][fr][:, fr]
                    rhs = -(g[b][fr] + H[b][fr][:, list(fixed)] @ z[list(fixed)]) if fixed else -g[b][fr]
                    z[fr] = torch.linalg.solve(Hff, rhs)
                if bool((z >= -1 - 1e-12).all() and (z <= 1 + 1e-12).all()):
                    best = min(best, float(0.5 * z @ H[b] @ z + g[b] @ z))
            val = float(0.5 * x[b] @ H[b] @ x[b] + g[b] @ x[b])
            assert val == pytest.approx(best, rel=1e-7, abs=1e-9)
            assert bool(((x[b] > -1) & (x[b] < 1) | ~free[b]).all())


def test_box_constrained_multi_input_against_lbfgs() -> None:
    A, B, c, Q, R, dyn, cost = _lq()
    T = 15
    x0 = torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=F64)
    res = ilqr(dyn, cost, x0, torch.zeros(T, 2, dtype=F64), ILQRConfig(u_min=-0.5, u_max=0.5))
    assert float(res.U.abs().max()) <= 0.5 + 1e-12

    def f(u: np.ndarray) -> tuple[float, np.ndarray]:
        U = torch.tensor(u.reshape(T, 2), dtype=F64, requires_grad=True)
        J = trajectory_cost(cost, rollout(dyn, x0, U), U)
        (g,) = torch.autograd.grad(J, U)
        return float(J.detach()), g.reshape(-1).numpy()

    r = scipy.optimize.minimize(f, np.zeros(2 * T), jac=True, method="L-BFGS-B", bounds=[(-0.5, 0.5)] * 2 * T)
    # a convex problem: both must find the same global optimum
    assert float(res.cost) == pytest.approx(float(r.fun), rel=1e-6)
    assert bool(res.converged)


@pytest.mark.parametrize(
    "x0, U0, cfg, match",
    [
        (torch.zeros(2, dtype=F64), torch.zeros(5, 1, dtype=F64), ILQRConfig(u_min=[-1.0, -1.0, -1.0]),
         "u_min must be a scalar or have 1 entries"),
        (torch.zeros(3, 2, dtype=F64), torch.zeros(4, 5, 1, dtype=F64), ILQRConfig(), "batch dims"),
        (torch.tensor([math.nan, 0.0], dtype=F64), torch.zeros(5, 1, dtype=F64), ILQRConfig(),
         "x0 must be finite"),
        (torch.zeros(2, dtype=F64), torch.full((5, 1), math.inf, dtype=F64), ILQRConfig(),
         "U0 must be finite"),
        (torch.zeros(2, dtype=F64), torch.zeros(5, 1, dtype=F64), ILQRConfig(u_min=1.0, u_max=-1.0),
         "exceeds"),
    ],
)
def test_bad_input(x0: torch.Tensor, U0: torch.Tensor, cfg: ILQRConfig, match: str) -> None:
    cost, final, _, _ = _swing_up_problem()
    with pytest.raises(ValueError, match=match):
        ilqr(pendulum_dynamics, cost, x0, U0, cfg)


def test_bad_config() -> None:
    with pytest.raises(ValueError, match="max_iterations"):
        ILQRConfig(max_iterations=0)
    with pytest.raises(ValueError, match="alphas"):
        ILQRConfig(alphas=(2.0,))
