"""The LQ env: API checks, the transition against numpy, the default system's promised properties."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs  # noqa: F401  - registers mbrl/ ids
from envs.linear_quadratic import LinearQuadraticEnv, LQParams, dynamics, reward, reward_terms

ENV_ID = "mbrl/LinearQuadratic-v0"


def test_check_env() -> None:
    gym_check_env(gym.make(ENV_ID).unwrapped)
    sb3_check_env(gym.make(ENV_ID))
    gym_check_env(gym.make(ENV_ID, noise_std=0.1).unwrapped)


def test_step_matches_numpy_and_torch_functions() -> None:
    env = gym.make(ENV_ID).unwrapped
    p = env.params
    x, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        u = rng.uniform(-5, 5, size=2)
        nxt, r, terminated, truncated, info = env.step(u)
        np.testing.assert_allclose(nxt, p.A @ x + p.B @ u + p.c, rtol=1e-13, atol=1e-13)
        assert r == pytest.approx(-(x @ p.Q @ x) - u @ p.R @ u, rel=1e-13)
        assert nxt.tolist() == dynamics(x, u, p).tolist()
        assert r == float(reward(x, u, p))
        xt, ut = torch.from_numpy(x), torch.from_numpy(u)
        np.testing.assert_allclose(dynamics(xt, ut, p).numpy(), nxt, rtol=1e-14, atol=1e-14)
        assert float(reward(xt, ut, p)) == pytest.approx(r, rel=1e-14)
        assert info["reward_state"] + info["reward_control"] == r
        assert not terminated and not truncated
        x = nxt


def test_actions_are_clipped_to_the_box() -> None:
    env = gym.make(ENV_ID).unwrapped
    x, _ = env.reset(seed=0)
    nxt, *_ = env.step(np.array([100.0, -100.0]))
    p = env.params
    np.testing.assert_allclose(nxt, p.A @ x + p.B @ np.array([10.0, -10.0]) + p.c, rtol=1e-13)


def test_batched_functions() -> None:
    x, u = torch.randn(7, 3, 4, dtype=torch.float64), torch.randn(7, 3, 2, dtype=torch.float64)
    assert dynamics(x, u).shape == (7, 3, 4)
    terms = reward_terms(x, u)
    assert torch.equal(terms["reward_state"] + terms["reward_control"], reward(x, u))
    assert torch.allclose(dynamics(x, u)[2, 1], dynamics(x[2, 1], u[2, 1]))


def test_default_system_properties() -> None:
    p = LQParams()
    assert (p.n, p.m) == (4, 2)
    assert np.max(np.abs(np.linalg.eigvals(p.A))) > 1.0  # open-loop unstable
    assert np.any(p.c != 0)
    ctrb = np.hstack([np.linalg.matrix_power(p.A, k) @ p.B for k in range(p.n)])
    assert np.linalg.matrix_rank(ctrb) == p.n  # controllable


def _brute_force_optimal_controls(p: LQParams, x0: np.ndarray, T: int) -> np.ndarray:
    """Minimises sum_t x_t'Qx_t + u_t'Ru_t, t < T, by one linear solve over all T*m controls."""
    n, m = p.n, p.m
    # x_t = Phi_t x0 + sum_{s<t} G_{t,s} u_s + d_t
    phi = [np.eye(n)]
    for _ in range(T - 1):
        phi.append(p.A @ phi[-1])
    G = np.zeros((T, n, T, m))
    d = np.zeros((T, n))
    for t in range(1, T):
        G[t] = np.einsum("ij,jsk->isk", p.A, G[t - 1])
        G[t, :, t - 1, :] = p.B
        d[t] = p.A @ d[t - 1] + p.c
    Gm = G.reshape(T * n, T * m)
    off = np.concatenate([phi[t] @ x0 + d[t] for t in range(T)])
    Qb = np.kron(np.eye(T), p.Q)
    Rb = np.kron(np.eye(T), p.R)
    H = Gm.T @ Qb @ Gm + Rb
    g = Gm.T @ Qb @ off
    return np.linalg.solve(H, -g).reshape(T, m)


def _cost(p: LQParams, x0: np.ndarray, U: np.ndarray) -> float:
    x, total = x0.copy(), 0.0
    for u in U:
        total += x @ p.Q @ x + u @ p.R @ u
        x = p.A @ x + p.B @ u + p.c
    return float(total)


def test_brute_force_reference_is_a_minimum() -> None:
    p, x0 = LQParams(), np.array([1.0, -0.5, 0.3, 0.8])
    U = _brute_force_optimal_controls(p, x0, 30)
    rng = np.random.default_rng(0)
    best = _cost(p, x0, U)
    assert all(_cost(p, x0, U + 1e-3 * rng.standard_normal(U.shape)) > best for _ in range(20))


def test_optimal_controls_never_saturate_from_reset_distribution() -> None:
    env = gym.make(ENV_ID)
    p, bound = env.unwrapped.params, env.action_space.high
    T = env.spec.max_episode_steps
    worst = 0.0
    for seed in range(40):
        x0, _ = env.reset(seed=seed)
        U = _brute_force_optimal_controls(p, x0, T)
        worst = max(worst, float(np.max(np.abs(U) / bound)))
    # the corners of the reset box are the hardest starts
    for corner in np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).reshape(4, -1).T:
        U = _brute_force_optimal_controls(p, corner, T)
        worst = max(worst, float(np.max(np.abs(U) / bound)))
    assert worst < 0.8, f"optimal control reaches {worst:.0%} of the action bound"


def test_noise_is_seeded() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = gym.make(ENV_ID, noise_std=0.05)
        x, _ = env.reset(seed=seed)
        out = [x]
        for _ in range(20):
            x, *_ = env.step(np.zeros(2))
            out.append(x)
        return np.array(out)

    np.testing.assert_array_equal(rollout(0), rollout(0))
    assert not np.array_equal(rollout(0), rollout(1))
    noiseless = gym.make(ENV_ID)
    x, _ = noiseless.reset(seed=0)
    x1, *_ = noiseless.step(np.zeros(2))
    assert not np.allclose(rollout(0)[1], x1)


def test_time_limit() -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    truncs = [env.step(np.zeros(2))[3] for _ in range(100)]
    assert truncs[-1] and not any(truncs[:-1])
    direct = LinearQuadraticEnv(max_episode_steps=3)
    direct.reset(seed=0)
    assert [direct.step(np.zeros(2))[3] for _ in range(3)] == [False, False, True]


def test_custom_system() -> None:
    env = LinearQuadraticEnv(A=[[1.1]], B=[[1.0]])
    assert env.observation_space.shape == (1,) and env.action_space.shape == (1,)
    x, _ = env.reset(seed=0)
    nxt, r, *_ = env.step(np.array([0.5]))
    assert nxt[0] == pytest.approx(1.1 * x[0] + 0.5)
    assert r == pytest.approx(-x[0] ** 2 - 0.1 * 0.25)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(A=np.eye(3), B=np.ones((2, 1))), "B must have shape"),
        (dict(A=np.ones((2, 3)), B=np.ones((2, 1))), "square"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), R=-np.eye(1)), "positive definite"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), Q=np.array([[1.0, 2.0], [0.0, 1.0]])), "symmetric"),
        (dict(A=np.eye(2)), "B must be given"),
        (dict(noise_std=-1.0), "noise_std"),
        (dict(render_mode="human"), "render_mode"),
        (dict(A=[[np.nan]], B=[[1.0]]), "finite"),
    ],
)
def test_bad_systems_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LinearQuadraticEnv(**kwargs)


@pytest.mark.parametrize("action", [np.zeros(3), np.array([np.nan, 0.0]), np.zeros((2, 1))])
def test_bad_actions_raise(action: np.ndarray) -> None:
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape|finite"):
        env.step(action)


def test_render_and_sb3_vec_env() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(ENV_ID, n_envs=2, seed=0)  # SB3 asks for render_mode="rgb_array"
    venv.reset()
    venv.step(np.ones((2, 2)))
    frame = gym.make(ENV_ID, render_mode="rgb_array")
    frame.reset(seed=0)
    img = frame.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8 and (img != 255).any()
