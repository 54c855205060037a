"""The lecture's pendulum: API checks, physics against hand-written references, bad input."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs  # noqa: F401  - registers mbrl/ ids
from envs.pendulum_swingup import (
    PendulumParams,
    PendulumSwingUpEnv,
    dynamics,
    energy,
    observation,
    reward,
    reward_terms,
    wrap_angle,
)

ENV_ID = "mbrl/PendulumSwingUp-v0"


@pytest.mark.parametrize("obs", ["sincos", "angle"])
def test_check_env(obs: str) -> None:
    gym_check_env(gym.make(ENV_ID, obs=obs).unwrapped)
    sb3_check_env(gym.make(ENV_ID, obs=obs))


def test_registration_defaults() -> None:
    env = gym.make(ENV_ID)
    assert env.spec is not None and env.spec.max_episode_steps == 200
    p = env.unwrapped.params
    assert (p.m, p.l, p.g, p.mu, p.dt, p.max_torque) == (1.0, 1.0, 9.81, 0.05, 0.05, 3.0)
    assert p.max_torque < p.m * p.g * p.l  # the swing-up is needed
    assert env.observation_space.shape == (3,)
    assert env.action_space.low[0] == -3.0 and env.action_space.high[0] == 3.0


def _reference_step(phi: float, phi_dot: float, u: float, p: PendulumParams) -> tuple[float, float, float]:
    """The slide's equations written out in plain Python floats, independent of the module."""
    u = min(max(u, -p.max_torque), p.max_torque)
    acc = (-p.mu * phi_dot + p.m * p.g * p.l * math.sin(phi) + u) / (p.m * p.l**2)
    wrapped = (phi + math.pi) % (2 * math.pi) - math.pi
    r = -(wrapped**2) - 0.1 * phi_dot**2 - 0.2 * u**2
    return phi + p.dt * phi_dot + 0.5 * p.dt**2 * acc, phi_dot + p.dt * acc, r


def test_step_matches_equations_and_torch_functions() -> None:
    env = gym.make(ENV_ID, obs="angle").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(200):
        phi, phi_dot = rng.uniform(-4 * math.pi, 4 * math.pi), rng.uniform(-8, 8)
        u = rng.uniform(-4, 4)  # also beyond the limit: clipped
        env.state = np.array([phi, phi_dot])
        obs, r, terminated, truncated, info = env.step(np.array([u], dtype=np.float32))
        u32 = float(np.float32(u))
        ref_phi, ref_dot, ref_r = _reference_step(phi, phi_dot, u32, env.params)
        assert env.state == pytest.approx([ref_phi, ref_dot], rel=1e-12, abs=1e-12)
        assert r == pytest.approx(ref_r, rel=1e-12, abs=1e-12)
        # the env's numpy path is the very same function; the torch path agrees to rounding
        x_np, a_np = np.array([phi, phi_dot]), np.array([u32])
        assert env.state.tolist() == dynamics(x_np, a_np, env.params).tolist()
        assert r == float(reward(x_np, a_np, env.params))
        x, a = torch.from_numpy(x_np), torch.from_numpy(a_np)
        np.testing.assert_allclose(dynamics(x, a, env.params).numpy(), env.state, rtol=1e-14, atol=1e-14)
        assert float(reward(x, a, env.params)) == pytest.approx(r, rel=1e-14, abs=1e-14)
        assert sum(v for k, v in info.items() if k.startswith("reward_")) == r
        assert not terminated and not truncated
        np.testing.assert_allclose(obs, [((ref_phi + math.pi) % (2 * math.pi)) - math.pi, ref_dot],
                                   rtol=1e-6, atol=1e-6)


def test_functions_are_batched_and_differentiable() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 5, 2, generator=gen, dtype=torch.float64)
    u = torch.randn(4, 5, 1, generator=gen, dtype=torch.float64)
    nxt, r = dynamics(x, u), reward(x, u)
    assert nxt.shape == (4, 5, 2) and r.shape == (4, 5)
    for i in range(4):
        for j in range(5):
            assert torch.equal(dynamics(x[i, j], u[i, j]), nxt[i, j])
    assert observation(x, "sincos").shape == (4, 5, 3) and observation(x, "angle").shape == (4, 5, 2)
    xs = x[0, 0].clone().requires_grad_(True)
    us = (0.5 * u[0, 0]).clone().requires_grad_(True)  # inside the torque limit: smooth there
    assert torch.autograd.gradcheck(lambda a, b: dynamics(a, b), (xs, us))
    assert torch.autograd.gradcheck(lambda a, b: reward(a, b), (xs, us))


def test_reward_terms_sum_exactly_and_best_is_upright() -> None:
    x = torch.tensor([[0.0, 0.0], [math.pi, 0.0], [2 * math.pi, 0.0]], dtype=torch.float64)
    u = torch.zeros(3, 1, dtype=torch.float64)
    terms = reward_terms(x, u)
    total = terms["reward_angle"] + terms["reward_velocity"] + terms["reward_control"]
    assert torch.equal(total, reward(x, u))
    r = reward(x, u)
    assert r[0] == 0.0 and r[2] == pytest.approx(0.0, abs=1e-12)
    assert r[1] == pytest.approx(-(math.pi**2))


