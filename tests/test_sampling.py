"""CEM, iCEM and MPPI against independent references: a brute-force LQ optimum, rollouts, numpy."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from envs.pendulum_swingup import dynamics as pendulum_dynamics
from envs.pendulum_swingup import reward as pendulum_reward
from mbrl_agents.control.rollout import rollout, trajectory_cost
from mbrl_agents.control.sampling import (
    CEMConfig,
    ICEMConfig,
    MPPIConfig,
    cem,
    coloured_noise,
    icem,
    mppi,
)
from mbrl_agents.types import PlanResult

# --- the linear-quadratic test problem: a 1-D double integrator ------------------------------

DT = 0.1
T = 15
Q_POS, Q_VEL, R_U, Q_FINAL = 1.0, 0.1, 0.1, 1.0
F64 = torch.float64


def di_dynamics(x: Tensor, u: Tensor) -> Tensor:
    """x' = [[1, dt], [0, 1]] x + [0, dt] u, written elementwise; ``(..., 2), (..., 1) -> (..., 2)``."""
    p, v = x[..., 0], x[..., 1]
    return torch.stack((p + DT * v, v + DT * u[..., 0]), dim=-1)


def di_cost(x: Tensor, u: Tensor) -> Tensor:
    """x^T diag(Q_POS, Q_VEL) x + R_U u^2; ``(..., 2), (..., 1) -> (...)``."""
    return Q_POS * x[..., 0] ** 2 + Q_VEL * x[..., 1] ** 2 + R_U * u[..., 0] ** 2


def di_final(x: Tensor) -> Tensor:
    """Q_FINAL |x|^2; ``(..., 2) -> (...)``."""
    return Q_FINAL * (x[..., 0] ** 2 + x[..., 1] ** 2)


def lq_optimum(x0: np.ndarray, horizon: int = T) -> tuple[np.ndarray, float]:
    """The exact open-loop optimum by a linear solve over the stacked controls.

    With ``x_t = F_t x0 + G_t U`` the total cost is ``U^T H U + 2 g^T U + c``; its minimiser solves
    ``H U = -g``.

    Args:
        x0: ``(2,)`` initial state.
        horizon: ``T``.

    Returns:
        ``U* (T,)`` and the optimal cost.
    """
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[0.0], [DT]])
    F = [np.eye(2)]
    G = [np.zeros((2, horizon))]
    for t in range(horizon):
        F.append(A @ F[-1])
        Gt = A @ G[-1]
        Gt[:, t : t + 1] += B
        G.append(Gt)
    W = [np.diag([Q_POS, Q_VEL])] * horizon + [Q_FINAL * np.eye(2)]
    H = R_U * np.eye(horizon)
    g = np.zeros(horizon)
    c = 0.0
    for Ft, Gt, Wt in zip(F, G, W):
        H += Gt.T @ Wt @ Gt
        g += Gt.T @ Wt @ Ft @ x0
        c += float(x0 @ Ft.T @ Wt @ Ft @ x0)
    U = np.linalg.solve(H, -g)
    return U, float(U @ H @ U + 2 * g @ U + c)


def total_cost(x0: Tensor, U: Tensor) -> Tensor:
    """The reference cost of a plan, through the shared rollout module; ``(..., 2), (..., T, 1) -> (...)``."""
    return trajectory_cost(di_cost, rollout(di_dynamics, x0, U), U, di_final)


Planner = Callable[..., PlanResult]
CONFIG_TYPES: dict[Any, Any] = {cem: CEMConfig, icem: ICEMConfig, mppi: MPPIConfig}


