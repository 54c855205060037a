"""Transition data checks, the shared input/target transform, and the linear model."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.buffers import ReplayBuffer

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from mbrl_agents.models import DataError, ForwardModel, IOTransform, LinearModel, Transitions

F64 = torch.float64


def _collect(env_id: str, steps: int, seed: int = 0, **kwargs) -> tuple[ReplayBuffer, gym.Env]:
    env = gym.make(env_id, **kwargs)
    buf = ReplayBuffer(steps, env.observation_space, env.action_space, device="cpu")
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(steps):
        # SB3's buffer stores actions as float32: act with exactly what it stores
        a = env.action_space.sample().astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        buf.add(obs[None], nxt[None], a[None], np.array([r]), np.array([term or trunc]),
                [{"TimeLimit.truncated": trunc and not term}])
        obs = nxt if not (term or trunc) else env.reset()[0]
    return buf, env


def test_linear_model_recovers_the_lq_system() -> None:
    buf, env = _collect("mbrl/LinearQuadratic-v0", 60)
    data = Transitions.from_replay_buffer(buf)
    assert len(data) == 60 and data.state_dim == 4 and data.action_dim == 2
    model = LinearModel()
    metrics = model.fit(data)
    p = env.unwrapped.params
    for est, true in ((model.A, p.A), (model.B, p.B), (model.c, p.c)):
        np.testing.assert_allclose(est.numpy(), true, rtol=1e-8, atol=1e-8)
    assert metrics["train_r2"] > 1 - 1e-12
    assert isinstance(model, ForwardModel)


def test_noise_covariance_and_sampling() -> None:
    gen = np.random.default_rng(0)
    A, B, c = np.array([[0.9, 0.1], [0.0, 0.8]]), np.array([[0.0], [1.0]]), np.array([0.1, -0.2])
    L = np.array([[0.1, 0.0], [0.05, 0.2]])
    X = gen.normal(size=(20000, 2))
    U = gen.normal(size=(20000, 1))
    Xn = X @ A.T + U @ B.T + c + gen.normal(size=(20000, 2)) @ L.T
    data = Transitions(X, U, Xn, np.zeros(20000), np.zeros(20000, dtype=bool))
    model = LinearModel()
    model.fit(data)
    np.testing.assert_allclose(model.Sigma.numpy(), L @ L.T, atol=2e-3)
    x, u = torch.zeros(50000, 2, dtype=F64), torch.zeros(50000, 1, dtype=F64)
    s1 = model.sample(x, u, torch.Generator().manual_seed(1))
    s2 = model.sample(x, u, torch.Generator().manual_seed(1))
    assert torch.equal(s1, s2)
    np.testing.assert_allclose(torch.cov(s1.T).numpy(), model.Sigma.numpy(), atol=2e-3)
    mean, var = model.predict(x[:3], u[:3])
    assert mean.shape == var.shape == (3, 2)
    torch.testing.assert_close(var[0], torch.diagonal(model.Sigma))


def test_exact_moment_matching_against_monte_carlo() -> None:
    buf, _ = _collect("mbrl/LinearQuadratic-v0", 80, noise_std=0.05)
    model = LinearModel()
    model.fit(Transitions.from_replay_buffer(buf))
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(6, generator=g, dtype=F64)
    M = torch.randn(6, 6, generator=g, dtype=F64)
    Sigma = M @ M.T * 0.1 + 0.01 * torch.eye(6, dtype=F64)
    mean, cov, io = model.moment_match(mu, Sigma)
    z = mu + torch.randn(200000, 6, generator=g, dtype=F64) @ torch.linalg.cholesky(Sigma).T
    y = model.sample(z[:, :4], z[:, 4:], g)
    torch.testing.assert_close(mean, y.mean(0), atol=0.01, rtol=0)
    torch.testing.assert_close(cov, torch.cov(y.T), atol=0.02, rtol=0.02)
    io_mc = ((z - z.mean(0)).T @ (y - y.mean(0))) / (len(z) - 1)
    torch.testing.assert_close(io, io_mc, atol=0.02, rtol=0.02)


def test_state_dict_round_trip() -> None:
    buf, _ = _collect("mbrl/LinearQuadratic-v0", 30)
    a = LinearModel(ridge=1e-3)
    a.fit(Transitions.from_replay_buffer(buf))
    b = LinearModel()
    b.load_state_dict(a.state_dict())
    x, u = torch.randn(5, 4, dtype=F64), torch.randn(5, 2, dtype=F64)
    assert torch.equal(a.predict(x, u)[0], b.predict(x, u)[0])


def test_bad_data_names_the_column() -> None:
    obs = np.zeros((10, 3))
    obs[4, 2] = np.nan
    with pytest.raises(DataError, match=r"obs\[:, 2\] \(1 rows\).*row 4"):
        Transitions(obs, np.zeros((10, 1)), np.zeros((10, 3)), np.zeros(10), np.zeros(10, dtype=bool))
    with pytest.raises(DataError, match="reward"):
        Transitions(np.zeros((10, 3)), np.zeros((10, 1)), np.zeros((10, 3)), np.full(10, np.inf),
                    np.zeros(10, dtype=bool))
    with pytest.raises(DataError, match="act must have shape"):
        Transitions(np.zeros((10, 3)), np.zeros((9, 1)), np.zeros((10, 3)), np.zeros(10), np.zeros(10))
    with pytest.raises(DataError, match="at least n \\+ m \\+ 1 = 5"):
        LinearModel().fit(Transitions(np.zeros((4, 3)), np.zeros((4, 1)), np.zeros((4, 3)), np.zeros(4),
                                      np.zeros(4)))
    with pytest.raises(RuntimeError, match="not fitted"):
        LinearModel().predict(torch.zeros(3), torch.zeros(1))


def test_replay_buffer_timeouts_are_not_terminations() -> None:
    buf, _ = _collect("mbrl/PendulumSwingUp-v0", 450)
    data = Transitions.from_replay_buffer(buf)
    assert not bool(data.terminated.any())  # two 200-step time limits, no terminal states


def test_io_transform_angles_and_deltas() -> None:
    t = IOTransform(state_dim=2, action_dim=1, angle_dims=[0])
    x = torch.tensor([[math.pi - 0.05, 1.0]], dtype=F64)
    x_next = torch.tensor([[-math.pi + 0.05, 1.5]], dtype=F64)  # crossed the branch cut
    torch.testing.assert_close(t.delta(x, x_next), torch.tensor([[0.1, 0.5]], dtype=F64))
    assert t.input_dim == 4  # phi_dot, sin phi, cos phi, u
    buf, _ = _collect("mbrl/PendulumSwingUp-v0", 300, obs="angle")
    data = Transitions.from_replay_buffer(buf)
    t.fit(data)
    z = t.inputs(data.obs, data.act)
    torch.testing.assert_close(z.mean(0), torch.zeros(4, dtype=F64), atol=1e-9, rtol=0)
    y = t.targets(data.obs, data.next_obs)
    mean, var = t.next_state(data.obs, y, torch.ones_like(y))
    torch.testing.assert_close(t.delta(data.obs, mean), t.delta(data.obs, data.next_obs))
    assert IOTransform.from_state_dict(t.state_dict()).out_std.tolist() == t.out_std.tolist()
    with pytest.raises(ValueError, match="outside"):
        IOTransform(2, 1, angle_dims=[5])
