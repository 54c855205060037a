"""The SB3 contract of the model-based agents, parametrised over all of them (small budgets)."""

from __future__ import annotations

import base64
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_scalar_tags
from stable_baselines3.common.callbacks import (
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

import mbrl_agents
from mbrl_agents.agents import ILQR, LQR, MBPO, PETS, PILCO, PlanningError

TINY_ENSEMBLE = {"members": 2, "hidden": (16, 16), "epochs": 3}
#: (class, env id, tiny hyper-parameters): one fit at 60 steps, planned steps after it
AGENTS: dict[str, tuple[type[Any], str, dict[str, Any]]] = {
    "lqr": (LQR, "mbrl/LinearQuadratic-v0", {"learning_starts": 30, "refit_every": 20}),
    "ilqr": (ILQR, "Pendulum-v1", {"horizon": 6, "max_iterations": 1, "ensemble": TINY_ENSEMBLE,
                                    "learning_starts": 30, "refit_every": 20}),
    "pets": (PETS, "Pendulum-v1", {"horizon": 5, "population": 12, "iterations": 2, "particles": 2,
                                    "planner_config": {"num_elites": 3}, "ensemble": TINY_ENSEMBLE,
                                    "learning_starts": 30, "refit_every": 20}),
}
#: The planner agents plus MBPO (SB3's SAC on model data): the tests of SB3's contract take all.
ALL_AGENTS: dict[str, tuple[type[Any], str, dict[str, Any]]] = {
    **AGENTS,
    "mbpo": (MBPO, "Pendulum-v1", {"learning_starts": 30, "model_train_freq": 20, "gradient_steps": 1,
                                   "batch_size": 16, "rollouts_per_step": 8, "ensemble": TINY_ENSEMBLE,
                                   "policy_kwargs": {"net_arch": [16, 16]}}),
    # 40-step episodes: one random episode, then the optimised policy (3 L-BFGS evaluations)
    "pilco": (PILCO, "mbrl/CartPoleSwingUp-v0", {"horizon": 5, "n_basis": 5, "max_evaluations": 3,
                                                 "restarts": 0, "time_budget_s": 600.0}),
}
STEPS = 60


def make(name: str, env: Any = None, seed: int = 0, **extra: Any) -> Any:
    cls, env_id, kwargs = ALL_AGENTS[name]
    return cls(env if env is not None else env_id, seed=seed, **{**kwargs, **extra})


@pytest.fixture(scope="module", params=list(AGENTS))
def trained(request: pytest.FixtureRequest) -> tuple[str, Any]:
    agent = make(request.param)
    agent.learn(STEPS)
    return request.param, agent


@pytest.fixture(scope="module", params=list(ALL_AGENTS))
def trained_any(request: pytest.FixtureRequest) -> tuple[str, Any]:
    agent = make(request.param)
    agent.learn(STEPS)
    return request.param, agent


def test_exported_from_the_package() -> None:
    assert mbrl_agents.PETS is PETS and mbrl_agents.ILQR is ILQR and mbrl_agents.LQR is LQR


def test_learn_returns_self_and_plans_after_the_warm_up(trained: tuple[str, Any]) -> None:
    _, agent = trained
    assert agent.num_timesteps == STEPS
    assert agent.policy.ready
    assert "decision_ms" in agent.policy.last_plan


@pytest.mark.parametrize("name", list(ALL_AGENTS))
def test_learn_continues_without_resetting(name: str) -> None:
    agent = make(name)
    assert agent.learn(40, progress_bar=True) is agent
    agent.learn(20, reset_num_timesteps=False)
    assert agent.num_timesteps == 60
    assert agent.replay_buffer.size() == 60


@pytest.mark.parametrize("name", list(AGENTS))
def test_learn_stops_at_its_budget_inside_a_refit_interval(name: str) -> None:
    agent = make(name)  # refits every 20 steps: SB3 alone would collect 60 steps for learn(45)
    agent.learn(45)
    assert agent.num_timesteps == 45 and agent.replay_buffer.size() == 45
    agent.learn(5, reset_num_timesteps=False)
    assert agent.num_timesteps == 50


def test_predict_single_and_batched(trained_any: tuple[str, Any]) -> None:
    _, agent = trained_any
    space = agent.action_space
    obs = agent.get_env().reset()
    single, state = agent.predict(obs[0], deterministic=True)
    assert single.shape == space.shape and state is None
    batch, _ = agent.predict(np.repeat(obs, 3, axis=0))
    assert batch.shape == (3, *space.shape)
    assert np.all(batch >= space.low) and np.all(batch <= space.high)


def test_bad_observations_raise(trained_any: tuple[str, Any]) -> None:
    _, agent = trained_any
    d = agent.observation_space.shape[0]
    with pytest.raises(ValueError, match="shape"):
        agent.predict(np.zeros(d + 1))
    with pytest.raises(ValueError, match="non-finite"):
        agent.predict(np.full(d, np.nan))


def test_save_load_round_trip_gives_identical_actions(trained_any: tuple[str, Any], tmp_path: Path) -> None:
    name, agent = trained_any
    obs = agent.get_env().reset()
    agent.save(tmp_path / "agent")
    expected = [agent.predict(obs, deterministic=True)[0] for _ in range(3)]
    loaded = type(agent).load(tmp_path / "agent", env=ALL_AGENTS[name][1])
    got = [loaded.predict(obs, deterministic=True)[0] for _ in range(3)]
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(e, g)
    assert loaded.num_timesteps == agent.num_timesteps
    if hasattr(agent, "fit_time_s"):  # the run's model-fit time so far resumes with the agent
        assert loaded.fit_time_s == agent.fit_time_s > 0


def test_load_without_env_still_predicts(trained_any: tuple[str, Any], tmp_path: Path) -> None:
    _, agent = trained_any
    agent.save(tmp_path / "agent.zip")
    loaded = type(agent).load(tmp_path / "agent.zip")
    obs = agent.get_env().reset()
    assert loaded.predict(obs)[0].shape == (1, *agent.action_space.shape)


def test_replay_buffer_round_trip(trained: tuple[str, Any], tmp_path: Path) -> None:
    name, agent = trained
    agent.save_replay_buffer(tmp_path / "buffer")
    fresh = make(name)
    fresh.load_replay_buffer(tmp_path / "buffer")
    assert fresh.replay_buffer.size() == agent.replay_buffer.size()
    metrics = fresh.fit_model()
    assert all(np.isfinite(v) for v in metrics.values())
    assert fresh.policy.ready


class _Evil:
    """Unpickling this creates a file: proof that the loader executed code from the zip."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {self.path}",))


def test_load_never_unpickles(trained_any: tuple[str, Any], tmp_path: Path) -> None:
    _, agent = trained_any
    path = tmp_path / "agent.zip"
    agent.save(path)
    marker = tmp_path / "pwned"
    evil = base64.b64encode(cloudpickle.dumps(_Evil(str(marker)))).decode()
    with zipfile.ZipFile(path) as src:
        entries = {n: src.read(n) for n in src.namelist()}
    data = json.loads(entries["data"])
    data["evil"] = {":type:": "<class 'object'>", ":serialized:": evil}
    data["observation_space"][":serialized:"] = evil
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as dst:
        for n, content in entries.items():
            dst.writestr(n, content)
    loaded = type(agent).load(path)
    assert not marker.exists()
    assert loaded.observation_space == agent.observation_space


def test_load_refuses_another_agents_file(trained_any: tuple[str, Any], tmp_path: Path) -> None:
    name, agent = trained_any
    agent.save(tmp_path / "agent.zip")
    other = next(cls for key, (cls, _, _) in ALL_AGENTS.items() if key != name)
    with pytest.raises(ValueError, match="holds a"):
        other.load(tmp_path / "agent.zip")


@pytest.mark.parametrize("name", list(ALL_AGENTS))
def test_same_seed_same_actions(name: str) -> None:
    runs = []
    for _ in range(2):
        agent = make(name, seed=3)
        agent.learn(STEPS)
        obs = agent.get_env().reset()
        runs.append(np.stack([agent.predict(obs)[0] for _ in range(3)]))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("name", list(ALL_AGENTS))
def test_sb3_callbacks_and_evaluate_policy(name: str, tmp_path: Path) -> None:
    env_id = ALL_AGENTS[name][1]
    agent = make(name)
    eval_env = make_vec_env(env_id, n_envs=1, seed=5)
    stop = StopTrainingOnRewardThreshold(reward_threshold=1e9)
    callbacks = CallbackList([
        EvalCallback(eval_env, n_eval_episodes=1, eval_freq=30, callback_on_new_best=stop, warn=False,
                     log_path=str(tmp_path)),
        CheckpointCallback(save_freq=30, save_path=str(tmp_path / "ckpt"), name_prefix="agent"),
    ])
    agent.learn(STEPS, callback=callbacks)
    saved = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert saved == ["agent_30_steps.zip", "agent_60_steps.zip"]
    type(agent).load(tmp_path / "ckpt" / "agent_60_steps.zip", env=env_id)
    mean, std = evaluate_policy(agent, eval_env, n_eval_episodes=1)
    assert np.isfinite(mean) and np.isfinite(std)


def test_stop_training_on_reward_threshold_stops() -> None:
    agent = make("lqr")
    eval_env = make_vec_env("mbrl/LinearQuadratic-v0", n_envs=1, seed=5)
    stop = StopTrainingOnRewardThreshold(reward_threshold=-1e12)  # any return beats it
    agent.learn(200, callback=EvalCallback(eval_env, n_eval_episodes=1, eval_freq=50,
                                           callback_on_new_best=stop, warn=False))
    assert agent.num_timesteps == 50


@pytest.mark.parametrize("name", list(ALL_AGENTS))
def test_two_parallel_envs(name: str) -> None:
    env = make_vec_env(ALL_AGENTS[name][1], n_envs=2, seed=0)
    agent = make(name, env=env)
    agent.learn(2 * STEPS)
    assert agent.num_timesteps == 2 * STEPS
    actions, _ = agent.predict(env.reset())
    assert actions.shape == (2, *agent.action_space.shape)


def test_tensorboard_gets_sb3_model_and_plan_keys(tmp_path: Path) -> None:
    agent = make("pets", tensorboard_log=str(tmp_path))
    agent.learn(400, log_interval=1, tb_log_name="pets")
    assert_scalar_tags(tmp_path, ("rollout/ep_rew_mean", "time/fps", "model/train_loss", "model/holdout_nll",
                                  "model/holdout_mse", "plan/decision_ms", "plan/iterations",
                                  "plan/predicted_return"))


def test_a_diverging_model_gives_a_clear_error(trained: tuple[str, Any],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    name, agent = trained
    obs = agent.get_env().reset()
    if name == "lqr":
        monkeypatch.setattr(agent.policy, "K", torch.full_like(agent.policy.K, float("nan")))
    else:
        model = agent.policy.model

        def nan_predict(x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            nan = torch.full((*torch.broadcast_shapes(x.shape[:-1], u.shape[:-1]), x.shape[-1]),
                             float("nan"), dtype=x.dtype)
            return nan, nan

        monkeypatch.setattr(model, "predict", nan_predict)
        monkeypatch.setattr(model, "predict_mean", lambda x, u: nan_predict(x, u)[0])
        monkeypatch.setattr(model, "mean_function", lambda *a, **k: (lambda x, u: nan_predict(x, u)[0]))
        monkeypatch.setattr(model, "sample_particles", lambda x, u, g=None: nan_predict(x, u)[0])
        agent.policy.reset_planner()
    with pytest.raises((PlanningError, ValueError), match="non-finite|NaN"):
        agent.predict(obs)


def test_unknown_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown planner"):
        PETS("Pendulum-v1", planner="annealing")
    with pytest.raises(ValueError, match="unknown ensemble setting"):
        PETS("Pendulum-v1", ensemble={"widths": 3})
    with pytest.raises(ValueError, match="unknown iLQR setting"):
        ILQR("Pendulum-v1", ilqr_config={"iters": 3})
    with pytest.raises(ValueError, match="unknown LQR mode"):
        LQR("mbrl/LinearQuadratic-v0", mode="sometimes")
    with pytest.raises(ValueError, match="multiple of"):
        PETS("Pendulum-v1", particles=3, ensemble={"members": 2})


def test_envs_without_a_known_reward_learn_one() -> None:
    agent = PETS("MountainCarContinuous-v0", seed=0, **{**AGENTS["pets"][2]})
    assert agent.policy.known_reward is None and agent.policy.learned_reward is not None
    agent.learn(STEPS)
    assert agent.policy.ready
    assert agent.predict(agent.get_env().reset())[0].shape == (1, 1)


@pytest.mark.parametrize("name", ["pets", "mbpo"])
def test_known_rewards_can_be_learned_instead(name: str, tmp_path: Path) -> None:
    from mbrl_agents.models.reward import known_transition_reward

    env_id = "InvertedDoublePendulum-v5"
    assert known_transition_reward(gym.make(env_id)) is not None  # the env has exact functions ...
    kwargs = AGENTS["pets"][2] if name == "pets" else ALL_AGENTS["mbpo"][2]
    agent = ALL_AGENTS[name][0](env_id, seed=0, reward={"use_known": False}, **kwargs)
    wm = agent.policy.world_model if name == "pets" else agent.world_model
    # ... that are left out: both learned
    assert wm.transition_reward is None and wm.known_reward is None and wm.known_termination is None
    assert wm.learned_reward is not None and wm.learn_termination
    default = ALL_AGENTS[name][0](env_id, seed=0, **kwargs)
    dwm = default.policy.world_model if name == "pets" else default.world_model
    assert dwm.transition_reward is not None and dwm.known_termination is not None
    agent.save(tmp_path / "agent.zip")  # the setting travels with the agent
    loaded = type(agent).load(tmp_path / "agent.zip")
    lwm = loaded.policy.world_model if name == "pets" else loaded.world_model
    assert lwm.transition_reward is None and lwm.learned_reward is not None


def test_early_terminations_are_learned_and_planned_with() -> None:
    env = gym.make("InvertedPendulum-v5")
    agent = PETS(env, seed=0, **{**AGENTS["pets"][2]})
    agent.learn(STEPS)
    assert agent.policy.known_termination is None
    assert agent.policy.has_termination  # random actions topple the pole within ~10 steps
    obs = agent.get_env().reset()
    assert agent.predict(obs)[0].shape == (1, 1)


def test_the_known_reward_follows_the_env_kwargs() -> None:
    """The swing-up with angle observations: the reward must read the angle, not (cos, sin)."""
    env = gym.make("mbrl/PendulumSwingUp-v0", obs="angle")
    agent = PETS(env, seed=0, **AGENTS["pets"][2])
    assert agent.env_kwargs == {"obs": "angle"}
    hanging, upright = torch.tensor([[np.pi, 0.0]]), torch.tensor([[0.0, 0.0]])
    u = torch.zeros(1, 1)
    assert float(agent.policy.reward(upright, u)) == 0.0
    assert float(agent.policy.reward(hanging, u)) == pytest.approx(-np.pi**2)


def test_ilqr_plans_on_a_gp_too(tmp_path: Path) -> None:
    agent = ILQR("Pendulum-v1", seed=0, model="gp", gp={"iterations": 5}, horizon=5, max_iterations=1,
                 learning_starts=30, refit_every=30)
    agent.learn(STEPS)
    assert type(agent.policy.model).__name__ == "GPDynamics" and agent.policy.ready
    obs = agent.get_env().reset()
    agent.save(tmp_path / "gp")
    expected = agent.predict(obs)[0]
    np.testing.assert_array_equal(ILQR.load(tmp_path / "gp").predict(obs)[0], expected)
    with pytest.raises(ValueError, match="unknown model"):
        ILQR("Pendulum-v1", model="forest")


def test_ball_paddle_exports_its_reward_and_termination_to_the_agents() -> None:
    env = gym.make("mbrl/BallPaddle-v0")
    agent = PETS(env, seed=0, **AGENTS["pets"][2])
    pol = agent.policy
    assert pol.known_reward is not None and pol.known_termination is not None and pol.has_termination
    obs, _ = env.reset(seed=0)
    a = env.action_space.sample()
    _, r, _, _, info = env.step(a)
    x, u = torch.as_tensor(obs)[None], torch.as_tensor(a, dtype=torch.float64)[None]
    continuous = sum(v for k, v in info.items() if k in ("reward_height", "reward_distance", "reward_region",
                                                        "reward_action"))
    assert float(pol.reward(x, u)) == pytest.approx(continuous, abs=1e-9)
