"""iLQR against LQR (exact on LQ problems), scipy's L-BFGS-B, brute-force box QPs; bad input."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from typing import Any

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
    # a convex problem: both must find the same global optimum
    assert float(res.cost) == pytest.approx(_lbfgs_optimum(dyn, cost, None, x0, T, 2, 0.5), rel=1e-6)
    assert bool(res.converged)


def _lbfgs_optimum(dyn: Any, cost: Any, final: Any, x0: torch.Tensor, T: int, m: int, bound: float,
                   options: dict[str, float] | None = None) -> float:
    """The cost scipy's L-BFGS-B reaches over ``T x m`` actions in ``[-bound, bound]`` from zeros."""

    def f(u: np.ndarray) -> tuple[float, np.ndarray]:
        U = torch.tensor(u.reshape(T, m), dtype=F64, requires_grad=True)
        J = trajectory_cost(cost, rollout(dyn, x0, U), U, final)
        (g,) = torch.autograd.grad(J, U)
        return float(J.detach()), g.reshape(-1).numpy()

    r = scipy.optimize.minimize(f, np.zeros(T * m), jac=True, method="L-BFGS-B",
                                bounds=[(-bound, bound)] * T * m, options=options)
    return float(r.fun)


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


def _bump_problem():
    """A 2-D integrator with a Gaussian-bump cost: concave away from its peak, where x0 starts."""

    def dyn(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + u

    def cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return -torch.exp(-((x - 1.0) ** 2).sum(-1) / 0.5) + 0.01 * (u * u).sum(-1)

    def final(x: torch.Tensor) -> torch.Tensor:
        return -2.0 * torch.exp(-((x - 1.2) ** 2).sum(-1) / 0.3)

    return dyn, cost, final, torch.tensor([0.0, 0.3], dtype=F64), torch.zeros(6, 2, dtype=F64)


def test_convexify_on_a_concave_cost_against_lbfgs() -> None:
    dyn, cost, final, x0, U0 = _bump_problem()
    box = {"u_min": -0.5, "u_max": 0.5}
    for fin in (None, final):
        J0 = float(trajectory_cost(cost, rollout(dyn, x0, U0), U0, fin))
        # the exact Hessian makes Q_uu indefinite: the first iterations are all rejected
        exact = ilqr(dyn, cost, x0, U0, ILQRConfig(max_iterations=3, **box), final_cost=fin)
        assert float(exact.cost) == J0
        # its PSD part keeps every backward pass valid: the first iteration already improves ...
        one = ilqr(dyn, cost, x0, U0, ILQRConfig(max_iterations=1, convexify=True, **box), final_cost=fin)
        assert float(one.cost) < J0 - 1.0
        # ... and the solve converges to the optimum L-BFGS-B finds on the same problem
        res = ilqr(dyn, cost, x0, U0, ILQRConfig(max_iterations=50, convexify=True, **box), final_cost=fin)
        assert bool(res.converged)
        ref = _lbfgs_optimum(dyn, cost, fin, x0, 6, 2, 0.5, options={"ftol": 1e-15, "gtol": 1e-12})
        assert float(res.cost) == pytest.approx(ref, rel=1e-8)


def test_convexify_leaves_convex_problems_exact() -> None:
    A, B, c, Q, R, dyn, cost = _lq()
    x0 = torch.tensor([0.7, -0.2, -0.9, 0.4], dtype=F64)
    U0 = torch.zeros(25, 2, dtype=F64)
    plain = ilqr(dyn, cost, x0, U0, ILQRConfig(max_iterations=1))
    convex = ilqr(dyn, cost, x0, U0, ILQRConfig(max_iterations=1, convexify=True))
    torch.testing.assert_close(convex.U, plain.U, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(convex.K, plain.K, rtol=1e-9, atol=1e-11)


def test_psd_part_against_numpy() -> None:
    from mbrl_agents.control.ilqr import _psd_part

    gen = torch.Generator().manual_seed(4)
    M = torch.randn(7, 5, 5, generator=gen, dtype=F64)
    H = M + M.transpose(-1, -2)
    P = _psd_part(H)
    w, V = np.linalg.eigh(H.numpy())
    torch.testing.assert_close(P, torch.from_numpy((V * np.maximum(w, 0)[:, None, :]) @ V.transpose(0, 2, 1)))
    assert float(torch.linalg.eigvalsh(P).min()) > -1e-12
    assert bool((torch.linalg.eigvalsh(H).min(-1).values < 0).all())  # every test matrix was indefinite
    S = M @ M.transpose(-1, -2)  # already PSD: unchanged
    torch.testing.assert_close(_psd_part(S), S)


def test_box_qp_on_singular_matrices_does_not_raise() -> None:
    # rank-1 Q_uu (a plan's tail where the actions change nothing but one direction), zero gradient:
    # Cholesky may pass on rounding noise, but solving with it would raise (or return noise)
    v = torch.tensor([0.6, -0.8, 0.0], dtype=F64)
    H = (1e-2 * v[:, None] * v[None, :]).expand(4, 3, 3).clone()
    H[1] += torch.diag(torch.tensor([1e-19, 0.0, 2e-19], dtype=F64))
    g = torch.zeros(4, 3, dtype=F64)
    lo, hi = -torch.ones(4, 3, dtype=F64), torch.ones(4, 3, dtype=F64)
    x, free, ok = box_qp(H, g, lo, hi)
    assert not bool(ok.any()) and bool(torch.isfinite(x).all())
    x, free, ok = box_qp(H + 1e-6 * torch.eye(3, dtype=F64), g, lo, hi)  # mu_min's regularisation
    assert bool(ok.all()) and float(x.abs().max()) == 0.0


def test_real_time_iteration_after_a_failed_backward_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    # gains that overflowed (a bad model or an indefinite cost) must not become the reference: it
    # is then U0 re-simulated from x0, and the solve goes on instead of raising
    import importlib

    module = importlib.import_module("mbrl_agents.control.ilqr")
    real = module._backward

    def overflowed(*args, **kwargs):  # type: ignore[no-untyped-def]
        bw = real(*args, **kwargs)
        return replace(bw, K=torch.full_like(bw.K, math.inf), ok=torch.zeros_like(bw.ok))

    monkeypatch.setattr(module, "_backward", overflowed)
    cost, final, x0, T = _swing_up_problem(T=20)
    U0 = torch.full((T, 1), 1.0, dtype=F64)
    stale = rollout(pendulum_dynamics, x0, U0) + 0.3
    res = ilqr(pendulum_dynamics, cost, x0, U0, ILQRConfig(u_min=-3.0, u_max=3.0, max_iterations=2),
               final_cost=final, X0=stale)
    torch.testing.assert_close(res.U, U0)
    torch.testing.assert_close(res.X, rollout(pendulum_dynamics, x0, U0))
    assert math.isfinite(float(res.cost))
