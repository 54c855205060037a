"""The iLQR agent's multi-start solves (cold starts: episode starts and refits).

The planning model is the swing-up's exact dynamics in observation space, so that no model has
to be fitted: the tests exercise the policy's planning, not the ensemble.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import Tensor

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from envs.pendulum_swingup import dynamics as pendulum_dynamics
from mbrl_agents.agents import ILQR
from mbrl_agents.agents.ilqr_mpc import best_of
from mbrl_agents.control import ilqr
from mbrl_agents.types import PlanResult

ENV = "mbrl/PendulumSwingUp-v0"
F64 = torch.float64


def true_step(x: Tensor, u: Tensor) -> Tensor:
    """The swing-up's dynamics on observations ``[cos, sin, phi_dot]``."""
    phi = torch.atan2(x[..., 1], x[..., 0])
    nxt = pendulum_dynamics(torch.stack((phi, x[..., 2]), dim=-1), u)
    return torch.stack((torch.cos(nxt[..., 0]), torch.sin(nxt[..., 0]), nxt[..., 1]), dim=-1)


def obs(phi: float, phi_dot: float) -> Tensor:
    return torch.tensor([[math.cos(phi), math.sin(phi), phi_dot]], dtype=F64)


def policy_on_true_model(seed: int = 0, **kwargs: Any) -> Any:
    """An unfitted ILQR policy planning on the exact model (marked fitted, so that it plans)."""
    settings = {"horizon": 40, "max_iterations": 1, "multi_start": 6, "multi_start_iterations": 3,
                **kwargs}
    pol: Any = ILQR(ENV, seed=seed, **settings).policy
    pol.mean_dynamics = lambda like: true_step
    pol.fitted = True
    return pol


def test_best_of_picks_the_cheapest_start_of_every_system() -> None:
    S, B, T, n, m = 3, 2, 4, 2, 1
    X = torch.arange(S * B, dtype=F64).view(S, B, 1, 1).expand(S, B, T + 1, n)
    U = torch.arange(S * B, dtype=F64).view(S, B, 1, 1).expand(S, B, T, m)
    K = torch.arange(S * B, dtype=F64).view(S, B, 1, 1, 1).expand(S, B, T, m, n)
    cost = torch.tensor([[5.0, 1.0], [2.0, 3.0], [2.0, 0.5]], dtype=F64)
    result = PlanResult(X, U, K, U.clone(), cost, 3, torch.zeros(S, B, dtype=torch.bool), {})
    plan, index = best_of(result)
    assert plan.K is not None
    assert index.tolist() == [1, 2]  # system 0: the first of the two minima
    assert plan.cost.tolist() == [2.0, 0.5]
    assert plan.U.shape == (B, T, m) and plan.X.shape == (B, T + 1, n) and plan.K.shape == (B, T, m, n)
    assert plan.U[:, 0, 0].tolist() == [2.0, 5.0]  # start 1 of system 0 (1 * B + 0), start 2 of system 1
    assert plan.X[:, -1, 1].tolist() == [2.0, 5.0] and plan.K[:, 0, 0, 0].tolist() == [2.0, 5.0]


def test_initial_sequences_cover_mid_bounds_and_seeded_random_ones() -> None:
    pol = policy_on_true_model(seed=3)
    U0 = pol.initial_sequences(2, obs(1.0, 0.0))
    assert U0.shape == (6, 2, 40, 1)
    assert torch.all(U0[0] == 0.0) and torch.all(U0[1] == -3.0) and torch.all(U0[2] == 3.0)
    assert torch.all(U0[3:].abs() <= 3.0) and float(U0[3:].std()) > 1.0
    again = policy_on_true_model(seed=3).initial_sequences(2, obs(1.0, 0.0))
    other = policy_on_true_model(seed=4).initial_sequences(2, obs(1.0, 0.0))
    torch.testing.assert_close(U0, again, rtol=0, atol=0)
    assert not torch.equal(U0[3:], other[3:])
    assert policy_on_true_model(multi_start=2).initial_sequences(1, obs(1.0, 0.0)).shape[0] == 2


def test_multi_start_escapes_the_local_minimum_of_a_cold_start_in_mid_swing() -> None:
    """Mid-swing, iLQR from the zero sequence stalls far above what other starts reach."""
    pol = policy_on_true_model()
    x = obs(2.2, 3.0)
    plan = pol.plan_multi_start(x)
    starts = pol.initial_sequences(1, x)
    singles = torch.stack([ilqr(true_step, pol.cost, x, U0, pol.start_config).cost[0] for U0 in starts])
    assert float(plan.cost[0]) == pytest.approx(float(singles.min()), rel=1e-9)  # the batch = separate solves
    assert float(plan.cost[0]) < 0.7 * float(singles[0])  # the zero start is the bad local minimum
    assert int(plan.info["start"][0]) != 0


def test_episode_starts_and_refits_trigger_a_multi_start_that_keeps_the_old_plan() -> None:
    pol = policy_on_true_model()
    x = obs(2.2, 3.0).numpy()
    pol.predict(x, episode_start=np.array([True]))
    assert pol.last_plan["multi_start"] == 1.0
    pol.predict(x)
    assert pol.last_plan["multi_start"] == 0.0 and pol.last_plan["replanned"] == 1.0
    warm = pol._mpc.plan.U.clone()
    pol.reset_planner()  # what a refit calls
    pol.predict(x)
    assert pol.last_plan["multi_start"] == 1.0
    # the old plan (shifted by the one step taken) is start 0 of the batch: the result is no worse
    start0 = ilqr(true_step, pol.cost, torch.as_tensor(x), torch.cat((warm[:, 1:], warm[:, -1:]), 1),
                  pol.start_config)
    assert float(pol._mpc.plan.cost[0]) <= float(start0.cost[0]) + 1e-9
    pol.predict(x)
    assert pol.last_plan["multi_start"] == 0.0