def make_config(planner: Planner, **kw: Any) -> Any:
    """The planner's config; CEM/iCEM get a tenth of the population (at least 2) as elites."""
    if planner is not mppi:
        kw.setdefault("num_elites", max(2, kw.get("population", 100) // 10))
    return CONFIG_TYPES[planner](**kw)

#: Budgets at which each planner should come within a few percent of the LQ optimum.
LQ_CASES: dict[str, tuple[Planner, Any, float]] = {
    "cem": (cem, CEMConfig(population=200, num_elites=20, iterations=10, init_std=2.0), 0.01),
    "icem": (
        icem,
        ICEMConfig(population=200, num_elites=20, iterations=15, init_std=2.0, beta=1.0),
        0.02,
    ),
    "mppi": (mppi, MPPIConfig(population=300, iterations=10, noise_sigma=0.5, lambda_=0.05), 0.01),
}


def test_lq_reference_is_the_minimum() -> None:
    x0 = np.array([1.0, 0.0])
    U_star, J_star = lq_optimum(x0)
    x0_t, U_t = torch.tensor(x0), torch.tensor(U_star)[:, None]
    assert float(total_cost(x0_t, U_t)) == pytest.approx(J_star, rel=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(20):
        dU = torch.tensor(rng.normal(scale=0.1, size=(T, 1)))
        assert float(total_cost(x0_t, U_t + dU)) > J_star
    assert float(total_cost(x0_t, torch.zeros(T, 1, dtype=F64))) > 1.5 * J_star  # not a trivial problem


@pytest.mark.parametrize("name", list(LQ_CASES))
def test_planner_reaches_the_lq_optimum(name: str) -> None:
    planner, config, tol = LQ_CASES[name]
    x0 = np.array([1.0, 0.0])
    _, J_star = lq_optimum(x0)
    x0_t = torch.tensor(x0)
    res = planner(di_dynamics, di_cost, x0_t, torch.zeros(T, 1, dtype=F64), config, final_cost=di_final)
    assert res.U.shape == (T, 1) and res.X.shape == (T + 1, 2) and res.cost.shape == ()
    assert res.K is None and res.k is None
    assert J_star <= float(res.cost) <= (1 + tol) * J_star
    # X and cost are those of U, checked against the shared rollout module
    torch.testing.assert_close(res.X, rollout(di_dynamics, x0_t, res.U), rtol=0, atol=0)
    torch.testing.assert_close(res.cost, total_cost(x0_t, res.U), rtol=1e-12, atol=0)
    assert res.info["cost_history"].shape == (res.iterations,)
    assert res.iterations == config.iterations


def test_more_cem_iterations_never_give_a_worse_best_cost() -> None:
    x0, U0 = torch.tensor([1.0, 0.0], dtype=F64), torch.zeros(T, 1, dtype=F64)
    base = CEMConfig(population=100, num_elites=10, iterations=12, init_std=2.0, keep_elites_fraction=0.2)
    res = cem(di_dynamics, di_cost, x0, U0, base, final_cost=di_final)
    history = res.info["cost_history"]
    assert torch.all(history[1:] <= history[:-1]), history
    assert history[-1] < history[0]
    assert float(res.info["best_cost"]) == float(history.min())
    # runs with more iterations (same seed) continue the shorter ones: the best cost never rises
    plain = dataclasses.replace(base, keep_elites_fraction=0.0)
    best = [
        float(cem(di_dynamics, di_cost, x0, U0, dataclasses.replace(plain, iterations=k),
                  final_cost=di_final).info["best_cost"])
        for k in (1, 2, 4, 8)
    ]
    assert best == sorted(best, reverse=True) and best[-1] < best[0]


def test_icem_history_non_increasing_with_kept_elites() -> None:
    x0, U0 = torch.tensor([1.0, 0.0], dtype=F64), torch.zeros(T, 1, dtype=F64)
    cfg = ICEMConfig(population=100, num_elites=10, iterations=8, init_std=2.0, keep_elites_fraction=0.3)
    res = icem(di_dynamics, di_cost, x0, U0, cfg, final_cost=di_final)
    history = res.info["cost_history"]
    assert torch.all(history[1:] <= history[:-1]), history
    # return_best: the plan is the best sample, its fresh cost equals the best cost seen
    assert float(history[-1]) == float(res.info["best_cost"])
    assert float(res.cost) == pytest.approx(float(history[-1]), rel=1e-12)


def test_icem_population_decay_and_elites() -> None:
    x0, U0 = torch.tensor([1.0, 0.0], dtype=F64), torch.zeros(T, 1, dtype=F64)
    cfg = ICEMConfig(population=100, num_elites=8, iterations=6, population_decay=1.5, min_std=0.0)
    res = icem(di_dynamics, di_cost, x0, U0, cfg, final_cost=di_final)
    assert res.info["population_sizes"] == [max(int(100 * 1.5**-i), 16) for i in range(6)]
    assert res.info["population_sizes"][-1] == 16
    assert res.info["elites"].shape == (8, T, 1)
    elite_costs = total_cost(x0, res.info["elites"])
    assert torch.all(elite_costs[1:] >= elite_costs[:-1])  # best first


def test_icem_uses_the_passed_elites() -> None:
    x0 = np.array([1.0, 0.0])
    U_star, J_star = lq_optimum(x0)
    x0_t, U0 = torch.tensor(x0), torch.zeros(T, 1, dtype=F64)
    tiny = ICEMConfig(population=4, num_elites=2, iterations=1, keep_elites_fraction=0.5)
    without = icem(di_dynamics, di_cost, x0_t, U0, tiny, final_cost=di_final)
    elites = torch.stack([torch.tensor(U_star)[:, None], torch.zeros(T, 1, dtype=F64)])
    with_elites = icem(di_dynamics, di_cost, x0_t, U0, tiny, final_cost=di_final, elites=elites)
    assert float(without.cost) > 1.05 * J_star
    assert float(with_elites.cost) == pytest.approx(J_star, rel=1e-12)
    # the shifted elites of one call feed the next
    shifted = torch.cat([with_elites.info["elites"][..., 1:, :], with_elites.info["elites"][..., -1:, :]], -2)
    again = icem(di_dynamics, di_cost, x0_t, U0, tiny, final_cost=di_final, elites=shifted)
    assert again.U.shape == (T, 1)


@pytest.mark.parametrize("name", list(LQ_CASES))
def test_determinism(name: str) -> None:
    planner, config, _ = LQ_CASES[name]
    config = dataclasses.replace(config, iterations=2)
    x0, U0 = torch.tensor([1.0, 0.0], dtype=F64), torch.zeros(T, 1, dtype=F64)
    a = planner(di_dynamics, di_cost, x0, U0, config)
    b = planner(di_dynamics, di_cost, x0, U0, config)
    assert torch.equal(a.U, b.U) and torch.equal(a.X, b.X) and torch.equal(a.cost, b.cost)
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    c = planner(di_dynamics, di_cost, x0, U0, config, g1)
    d = planner(di_dynamics, di_cost, x0, U0, config, g2)
    assert torch.equal(c.U, d.U)
    other = planner(di_dynamics, di_cost, x0, U0, dataclasses.replace(config, seed=1))
    assert not torch.equal(a.U, other.U) and not torch.equal(a.U, c.U)


@pytest.mark.parametrize("name", list(LQ_CASES))
def test_batch_of_problems_each_solved(name: str) -> None:
    planner, config, tol = LQ_CASES[name]
    starts = np.array([[1.0, 0.0], [-0.5, 0.5], [0.0, 1.0]])
    x0 = torch.tensor(starts)
    res = planner(di_dynamics, di_cost, x0, torch.zeros(3, T, 1, dtype=F64), config, final_cost=di_final)
    assert res.U.shape == (3, T, 1) and res.X.shape == (3, T + 1, 2)
    assert res.cost.shape == (3,) and res.converged.shape == (3,) and res.converged.dtype == torch.bool
    assert res.info["cost_history"].shape == (res.iterations, 3)
    assert res.info["std"].shape == (3, T, 1)
    for i, start in enumerate(starts):
        U_star, J_star = lq_optimum(start)
        assert J_star <= float(res.cost[i]) <= (1 + 2 * tol) * J_star, (i, float(res.cost[i]), J_star)
        assert float((res.U[i, :, 0] - torch.tensor(U_star)).abs().max()) < 0.5 * np.abs(U_star).max()
    torch.testing.assert_close(res.X[:, 0], x0, rtol=0, atol=0)
    assert not torch.allclose(res.U[0], res.U[1])


@pytest.mark.parametrize("planner", [cem, icem, mppi])
def test_two_batch_dims_and_dtypes(planner: Planner) -> None:
    x0 = torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(0))
    cfg = make_config(planner, population=20, iterations=2)
    res = planner(di_dynamics, di_cost, x0, torch.zeros(2, 3, 5, 1, dtype=F64), cfg)  # U0 cast to x0's
    assert res.U.shape == (2, 3, 5, 1) and res.X.shape == (2, 3, 6, 2) and res.cost.shape == (2, 3)
    assert res.U.dtype == res.X.dtype == res.cost.dtype == torch.float32
    torch.testing.assert_close(res.X, rollout(di_dynamics, x0, res.U))


def _integrator(n: int) -> tuple[Callable[[Tensor, Tensor], Tensor], list[Tensor]]:
    """x' = x + u (n = m), recording every action it is called with."""
    seen: list[Tensor] = []

    def dyn(x: Tensor, u: Tensor) -> Tensor:
        seen.append(u.clone())
        return x + u

    return dyn, seen


def quadratic(target: float) -> Callable[[Tensor, Tensor], Tensor]:
    return lambda x, u: ((x - target) ** 2).sum(-1)


@pytest.mark.parametrize("planner", [cem, icem, mppi])
def test_bounds_respected_by_every_sample(planner: Planner) -> None:
    u_min, u_max = (-1.0, -0.2), (1.0, 0.3)
    cfg = make_config(planner, population=50, iterations=3, u_min=u_min, u_max=u_max)
    dyn, seen = _integrator(2)
    x0, U0 = torch.zeros(2), torch.full((6, 2), 5.0)  # a warm start far outside the box
    far = quadratic(10.0)  # the target pulls against the upper bounds, at every step
    res = planner(dyn, far, x0, U0, cfg, final_cost=lambda x: far(x, x))
    lo, hi = torch.tensor(u_min), torch.tensor(u_max)
    for u in seen:
        assert torch.all(u >= lo) and torch.all(u <= hi)
    assert torch.all(res.U >= lo) and torch.all(res.U <= hi)
    assert float(res.U[..., 1].mean()) > 0.15  # pushed towards the bound (box centre 0.05)
    scalar_cfg = make_config(planner, population=50, iterations=2, u_min=-0.5)
    scalar = planner(dyn, quadratic(-10.0), x0, U0, scalar_cfg)
    assert float(scalar.U.min()) >= -0.5


@pytest.mark.parametrize("planner", [cem, icem, mppi])
def test_particles_average_costs(planner: Planner) -> None:
    K = 4
    offsets = 0.1 * torch.arange(K, dtype=F64)[:, None]  # particle k drifts by 0.1 k per step
    shapes: list[tuple[int, ...]] = []

    def dyn(x: Tensor, u: Tensor) -> Tensor:
        shapes.append(tuple(x.shape))
        return x + u + offsets

    cost = quadratic(1.0)
    x0, U0 = torch.zeros(2, 1, dtype=F64), torch.zeros(2, 5, 1, dtype=F64)
    res = planner(dyn, cost, x0, U0, make_config(planner, population=30, iterations=2, particles=K))
    assert shapes[0][-2:] == (K, 1) and shapes[0][0] == 2 and shapes[-1] == (2, 1, K, 1)
    assert res.X.shape == (2, 6, 1) and res.info["X_particles"].shape == (2, K, 6, 1)
    for k in range(K):  # each particle is the rollout of its own deterministic system
        offset = offsets[k]

        def dyn_k(x: Tensor, u: Tensor, offset: Tensor = offset) -> Tensor:
            return x + u + offset

        torch.testing.assert_close(res.info["X_particles"][:, k], rollout(dyn_k, x0, res.U))
    per_particle = trajectory_cost(cost, res.info["X_particles"], res.U.unsqueeze(-3).expand(2, K, 5, 1))
    torch.testing.assert_close(res.cost, per_particle.mean(-1))
    torch.testing.assert_close(res.X, res.info["X_particles"].mean(-3))


def test_particles_with_stochastic_dynamics() -> None:
    noise_gen = torch.Generator().manual_seed(123)

    def dyn(x: Tensor, u: Tensor) -> Tensor:
        return x + u + 0.1 * torch.randn(x.shape, generator=noise_gen, dtype=x.dtype)

    x0, U0 = torch.zeros(3, 2), torch.zeros(3, 8, 2)
    res = cem(dyn, quadratic(1.0), x0, U0, CEMConfig(population=40, num_elites=5, iterations=3, particles=5))
    assert res.X.shape == (3, 9, 2) and res.U.shape == (3, 8, 2) and res.cost.shape == (3,)
    assert res.info["X_particles"].shape == (3, 5, 9, 2)
    assert torch.isfinite(res.cost).all()
    assert res.info["X_particles"][:, 0].ne(res.info["X_particles"][:, 1]).any()  # particles differ


@pytest.mark.parametrize("particles", [1, 4])
def test_without_the_fresh_rollout_the_plan_keeps_its_own(particles: int) -> None:
    """``fresh_rollout=False``: the same plan, and the rollout and cost it was chosen with.

    On deterministic dynamics (particle ``k`` drifts by ``0.1 k``) those equal a fresh rollout's;
    on stochastic ones ``cost`` is the best sample's own (``info["best_cost"]``) and ``X`` the
    rollout that gave it, one dynamics call per step fewer than the fresh rollout's."""
    offsets = 0.1 * torch.arange(particles, dtype=F64)[:, None]

    def dyn(x: Tensor, u: Tensor) -> Tensor:
        return x + u + (offsets if particles > 1 else 0.0)

    x0, U0 = torch.tensor([[1.0], [-2.0]], dtype=F64), torch.zeros(2, 6, 1, dtype=F64)
    cfg = ICEMConfig(population=30, num_elites=4, iterations=3, particles=particles, seed=3)
    fresh = icem(dyn, quadratic(0.5), x0, U0, cfg)
    own = icem(dyn, quadratic(0.5), x0, U0, dataclasses.replace(cfg, fresh_rollout=False))
    torch.testing.assert_close(own.U, fresh.U)
    torch.testing.assert_close(own.X, fresh.X)
    torch.testing.assert_close(own.cost, fresh.cost)
    if particles > 1:
        torch.testing.assert_close(own.info["X_particles"], fresh.info["X_particles"])

    noise_gen = torch.Generator().manual_seed(5)
    calls = [0]

    def noisy(x: Tensor, u: Tensor) -> Tensor:
        calls[0] += 1
        return x + u + 0.3 * torch.randn(x.shape, generator=noise_gen, dtype=x.dtype)

    res = icem(noisy, quadratic(0.5), x0, U0, dataclasses.replace(cfg, fresh_rollout=False))
    assert calls[0] == 3 * 6  # three iterations of six steps, no seventh rollout
    torch.testing.assert_close(res.cost, res.info["best_cost"])
    X = res.info["X_particles"] if particles > 1 else res.X.unsqueeze(-3)
    U = res.U.unsqueeze(-3).expand(2, X.shape[-3], 6, 1)
    torch.testing.assert_close(trajectory_cost(quadratic(0.5), X, U).mean(-1), res.cost)
    with pytest.raises(ValueError, match="fresh_rollout=False needs return_best=True"):
        CEMConfig(fresh_rollout=False)


@pytest.mark.parametrize("planner", [cem, icem, mppi])
@pytest.mark.parametrize("where", ["dynamics", "cost"])
def test_nan_samples_are_ignored(planner: Planner, where: str) -> None:
    """Samples with any u < -2 give NaN: most of CEM's first population, none near the optimum."""
    limit = -2.0  # the optimum from x0 = (-1, 0) has u >= -0.5

    def dyn(x: Tensor, u: Tensor) -> Tensor:
        x_next = di_dynamics(x, u)
        return torch.where(u < limit, torch.nan, x_next) if where == "dynamics" else x_next

    def cost(x: Tensor, u: Tensor) -> Tensor:
        c = di_cost(x, u)
        return torch.where(u[..., 0] < limit, torch.nan, c) if where == "cost" else c

    _, config, tol = LQ_CASES[planner.__name__]
    x0, U0 = torch.tensor([-1.0, 0.0], dtype=F64), torch.zeros(T, 1, dtype=F64)
    _, J_star = lq_optimum(x0.numpy())
    res = planner(dyn, cost, x0, U0, config, final_cost=di_final)
    assert torch.isfinite(res.cost) and torch.isfinite(res.U).all() and torch.isfinite(res.X).all()
    assert torch.isfinite(res.info["cost_history"]).all()
    assert float(res.U.min()) >= limit
    assert float(res.cost) <= (1 + 2 * tol) * J_star


@pytest.mark.parametrize("planner", [cem, icem, mppi])
def test_all_nan_costs_raise(planner: Planner) -> None:
    x0, U0 = torch.zeros(2, 2), torch.zeros(2, 4, 1)

    def cost(x: Tensor, u: Tensor) -> Tensor:  # NaN for every sample of problem 1 (of 0, 1)
        c = di_cost(x, u)
        bad = torch.tensor([False, True]).view(2, *([1] * (c.ndim - 1)))
        return torch.where(bad, torch.nan, c)

    with pytest.raises(ValueError, match=r"NaN \(or inf\) for every sample of problem\(s\) \[1\]"):
        planner(di_dynamics, cost, x0, U0, make_config(planner))


@pytest.mark.parametrize("planner", [cem, icem, mppi])
def test_input_errors(planner: Planner) -> None:
    cfg = make_config(planner, population=10, iterations=1)
    x0, U0 = torch.zeros(2), torch.zeros(4, 1)

    def run(x: Tensor = x0, U: Tensor = U0, **kw: Any) -> PlanResult:
        return planner(kw.pop("dyn", di_dynamics), kw.pop("cost", di_cost), x, U, cfg, **kw)

    with pytest.raises(ValueError, match="batch dims"):
        run(torch.zeros(3, 2), torch.zeros(2, 4, 1))
    with pytest.raises(ValueError, match="batch dims"):
        run(torch.zeros(3, 2), U0)
    with pytest.raises(ValueError, match="batch dims"):
        run(x0, torch.zeros(3, 4, 1))
    with pytest.raises(ValueError, match="x0 contains NaN"):
        run(torch.tensor([0.0, math.nan]))
    with pytest.raises(ValueError, match="U0 contains NaN or inf"):
        run(U=torch.full((4, 1), math.inf))
    with pytest.raises(ValueError, match="cost"):
        run(cost=lambda x, u: di_cost(x, u)[..., None])  # (..., 1) instead of (...)
    with pytest.raises(ValueError, match="cost"):
        run(cost=lambda x, u: di_cost(x, u).sum())  # one scalar for everything
    with pytest.raises(ValueError, match="final_cost"):
        run(final_cost=lambda x: di_final(x)[..., None])
    with pytest.raises(ValueError, match="dynamics returned shape"):
        run(dyn=lambda x, u: di_dynamics(x, u)[..., :1])
    with pytest.raises(ValueError, match="u_max has 2 entries"):
        planner(di_dynamics, di_cost, x0, U0, dataclasses.replace(cfg, u_max=(1.0, 2.0)))


@pytest.mark.parametrize("config_type", [CEMConfig, ICEMConfig, MPPIConfig])
def test_config_errors(config_type: type) -> None:
    with pytest.raises(ValueError, match="population must be >= 2"):
        config_type(population=1)
    with pytest.raises(ValueError, match="u_min must be <= u_max"):
        config_type(u_min=1.0, u_max=-1.0)
    with pytest.raises(ValueError, match="u_min must be <= u_max"):
        config_type(u_min=(0.0, 2.0), u_max=1.0)
    with pytest.raises(ValueError, match="iterations"):
        config_type(iterations=0)
    with pytest.raises(ValueError, match="particles"):
        config_type(particles=0)
    if config_type is MPPIConfig:
        with pytest.raises(ValueError, match="lambda_"):
            MPPIConfig(lambda_=0.0)
        with pytest.raises(ValueError, match="noise_sigma"):
            MPPIConfig(noise_sigma=(1.0, -1.0))
    else:
        with pytest.raises(ValueError, match="num_elites"):
            config_type(population=10, num_elites=11)
        with pytest.raises(ValueError, match="init_std"):
            config_type(init_std=0.0)
        with pytest.raises(ValueError, match="alpha"):
            config_type(alpha=1.0)


def test_icem_elites_errors() -> None:
    x0, U0 = torch.zeros(2), torch.zeros(4, 1)
    with pytest.raises(ValueError, match="elites must have shape"):
        icem(di_dynamics, di_cost, x0, U0, elites=torch.zeros(4, 1))
    with pytest.raises(ValueError, match="elites must have shape"):
        icem(di_dynamics, di_cost, x0, U0, elites=torch.zeros(3, 5, 1))
    with pytest.raises(ValueError, match="elites contain NaN"):
        icem(di_dynamics, di_cost, x0, U0, elites=torch.full((3, 4, 1), math.nan))


def _lag1_autocorrelation(z: Tensor) -> float:
    """Lag-1 autocorrelation along dim -2 of ``z (N, T, m)``, pooled over samples and dims."""
    a, b = z[:, :-1, :].reshape(-1), z[:, 1:, :].reshape(-1)
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).mean() / (a.std() * b.std()))


