"""Reward models: the env's exact reward where exported, a learned one elsewhere."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from mbrl_agents.models import DataError, Transitions
from mbrl_agents.models.reward import LearnedOutcome, RewardConfig, known_reward


def _random_data(env_id: str, steps: int, seed: int = 0, **kwargs) -> tuple[Transitions, gym.Env]:
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows = []
    for _ in range(steps):
        a = env.action_space.sample()
        nxt, r, term, trunc, _ = env.step(a)
        rows.append((obs, a, nxt, r, term))
        obs = nxt if not (term or trunc) else env.reset()[0]
    o, a, n, r, t = (np.array(c) for c in zip(*rows))
    return Transitions(o, a, n, r, t), env


@pytest.mark.parametrize("env_id", ["mbrl/PendulumSwingUp-v0", "mbrl/LinearQuadratic-v0", "Pendulum-v1"])
def test_known_reward_equals_the_env(env_id: str) -> None:
    data, env = _random_data(env_id, 100)
    fn = known_reward(env)
    assert fn is not None
    d = data.to(torch.float64)
    torch.testing.assert_close(fn(d.obs, d.act), d.reward, rtol=1e-5, atol=1e-5)


def test_no_known_reward_for_an_env_without_a_model() -> None:
    assert known_reward(gym.make("MountainCarContinuous-v0")) is None


def test_learned_reward_fits_the_swing_up_reward() -> None:
    data, _ = _random_data("mbrl/PendulumSwingUp-v0", 2000, obs="angle")
    model = LearnedOutcome(2, 1, RewardConfig(angle_dims=(0,), epochs=150, hidden=(64, 64)))
    metrics = model.fit(data)
    assert not model.terminates and "termination_recall" not in metrics
    held, _ = _random_data("mbrl/PendulumSwingUp-v0", 400, seed=7, obs="angle")
    with torch.no_grad():
        err = (model.reward(held.obs, held.act, held.next_obs) - held.reward).pow(2).mean().sqrt()
    assert float(err) < 0.1 * float(held.reward.std())  # within 10 % of the reward's spread
    assert metrics["reward_holdout_rmse"] < 0.1 * float(data.reward.std())
    # differentiable and batched, as planners need
    x = held.obs[:5].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(model.reward(x, held.act[:5], held.next_obs[:5]).sum(), x)
    assert g.shape == (5, 2) and bool(torch.isfinite(g).all())
    shaped = model(held.obs.reshape(4, 100, 2), held.act.reshape(4, 100, 1), held.next_obs.reshape(4, 100, 2))
    assert shaped[0].shape == shaped[1].shape == (4, 100) and not bool(shaped[1].any())
    other = LearnedOutcome(2, 1, model.config)
    other.load_state_dict(model.state_dict())
    torch.testing.assert_close(other.reward(held.obs, held.act, held.next_obs),
                               model.reward(held.obs, held.act, held.next_obs))


def test_learned_termination_is_calibrated_and_reported_on_held_out_data() -> None:
    data, _ = _random_data("InvertedDoublePendulum-v5", 3000)
    assert bool(data.terminated.any())
    model = LearnedOutcome(9, 1, RewardConfig(max_steps=1500))
    metrics = model.fit(data)
    assert model.terminates
    assert metrics["termination_recall"] > 0.8 and metrics["termination_precision"] > 0.8
    # calibrated: the mean predicted probability near the held-out termination rate
    assert abs(metrics["termination_mean_p"] - metrics["termination_rate"]) < 0.05
    held, _ = _random_data("InvertedDoublePendulum-v5", 1000, seed=5)
    with torch.no_grad():
        p = model.terminal_probability(held.obs, held.act, held.next_obs)
    predicted, truth = p > 0.5, held.terminated
    assert float((predicted == truth).double().mean()) > 0.97
    # the reward jumps by the alive bonus (10) at termination; away from the boundary the expected
    # reward is sharp (the alive rewards' spread is 0.15 here)
    with torch.no_grad():
        reward = model.reward(held.obs, held.act, held.next_obs)
    sure = (p < 0.05) & ~truth  # (the few missed terminations are the recall's business)
    assert float(sure.double().mean()) > 0.7
    err = (reward - held.reward)[sure].pow(2).mean().sqrt()
    assert float(err) < 0.1


def test_refits_are_warm_started_and_bounded() -> None:
    data, _ = _random_data("mbrl/LinearQuadratic-v0", 600)
    model = LearnedOutcome(4, 2, RewardConfig(max_steps=40, batch_size=32, warm_steps=40))
    first = model.fit(data)
    assert first["reward_steps"] <= 40
    second = model.fit(data)
    assert second["reward_holdout_rmse"] < first["reward_holdout_rmse"]  # continued, not restarted
    cold = LearnedOutcome(4, 2, RewardConfig(max_steps=40, batch_size=32, warm_steps=40, warm_start=False))
    cold.fit(data)
    assert cold.fit(data)["reward_holdout_rmse"] > second["reward_holdout_rmse"]


def test_learned_reward_is_seeded_and_leaves_global_rng_alone() -> None:
    data, _ = _random_data("mbrl/LinearQuadratic-v0", 100)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, b = LearnedOutcome(4, 2, RewardConfig(epochs=5)), LearnedOutcome(4, 2, RewardConfig(epochs=5))
    assert torch.equal(torch.rand(1), before)
    a.fit(data)
    b.fit(data)
    args = (data.obs, data.act, data.next_obs)
    assert torch.equal(a.reward(*args), b.reward(*args))


def test_too_little_data() -> None:
    data, _ = _random_data("mbrl/LinearQuadratic-v0", 5)
    with pytest.raises(DataError, match="at least 10"):
        LearnedOutcome(4, 2).fit(data)
