"""The exact MuJoCo task functions against Gymnasium's own ``env.step``, on random rollouts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from envs.gym_tasks import TASKS, task_functions

F64 = torch.float64


def _rollouts(env: gym.Env, steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """``steps`` random transitions (resetting at ends): obs, act, next_obs, reward, terminated."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]] = []
    for _ in range(steps):
        act = env.action_space.sample()
        nxt, rew, term, trunc, _ = env.step(act)
        rows.append((obs, act, nxt, float(rew), bool(term)))
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    return tuple(np.array(col) for col in zip(*rows, strict=True))


#: (env, kwargs, tolerance). InvertedDoublePendulum's env scores MuJoCo's tip site, which ``mj_step``
#: leaves at the last RK4 stage, not at the observed final qpos: up to 6e-5 m apart (measured), so
#: the reward of the observation agrees to ~1e-4, not 1e-6 (see envs/gym_tasks.py).
CASES = [("InvertedDoublePendulum-v5", {}, 5e-4), ("Reacher-v5", {}, 1e-6), ("Pusher-v5", {}, 1e-6),
         ("HalfCheetah-v5", {"exclude_current_positions_from_observation": False}, 1e-6)]


@pytest.mark.parametrize(("env_id", "kwargs", "atol"), CASES)
def test_reward_and_termination_equal_env_step(env_id: str, kwargs: dict[str, object], atol: float) -> None:
    env = gym.make(env_id, **kwargs)
    fns = task_functions(env)
    assert fns is not None and fns.reward is not None and fns.termination is not None
    obs, act, nxt, rew, term = _rollouts(env, 300, seed=3)
    o, a, n = (torch.as_tensor(v, dtype=F64) for v in (obs, act, nxt))
    np.testing.assert_allclose(fns.reward(o, a, n).numpy(), rew, rtol=0, atol=atol)
    assert (fns.termination(n).numpy() == term).all()
    # batched over extra leading dims: the same numbers
    batched = fns.reward(o.reshape(3, 100, -1), a.reshape(3, 100, -1), n.reshape(3, 100, -1))
    np.testing.assert_allclose(batched.reshape(-1).numpy(), rew, rtol=0, atol=atol)
    if env_id == "InvertedDoublePendulum-v5":
        assert term.any(), "the rollouts must contain terminations for the test to mean something"
    env.close()


def test_the_weights_come_from_the_env() -> None:
    env = gym.make("Reacher-v5", reward_control_weight=2.0)
    fns = task_functions(env)
    assert fns is not None and fns.reward is not None
    obs, act, nxt, rew, _ = _rollouts(env, 50, seed=0)
    got = fns.reward(*(torch.as_tensor(v, dtype=F64) for v in (obs, act, nxt))).numpy()
    np.testing.assert_allclose(got, rew, atol=1e-6)


def test_half_cheetah_default_observation_has_no_exact_reward() -> None:
    fns = task_functions(gym.make("HalfCheetah-v5"))
    assert fns is not None and fns.reward is None and "exclude_current_positions" in fns.note
    assert fns.termination is not None and not bool(fns.termination(torch.zeros(4, 17)).any())


def test_other_envs_have_no_entry() -> None:
    assert task_functions(gym.make("Pendulum-v1")) is None
    assert set(TASKS) >= {"InvertedDoublePendulum-v5", "Reacher-v5", "Pusher-v5", "HalfCheetah-v5"}