@pytest.mark.parametrize("horizon", [30, 31])
def test_coloured_noise_colour_and_variance(horizon: int) -> None:
    gen = torch.Generator().manual_seed(0)
    white = coloured_noise(0.0, (4000, horizon, 2), gen, dtype=F64)
    red = coloured_noise(2.0, (4000, horizon, 2), gen, dtype=F64)
    assert white.shape == red.shape == (4000, horizon, 2)
    assert abs(_lag1_autocorrelation(white)) < 0.02
    assert _lag1_autocorrelation(red) > 0.8
    for z in (white, red):  # unit variance at every step and in every dim, zero mean
        var = z.var(dim=0)
        assert float((var - 1).abs().max()) < 0.1
        assert float(z.mean(dim=0).abs().max()) < 0.1
    # independent across samples and action dims
    corr = torch.corrcoef(torch.stack([red[:, 5, 0], red[:, 5, 1]]))[0, 1]
    assert abs(float(corr)) < 0.05
    assert coloured_noise(2.0, (3, 1, 1), gen).shape == (3, 1, 1)  # a horizon of one step


def test_icem_samples_are_coloured() -> None:
    """The samples iCEM evaluates carry the noise colour (recorded through the dynamics)."""
    for beta, check in ((0.0, lambda r: abs(r) < 0.05), (2.0, lambda r: r > 0.8)):
        dyn, seen = _integrator(1)
        cfg = ICEMConfig(population=2000, num_elites=2, iterations=1, beta=beta, add_mean=False)
        icem(dyn, quadratic(0.0), torch.zeros(1), torch.zeros(30, 1), cfg)
        U = torch.stack(seen[:30], dim=-2)  # (P, T, 1): the population's actions over time
        assert check(_lag1_autocorrelation(U)), beta


