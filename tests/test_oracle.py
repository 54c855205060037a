"""Oracle planners on the exact models, the random baseline, and the Gymnasium model adapters."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from envs.gym_models import env_model
from envs.pendulum_swingup import observation, state_from_observation
from mbrl_agents.agents import CEMOracle, ILQROracle, RandomAgent, ScriptedOracle
from mbrl_agents.training import TrainConfig, main, train


@pytest.mark.parametrize("env_id, kwargs", [("mbrl/PendulumSwingUp-v0", {}),
                                            ("mbrl/PendulumSwingUp-v0", {"obs": "angle"}),
                                            ("mbrl/LinearQuadratic-v0", {}), ("Pendulum-v1", {}),
                                            ("mbrl/CartPoleSwingUp-v0", {}),
                                            ("mbrl/CartPoleSwingUp-v0", {"obs": "trig"})])
def test_env_model_reproduces_step(env_id: str, kwargs: dict) -> None:
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    model = env_model(env)
    x = model.state_from_obs(torch.as_tensor(obs, dtype=torch.float64))
    assert env.spec is not None and env.spec.max_episode_steps is not None
    for _ in range(min(60, env.spec.max_episode_steps)):  # within one episode (the cart-pole's is 40)
        a = env.action_space.sample()
        obs, r, *_ = env.step(a)
        u = torch.as_tensor(a, dtype=torch.float64)
        assert float(model.reward(x, u)) == pytest.approx(r, rel=1e-5, abs=1e-5)
        x = model.dynamics(x, u)
        x_obs = model.state_from_obs(torch.as_tensor(obs, dtype=torch.float64))
        assert torch.allclose(model.state_diff(x, x_obs), torch.zeros_like(x), atol=1e-5)


def test_state_from_observation_inverts_observation() -> None:
    x = torch.tensor([[3.0, -1.0], [-2.0, 0.5], [0.1, 4.0]], dtype=torch.float64)
    for mode in ("sincos", "angle"):
        torch.testing.assert_close(state_from_observation(observation(x, mode), mode), x)


def test_env_without_model_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="MountainCarContinuous-v0 exports no model"):
        env_model(gym.make("MountainCarContinuous-v0"))


def test_ilqr_oracle_predicts_like_sb3_and_swings_up() -> None:
    # 120 of the 200 steps: the swing-up takes about 70, and the suite stays quick
    env = Monitor(gym.make("mbrl/PendulumSwingUp-v0", max_episode_steps=120))
    agent = ILQROracle(env, horizon=30, max_iterations=1)
    agent.get_env().seed(0)
    mean, std = evaluate_policy(agent, agent.get_env(), n_eval_episodes=1, deterministic=True)
    assert mean > -800  # random: about -1,150 over 120 steps
    obs = agent.get_env().reset()
    action, state = agent.predict(obs, episode_start=np.array([True]))
    assert action.shape == (1, 1) and state is None
    single, _ = agent.predict(obs[0])
    assert single.shape == (1,)
    with pytest.raises(ValueError, match="non-finite"):
        agent.predict(np.array([np.nan, 0.0, 0.0]))


def test_oracle_on_lq_env_matches_lqr_optimum() -> None:
    from mbrl_agents.control import finite_horizon_lqr

    env = gym.make("mbrl/LinearQuadratic-v0")
    p = env.unwrapped.params
    agent = ILQROracle(env, horizon=30, max_iterations=1)
    obs, _ = env.reset(seed=3)
    ret, start = 0.0, True
    for _ in range(100):
        a, _ = agent.predict(obs, episode_start=np.array([start]))
        start = False
        obs, r, term, trunc, _ = env.step(a)
        ret += r
    # The 100-step LQR optimum bounds every policy. Receding horizon (H = 30 or 50 alike) comes
    # within 2 %: near the episode end the finite-horizon optimum relaxes control, and the
    # observation carries no time-to-go that an MPC could use (measured: 1.8 %).
    x0 = gym.make("mbrl/LinearQuadratic-v0").reset(seed=3)[0]
    sol = finite_horizon_lqr(p.A, p.B, p.Q, p.R, 100, c=p.c)
    v0 = float(x0 @ sol.P[0].numpy() @ x0 + 2 * sol.p[0].numpy() @ x0 + sol.s[0])
    assert ret <= -v0 * (1 - 1e-9)
    assert ret == pytest.approx(-v0, rel=0.025)


def test_random_agent_and_save_load(tmp_path: Path) -> None:
    agent = RandomAgent("Pendulum-v1", seed=1)
    a1 = [agent.predict(np.zeros(3))[0] for _ in range(3)]
    agent.save(tmp_path / "random")
    again = RandomAgent.load(tmp_path / "random", env="Pendulum-v1")
    assert [again.predict(np.zeros(3))[0].tolist() for _ in range(3)] == [a.tolist() for a in a1]
    cem_agent = CEMOracle("mbrl/PendulumSwingUp-v0", horizon=10, population=20, num_elites=5, iterations=1)
    cem_agent.save(tmp_path / "cem")
    loaded = CEMOracle.load(tmp_path / "cem", env="mbrl/PendulumSwingUp-v0")
    assert loaded.config == cem_agent.config
    with pytest.raises(ValueError, match="holds a CEMOracle"):
        ILQROracle.load(tmp_path / "cem", env="mbrl/PendulumSwingUp-v0")


def test_train_cli_runs_oracles_with_zero_timesteps(capsys: pytest.CaptureFixture[str]) -> None:
    summary = train(TrainConfig(algo="random", env="mbrl/PendulumSwingUp-v0", total_timesteps=0,
                                eval_episodes=2, tensorboard_log=None, verbose=0))
    assert summary["eval"][0]["timesteps"] == 0 and summary["final_return_mean"] < -1500
    assert main(["--algo", "ilqr-oracle", "--total-timesteps", "5", "--tensorboard-log", ""]) == 2
    assert "does not learn" in capsys.readouterr().err


def test_scripted_oracle_juggles_in_the_env_s_mode_and_refuses_other_envs(tmp_path: Path) -> None:
    """The ball-paddling reference through train.py's path (evaluate_policy on a VecEnv)."""
    summary = train(TrainConfig(algo="scripted-oracle", env="mbrl/BallPaddle-v0@action_mode=joint_acc",
                                total_timesteps=0, eval_episodes=2, tensorboard_log=None, verbose=0))
    final = summary["eval"][-1]
    assert final["lengths"] == [500, 500] and min(final["bounces"]) >= 15, final
    assert summary["final_return_mean"] > 500  # measured 581-583 over seeds 0-2 (random: 0.7-3.8)
    agent = ScriptedOracle("mbrl/BallPaddle-v0", seed=3)
    agent.save(tmp_path / "scripted")
    assert ScriptedOracle.load(tmp_path / "scripted", env="mbrl/BallPaddle-v0").seed == 3
    with pytest.raises(ValueError, match="only in mbrl/BallPaddle-v0"):
        ScriptedOracle("Pendulum-v1")
