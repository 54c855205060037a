"""PILCO's cart-pole: API checks, physics against scipy and energy, the exact model, bad input."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs  # noqa: F401  - registers mbrl/ ids
from envs.cartpole_swingup import (
    CartPoleParams,
    CartPoleSwingUpEnv,
    dynamics,
    energy,
    observation,
    reward,
    reward_terms,
    state_diff,
    state_from_observation,
)
from envs.gym_models import env_model

ENV_ID = "mbrl/CartPoleSwingUp-v0"


def _pilco_ode(t: float, z: np.ndarray, f: float, p: CartPoleParams) -> list[float]:
    """pilco-matlab's ``dynamics_cp.m`` verbatim: state ``[x, dx, dtheta, theta]``, 0 hanging."""
    big_m, m, ell, b, g = p.cart_mass, p.pole_mass, p.pole_length, p.friction, p.g
    s, c = math.sin(z[3]), math.cos(z[3])
    return [
        z[1],
        (2 * m * ell * z[2] ** 2 * s + 3 * m * g * s * c + 4 * f - 4 * b * z[1])
        / (4 * (big_m + m) - 3 * m * c**2),
        (-3 * m * ell * z[2] ** 2 * s * c - 6 * (big_m + m) * g * s - 6 * (f - b * z[1]) * c)
        / (4 * ell * (m + big_m) - 3 * m * ell * c**2),
        z[2],
    ]


def _reference_step(state: np.ndarray, u: float, p: CartPoleParams, dt: float | None = None) -> np.ndarray:
    """One zero-order-hold step of pilco's ODE by DOP853 at tolerance 1e-12, in our coordinates."""
    x, v, theta, w = state
    u = min(max(u, -p.max_force), p.max_force)
    sol = solve_ivp(_pilco_ode, (0.0, p.dt if dt is None else dt), [x, v, w, theta + math.pi],
                    method="DOP853", rtol=1e-12, atol=1e-12, args=(u, p))
    x, v, w, theta_pilco = sol.y[:, -1]
    return np.array([x, v, theta_pilco - math.pi, w])