def test_a_batch_with_one_episode_start_plans_every_system() -> None:
    pol = policy_on_true_model(horizon=20)
    x = np.concatenate((obs(2.2, 3.0).numpy(), obs(-1.8, -2.0).numpy()))
    first, _ = pol.predict(x, episode_start=np.array([True, True]))
    second, _ = pol.predict(x, episode_start=np.array([False, True]))
    assert first.shape == second.shape == (2, 1) and pol.last_plan["multi_start"] == 1.0
    assert np.all(np.abs(second) <= 3.0)


def test_multi_start_planning_is_deterministic_given_the_seed() -> None:
    def run(seed: int) -> tuple[list[float], list[Tensor]]:
        pol = policy_on_true_model(seed=seed, horizon=20)
        actions, start_costs, start = [], [], np.array([True])
        for phi in (2.2, 2.4, 2.6):
            actions.append(float(pol.predict(obs(phi, 3.0).numpy(), episode_start=start)[0][0, 0]))
            start_costs.append(pol._mpc.plan.info["start_costs"])  # every start's cost, random ones too
            pol.reset_planner()
            start = np.array([False])
        return actions, start_costs

    actions, costs = run(0)
    again, costs_again = run(0)
    assert actions == again
    for c, d in zip(costs, costs_again, strict=True):
        torch.testing.assert_close(c, d, rtol=0, atol=0)
    other = run(1)[1][0]
    assert not torch.equal(other[-3:], costs[0][-3:])  # the random starts follow the seed


def test_save_load_keeps_the_pending_multi_start_and_its_random_draws(tmp_path: Path) -> None:
    agent = ILQR(ENV, seed=0, horizon=8, max_iterations=1, multi_start=5, multi_start_iterations=2,
                 ensemble={"members": 2, "hidden": (16, 16), "epochs": 3}, learning_starts=30, refit_every=20)
    agent.learn(60)  # the last refit at 60 steps leaves a stale plan: the next decision is a multi-start
    assert agent.policy.stale
    env = agent.get_env()
    assert env is not None
    o = env.reset()
    agent.save(tmp_path / "ilqr")
    expected = [agent.predict(o)[0] for _ in range(3)]
    loaded = ILQR.load(tmp_path / "ilqr", env=ENV)
    assert loaded.policy.multi_start == 5 and loaded.policy.stale
    got = [loaded.predict(o)[0] for _ in range(3)]
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(e, g)


def test_multi_start_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="multi_start"):
        ILQR(ENV, multi_start=0)
    with pytest.raises(ValueError, match="multi_start"):
        ILQR(ENV, multi_start_iterations=0)


def _closed_loop_return(pol: Any, steps: int) -> tuple[float, list[float]]:
    env = gym.make(ENV)
    o, _ = env.reset(seed=0)
    total, actions, start = 0.0, [], np.array([True])
    for _ in range(steps):
        a, _ = pol.predict(o, episode_start=start)
        start = np.array([False])
        o, r, *_ = env.step(a)
        total += float(r)
        actions.append(float(a[0]))
    return total, actions


def test_real_time_iteration_controls_like_the_full_re_simulation_on_the_exact_model() -> None:
    """On the exact model the previous plan's states are the real ones: the two schemes agree.

    They differ only at the shifted plan's repeated tail, so the swing-up's return agrees to a
    fraction of a percent; the real-time one plans without the initial rollout (fewer model calls).
    """
    full_pol = policy_on_true_model(real_time=False)
    rti_pol = policy_on_true_model(real_time=True)
    calls = {"full": 0, "rti": 0}

    def counting(name: str) -> Any:
        def step(x: Tensor, u: Tensor) -> Tensor:
            calls[name] += 1
            return true_step(x, u)
        return lambda like: step

    full_pol.mean_dynamics, rti_pol.mean_dynamics = counting("full"), counting("rti")
    full, a_full = _closed_loop_return(full_pol, 80)
    rti, a_rti = _closed_loop_return(rti_pol, 80)
    assert full > -600.0  # swung up and held (hanging still would cost pi^2 ~ 9.9 per step: -790)
    assert rti == pytest.approx(full, rel=5e-3)
    assert max(abs(x - y) for x, y in zip(a_full, a_rti, strict=True)) < 0.5
    assert calls["rti"] < 0.6 * calls["full"]


def test_plans_that_can_terminate_start_regularised() -> None:
    # after the alive flag drops, the plan's actions change nothing: Q_uu is singular there, and a
    # plain Newton step (mu 0) would be rejected at every solve's first iteration
    from mbrl_agents.control import ILQRConfig

    ball: Any = ILQR("mbrl/BallPaddle-v0", seed=0, horizon=5).policy
    assert ball.has_termination and ball.config.mu_init == ILQRConfig.mu_min > 0
    swing: Any = ILQR(ENV, seed=0, horizon=5).policy
    assert not swing.has_termination and swing.config.mu_init == 0.0
    own: Any = ILQR("mbrl/BallPaddle-v0", seed=0, horizon=5, ilqr_config={"mu_init": 0.0}).policy
    assert own.config.mu_init == 0.0
