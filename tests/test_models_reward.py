"""Reward models: the env's exact reward where exported, a learned one elsewhere."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from mbrl_agents.models import DataError, Transitions
from mbrl_agents.models.reward import LearnedReward, RewardConfig, known_reward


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
    model = LearnedReward(2, 1, RewardConfig(angle_dims=(0,), epochs=150))
    metrics = model.fit(data)
    held, _ = _random_data("mbrl/PendulumSwingUp-v0", 400, seed=7, obs="angle")
    with torch.no_grad():
        err = (model(held.obs, held.act) - held.reward).pow(2).mean().sqrt()
    assert float(err) < 0.1 * float(held.reward.std())  # within 10 % of the reward's spread
    assert metrics["reward_holdout_rmse"] < 0.1 * float(data.reward.std())
    # differentiable and batched, as planners need
    x = held.obs[:5].clone().requires_grad_(True)
    (g,) = torch.autograd.grad(model(x, held.act[:5]).sum(), x)
    assert g.shape == (5, 2) and bool(torch.isfinite(g).all())
    assert model(held.obs.reshape(4, 100, 2), held.act.reshape(4, 100, 1)).shape == (4, 100)
    other = LearnedReward(2, 1, RewardConfig(angle_dims=(0,)))
    other.load_state_dict(model.state_dict())
    assert torch.equal(other(held.obs, held.act), model(held.obs, held.act))


def test_learned_reward_is_seeded_and_leaves_global_rng_alone() -> None:
    data, _ = _random_data("mbrl/LinearQuadratic-v0", 100)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, b = LearnedReward(4, 2, RewardConfig(epochs=5)), LearnedReward(4, 2, RewardConfig(epochs=5))
    assert torch.equal(torch.rand(1), before)
    a.fit(data)
    b.fit(data)
    assert torch.equal(a(data.obs, data.act), b(data.obs, data.act))


def test_too_little_data() -> None:
    data, _ = _random_data("mbrl/LinearQuadratic-v0", 5)
    with pytest.raises(DataError, match="at least 10"):
        LearnedReward(4, 2).fit(data)