def _random_states(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States over a swing-up's range (|theta_dot| <= 12 rad/s) and forces over the whole box."""
    rng = np.random.default_rng(seed)
    high = np.array([2.0, 5.0, math.pi, 12.0])
    return rng.uniform(-high, high, size=(n, 4)), rng.uniform(-10.0, 10.0, size=(n, 1))


@pytest.mark.parametrize("obs", ["state", "trig"])
def test_check_env(obs: str) -> None:
    gym_check_env(gym.make(ENV_ID, obs=obs).unwrapped)
    sb3_check_env(gym.make(ENV_ID, obs=obs))


def test_registration_defaults() -> None:
    env = gym.make(ENV_ID)
    assert env.spec is not None and env.spec.max_episode_steps == 40
    p = env.unwrapped.params
    assert (p.cart_mass, p.pole_mass, p.pole_length, p.friction, p.g, p.dt, p.max_force) == (
        0.5, 0.5, 0.5, 0.1, 9.82, 0.1, 10.0)
    assert env.observation_space.shape == (4,)
    assert gym.make(ENV_ID, obs="trig").observation_space.shape == (5,)
    assert env.action_space == gym.spaces.Box(-10.0, 10.0, (1,), np.float32)
    assert envs.CartPoleSwingUpEnv is CartPoleSwingUpEnv


def test_step_matches_solve_ivp_of_pilcos_equations() -> None:
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    states, forces = _random_states(8, seed=1)
    forces[0] = 13.0  # beyond the limit: clipped
    for x0, u in zip(states, forces):
        env.state = x0.copy()
        obs, r, terminated, truncated, info = env.step(u.astype(np.float32))
        ref = _reference_step(x0, float(np.float32(u[0])), env.params)
        np.testing.assert_allclose(env.state, ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(obs, ref, rtol=1e-6, atol=1e-6)
        assert r == float(reward(x0, u.astype(np.float32).astype(np.float64), env.params))
        assert sum(v for k, v in info.items() if k.startswith("reward_")) == r
        assert not terminated and not truncated


def test_integrator_is_sixth_order() -> None:
    """Halving the sub-step shrinks the error about 2^6 = 64-fold (the RK6 tableau is right)."""
    p = CartPoleParams()
    x0, u = np.array([0.3, -1.0, 2.0, 6.0]), np.array([4.0])
    ref = _reference_step(x0, 4.0, p)
    # (at 2 vs 4 sub-steps the ratio is still pre-asymptotic, about 170; at 6 vs 12 it is 65)
    errors = [np.abs(dynamics(x0, u, CartPoleParams(substeps=n)) - ref).max() for n in (6, 12)]
    assert 45 < errors[0] / errors[1] < 90  # order 5 would give 32, order 7 128


def test_torch_dynamics_equals_numpy_step_batched_and_differentiable() -> None:
    states, forces = _random_states(12, seed=2)
    x, u = torch.from_numpy(states).reshape(3, 4, 4), torch.from_numpy(forces).reshape(3, 4, 1)
    nxt, r = dynamics(x, u), reward(x, u)
    assert nxt.shape == (3, 4, 4) and r.shape == (3, 4) and nxt.dtype == torch.float64
    np_next = np.stack([dynamics(s, f) for s, f in zip(states, forces)]).reshape(3, 4, 4)
    np.testing.assert_allclose(nxt.numpy(), np_next, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(r.numpy(), reward(states, forces).reshape(3, 4), rtol=1e-14, atol=1e-14)
    assert observation(x, "state").shape == (3, 4, 4) and observation(x, "trig").shape == (3, 4, 5)
    xs = x[0, 0].clone().requires_grad_(True)
    us = (0.5 * u[0, 0]).clone().requires_grad_(True)  # inside the force limit: smooth there
    assert torch.autograd.gradcheck(lambda a, b: dynamics(a, b), (xs, us))
    assert torch.autograd.gradcheck(lambda a, b: reward(a, b), (xs, us))
    dynamics(xs, us).sum().backward()
    assert xs.grad is not None and bool(torch.isfinite(xs.grad).all())


def test_reward_terms_sum_exactly_best_upright_worst_hanging() -> None:
    x = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 3.0, 2 * math.pi, -1.0], [0.0, 0.0, math.pi, 0.0],
                      [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    u = torch.zeros(4, 1, dtype=torch.float64)
    terms = reward_terms(x, u)
    assert set(terms) == {"reward_tip"} and torch.equal(terms["reward_tip"], reward(x, u))
    r = reward(x, u)
    assert r[0] == 0.0 and r[1] == pytest.approx(0.0, abs=1e-15)  # velocities do not count
    assert r[2] == pytest.approx(-(1 - math.exp(-1.0 / (2 * 0.25**2))))  # d = 2 l = 1 m
    assert -1.0 < r[2] < -0.999 and -1.0 < r[3] < -0.99
    # the tip geometry: theta > 0 tilts the tip towards -x, so the cart at x = l sin(theta)
    # puts it above x = 0 again, at height l cos(theta)
    tilted = torch.tensor([0.5 * math.sin(0.3), 0.0, 0.3, 0.0], dtype=torch.float64)
    d2 = 0.5**2 * (1 - math.cos(0.3)) ** 2
    assert float(reward(tilted, u[0])) == pytest.approx(math.expm1(-d2 / (2 * 0.25**2)), rel=1e-12)


def test_energy_conserved_without_friction_and_force() -> None:
    """A physics check independent of the ODE solver: E of pilco's dynamics_cp(t, z) is constant."""
    p = CartPoleParams(friction=0.0)
    states, _ = _random_states(20, seed=3)
    x, zero = torch.from_numpy(states), torch.zeros(20, 1, dtype=torch.float64)
    e0 = energy(x, p)
    nxt = dynamics(x, zero, p)
    assert float((energy(nxt, p) - e0).abs().max()) < 1e-6
    assert float((nxt - x).abs().max()) > 0.1  # it did move
    # friction only dissipates: dE/dt = -b x_dot^2
    lossy = dynamics(x, zero, CartPoleParams())
    assert bool((energy(lossy, p) <= e0 + 1e-9).all())


def test_upright_is_an_unstable_equilibrium_and_force_tilts_the_pole() -> None:
    p = CartPoleParams()
    upright, zero = np.zeros(4), np.zeros(1)
    assert np.array_equal(dynamics(upright, zero, p), upright)
    hanging = np.array([0.0, 0.0, math.pi, 0.0])
    np.testing.assert_allclose(dynamics(hanging, zero, p), hanging, atol=1e-12)
    tilted = dynamics(np.array([0.0, 0.0, 0.01, 0.0]), zero, p)
    assert tilted[2] > 0.01  # it falls further
    pushed = dynamics(upright, np.array([5.0]), p)
    assert pushed[0] > 0 and pushed[1] > 0 and pushed[2] > 0  # cart right, tip left behind


def test_observation_modes_and_state_diff() -> None:
    states, _ = _random_states(10, seed=4)
    x = torch.from_numpy(states)
    x[:, 2] += 4 * math.pi  # not wrapped
    for mode in ("state", "trig"):
        back = state_from_observation(observation(x, mode), mode)
        assert torch.allclose(state_diff(back, x), torch.zeros_like(x), atol=1e-12)
    torch.testing.assert_close(state_from_observation(observation(x, "state"), "state"), x)
    a, b = torch.tensor([0.0, 0.0, math.pi - 0.1, 0.0]), torch.tensor([0.0, 0.0, -math.pi + 0.1, 0.0])
    d = state_diff(a, b)
    assert float(d[2]) == pytest.approx(-0.2)
    with pytest.raises(ValueError, match="state, trig"):
        observation(x, "angle")  # type: ignore[arg-type]


@pytest.mark.parametrize("kwargs", [{}, {"obs": "trig"}])
def test_env_model_dimensions_and_bounds(kwargs: dict) -> None:
    """That the exact model reproduces ``step`` is tests/test_oracle.py's, for every env."""
    model = env_model(gym.make(ENV_ID, **kwargs))
    assert model.state_dim == 4 and model.action_low.tolist() == [-10.0]
    assert model.action_high.tolist() == [10.0]


def test_same_seed_same_episode_and_reset_distribution() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = gym.make(ENV_ID)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out, done = [obs], False
        while not done:
            obs, _, term, trunc, _ = env.step(env.action_space.sample())
            out.append(obs)
            done = term or trunc
        return np.array(out)

    first = rollout(3)
    assert first.shape == (41, 4)
    np.testing.assert_array_equal(first, rollout(3))
    assert not np.array_equal(first, rollout(4))
    env = gym.make(ENV_ID).unwrapped
    starts = np.array([env.reset(seed=s)[0] for s in range(200)], dtype=np.float64)
    np.testing.assert_allclose(starts.mean(axis=0), [0, 0, math.pi, 0], atol=0.03)
    np.testing.assert_allclose(starts.std(axis=0), 0.1, rtol=0.2)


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
    with pytest.raises(ValueError, match="state, trig"):
        CartPoleSwingUpEnv(obs="pixels")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_force"):
        CartPoleSwingUpEnv(max_force=-1.0)
    with pytest.raises(ValueError, match="friction"):
        CartPoleSwingUpEnv(friction=-0.1)
    with pytest.raises(ValueError, match="substeps"):
        CartPoleSwingUpEnv(substeps=0)
    with pytest.raises(ValueError, match="render_mode"):
        CartPoleSwingUpEnv(render_mode="human")


def test_render_rgb_array_headless() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    hanging = env.render()
    env.unwrapped.state = np.zeros(4)
    upright = env.render()
    assert hanging.shape == (256, 256, 3) and hanging.dtype == np.uint8
    # the tip is below the pivot when hanging, above it when upright
    blue = lambda img: np.argwhere((img == (77, 77, 204)).all(axis=-1))[:, 0].mean()  # noqa: E731
    assert blue(hanging) > 0.55 * 256 > blue(upright)