def test_wrap_angle_range() -> None:
    phi = torch.linspace(-20, 20, 10001, dtype=torch.float64)
    w = wrap_angle(phi)
    assert bool((w >= -math.pi).all() and (w < math.pi).all())
    assert torch.allclose(torch.sin(w), torch.sin(phi), atol=1e-12)
    assert torch.allclose(torch.cos(w), torch.cos(phi), atol=1e-12)


def test_same_seed_same_trajectory() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = gym.make(ENV_ID)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(50):
            obs, *_ = env.step(env.action_space.sample())
            out.append(obs)
        return np.array(out)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_reset_distribution_is_hanging_with_small_noise() -> None:
    env = gym.make(ENV_ID).unwrapped
    states = []
    for seed in range(100):
        env.reset(seed=seed)
        states.append(env.state.copy())
    s = np.array(states)
    assert np.all(np.abs(s[:, 0] - math.pi) <= env.reset_noise)
    assert np.all(np.abs(s[:, 1]) <= env.reset_noise)
    assert s[:, 0].std() > 0.01  # it is random


def _max_energy_drift(dt: float, seconds: float = 1.0) -> float:
    p = PendulumParams(mu=0.0, dt=dt)
    x = torch.tensor([[math.pi - 0.5, 0.0], [2.0, 1.0], [0.3, -2.0]], dtype=torch.float64)
    e0, worst = energy(x, p), 0.0
    for _ in range(int(round(seconds / dt))):
        x = dynamics(x, torch.zeros(3, 1, dtype=torch.float64), p)
        worst = max(worst, float((energy(x, p) - e0).abs().max()))
    return worst


def test_energy_conserved_to_first_order_without_friction() -> None:
    drifts = [_max_energy_drift(dt) for dt in (0.05, 0.025, 0.0125)]
    mgl = 9.81
    assert drifts[0] < 0.2 * mgl
    # first order: halving dt halves the drift over the same time
    for coarse, fine in zip(drifts, drifts[1:]):
        assert 1.7 < coarse / fine < 2.3


def test_friction_dissipates_energy() -> None:
    p = PendulumParams(mu=0.5, dt=0.01)
    x = torch.tensor([math.pi - 1.0, 0.0], dtype=torch.float64)
    e0 = energy(x, p)
    for _ in range(500):
        x = dynamics(x, torch.zeros(1, dtype=torch.float64), p)
    assert energy(x, p) < e0 - 0.5


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_constant_max_torque_cannot_lift_it(sign: float) -> None:
    env = gym.make(ENV_ID, obs="angle")
    env.reset(seed=0)
    env.unwrapped.state = np.array([math.pi, 0.0])
    for _ in range(200):
        obs, *_ = env.step(np.array([sign * 3.0], dtype=np.float32))
        assert abs(obs[0]) > math.pi / 2  # never even reaches horizontal


def test_an_energy_pumping_controller_reaches_upright() -> None:
    """The task is solvable within the torque limit: bang-bang energy pumping swings it up."""
    env = gym.make(ENV_ID, obs="angle")
    env.reset(seed=0)
    p = env.unwrapped.params
    reached = False
    for _ in range(200):
        phi, phi_dot = env.unwrapped.state
        e = 0.5 * p.m * p.l**2 * phi_dot**2 + p.m * p.g * p.l * math.cos(phi)
        u = p.max_torque * np.sign(phi_dot * (p.m * p.g * p.l - e)) if phi_dot != 0 else p.max_torque
        obs, *_ = env.step(np.array([u], dtype=np.float32))
        reached |= abs(obs[0]) < 0.3
    assert reached


@pytest.mark.parametrize(
    "action, match",
    [
        (np.zeros(2, dtype=np.float32), "shape"),
        (np.zeros((1, 1), dtype=np.float32), "shape"),
        (np.array([np.nan], dtype=np.float32), "finite"),
        (np.array([np.inf], dtype=np.float32), "finite"),
        ("left", "numeric"),
    ],
)
def test_bad_actions_raise(action: object, match: str) -> None:
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_constructor_arguments_raise() -> None:
    with pytest.raises(ValueError, match="sincos, angle"):
        PendulumSwingUpEnv(obs="pixels")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_torque"):
        PendulumSwingUpEnv(max_torque=-1.0)
    with pytest.raises(ValueError, match="render_mode"):
        PendulumSwingUpEnv(render_mode="human")


def test_render_rgb_array_headless() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    hanging = env.render()
    env.unwrapped.state = np.array([0.0, 0.0])
    env.step(np.array([3.0], dtype=np.float32))
    upright = env.render()
    assert hanging.shape == (256, 256, 3) and hanging.dtype == np.uint8
    assert not np.array_equal(hanging, upright)
    # the bob is in the lower half when hanging, in the upper half when upright
    blue = lambda img: np.argwhere((img == (77, 77, 204)).all(axis=-1))[:, 0].mean()  # noqa: E731
    assert blue(hanging) > 128 > blue(upright)