def test_pendulum_balance_mpc() -> None:
    """Short MPC sanity check on the true pendulum: CEM holds it upright from a 0.2 rad tilt."""

    def cost(x: Tensor, u: Tensor) -> Tensor:
        return -pendulum_reward(x, u)

    cfg = CEMConfig(population=100, num_elites=10, iterations=5, init_std=1.5, u_min=-3.0, u_max=3.0)
    x = torch.tensor([0.2, 0.0])
    U = torch.zeros(20, 1)
    gen = torch.Generator().manual_seed(0)
    zero_plan_cost = trajectory_cost(cost, rollout(pendulum_dynamics, x, U), U)
    first = cem(pendulum_dynamics, cost, x, U, cfg, gen)
    assert float(first.cost) < 0.5 * float(zero_plan_cost)
    assert float(first.U[0, 0]) < 0  # pushes back against the tilt
    for _ in range(40):
        plan = cem(pendulum_dynamics, cost, x, U, cfg, gen)
        x = pendulum_dynamics(x, plan.U[0])
        U = torch.cat([plan.U[1:], plan.U[-1:]])
    assert abs(float(x[0])) < 0.1 and abs(float(x[1])) < 0.5


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("planner", [cem, icem, mppi])
def test_runs_on_cuda(planner: Planner) -> None:
    x0, U0 = torch.tensor([1.0, 0.0], device="cuda"), torch.zeros(T, 1, device="cuda")
    cfg = make_config(planner, population=50, iterations=2)
    a = planner(di_dynamics, di_cost, x0, U0, cfg)
    b = planner(di_dynamics, di_cost, x0, U0, cfg, torch.Generator(device="cuda").manual_seed(cfg.seed))
    assert a.U.device.type == a.X.device.type == a.cost.device.type == "cuda"
    assert torch.equal(a.U, b.U)
