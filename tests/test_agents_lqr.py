"""The LQR agent is exact on the LQ env; the stationary affine law is the long-horizon limit."""

from __future__ import annotations

import numpy as np
import torch

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from envs.linear_quadratic import LQParams
from mbrl_agents.agents import LQR
from mbrl_agents.agents.lqr import stationary_affine_lqr
from mbrl_agents.control.lqr import finite_horizon_lqr


def _true() -> tuple[torch.Tensor, ...]:
    p = LQParams()
    return tuple(torch.tensor(np.array(a), dtype=torch.float64) for a in (p.A, p.B, p.c, p.Q, p.R))


def test_stationary_affine_law_is_the_long_horizon_limit() -> None:
    A, B, c, Q, R = _true()
    n, m = B.shape
    g = torch.Generator().manual_seed(0)
    N = 0.01 * torch.randn(n, m, generator=g, dtype=torch.float64)
    q, r = torch.randn(n, generator=g, dtype=torch.float64), torch.randn(m, generator=g, dtype=torch.float64)
    K, k = stationary_affine_lqr(A, B, c, Q, R, N, q, r)
    long = finite_horizon_lqr(A, B, Q, R, 400, c=c, q=q, r=r, N=N)
    torch.testing.assert_close(K, long.K[0], atol=1e-9, rtol=1e-7)
    torch.testing.assert_close(k, long.k[0], atol=1e-9, rtol=1e-7)


def test_lqr_agent_recovers_the_true_finite_horizon_law() -> None:
    agent = LQR("mbrl/LinearQuadratic-v0", seed=0, learning_starts=20, refit_every=20)
    agent.learn(40)
    pol = agent.policy
    assert pol.mode == "finite" and pol.episode_steps == 100
    A, B, c, Q, R = _true()
    Qh, Rh, Nh, qh, rh = pol.cost_terms()
    torch.testing.assert_close(Qh, Q)
    torch.testing.assert_close(Rh, R, atol=1e-7, rtol=0)  # plus action_reg
    assert float(Nh.abs().max()) == 0 and float(qh.abs().max()) == 0 and float(rh.abs().max()) == 0
    truth = finite_horizon_lqr(A, B, Q, R, 100, c=c)
    torch.testing.assert_close(pol.K, truth.K, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(pol.k, truth.k, atol=1e-6, rtol=1e-6)


def test_time_index_follows_episode_starts() -> None:
    agent = LQR("mbrl/LinearQuadratic-v0", seed=0, learning_starts=20, refit_every=20)
    agent.learn(40)
    pol = agent.policy
    obs = np.zeros((1, 4))
    a0, _ = agent.predict(obs, episode_start=np.array([True]))
    a1, _ = agent.predict(obs, episode_start=np.array([False]))
    a0_again, _ = agent.predict(obs, episode_start=np.array([True]))
    np.testing.assert_allclose(a0, pol.k[0].numpy()[None], atol=1e-6)
    np.testing.assert_allclose(a1, pol.k[1].numpy()[None], atol=1e-6)
    np.testing.assert_array_equal(a0, a0_again)


def test_lqr_agent_within_one_percent_of_true_model_lqr_after_200_steps() -> None:
    """The issue's target, measured: the same evaluation episodes, learned vs true matrices."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    agent = LQR("mbrl/LinearQuadratic-v0", seed=0)  # shipped defaults: 100 random steps, refit every 50
    agent.learn(200)
    env_id = "mbrl/LinearQuadratic-v0"
    learned, _ = evaluate_policy(agent, make_vec_env(env_id, seed=7), n_eval_episodes=5)
    A, B, c, Q, R = _true()
    truth = finite_horizon_lqr(A, B, Q, R, 100, c=c)
    agent.policy.K, agent.policy.k = truth.K, truth.k
    true_return, _ = evaluate_policy(agent, make_vec_env(env_id, seed=7), n_eval_episodes=5)
    assert abs(learned - true_return) <= 0.01 * abs(true_return), (learned, true_return)
