"""scripts/train.py: a smoke run per algorithm (in a subprocess), the JSON summary, clear errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml
from conftest import without_wall_times

from mbrl_agents.algos import ALGOS, HyperparameterError, get_algo, parse_overrides, resolve_hyperparams
from mbrl_agents.training import TrainConfig, main, train

ROOT = Path(__file__).resolve().parent.parent
TRAIN = ROOT / "scripts" / "train.py"
SUMMARY_KEYS = {"algo", "env", "seed", "total_timesteps", "wall_time_s", "eval_wall_time_s", "eval",
                "final_return_mean", "final_return_std"}
SWING_UP = "mbrl/PendulumSwingUp-v0"
#: A tiny ensemble, fitted in a few epochs: the smoke runs check the plumbing, not the model.
TINY_ENSEMBLE = "ensemble={members: 2, hidden: [16, 16], epochs: 5}"
#: Per registered algorithm: the env and CLI arguments of its smoke run. Tiny budgets, enough for
#: every learning algorithm to update its networks (or fit its model) at least once; the
#: act-only agents (oracles, random) take ``--total-timesteps 0`` and are only evaluated.
SMOKE: dict[str, tuple[str, list[str]]] = {
    "sac": (SWING_UP, ["--total-timesteps", "200", "--hyperparams", "learning_starts=100", "batch_size=32"]),
    "td3": (SWING_UP, ["--total-timesteps", "200", "--hyperparams", "learning_starts=100", "batch_size=32"]),
    "ppo": (SWING_UP, ["--total-timesteps", "128", "--n-envs", "1", "--hyperparams", "n_steps=64",
                       "batch_size=32", "n_epochs=1"]),
    "ilqr-oracle": (SWING_UP, ["--total-timesteps", "0", "--hyperparams", "horizon=10", "max_iterations=1"]),
    "cem-oracle": (SWING_UP, ["--total-timesteps", "0", "--hyperparams", "horizon=10", "population=20",
                              "num_elites=5", "iterations=1"]),
    "random": (SWING_UP, ["--total-timesteps", "0"]),
    # the ball paddling's reference, in a mode other than the juggler's own
    "scripted-oracle": ("mbrl/BallPaddle-v0@action_mode=joint_acc", ["--total-timesteps", "0"]),
    # LQR needs a quadratic reward: the LQ env
    "lqr": ("mbrl/LinearQuadratic-v0", ["--total-timesteps", "100", "--hyperparams", "learning_starts=40",
                                        "refit_every=50"]),
    "ilqr": (SWING_UP, ["--total-timesteps", "100", "--hyperparams", "learning_starts=40", "refit_every=50",
                        "horizon=10", "max_iterations=1", "multi_start=1", "replan_every=5", TINY_ENSEMBLE]),
    "pets": (SWING_UP, ["--total-timesteps", "100", "--hyperparams", "learning_starts=40", "refit_every=50",
                        "horizon=5", "population=16", "iterations=1", "particles=2", TINY_ENSEMBLE]),
    "mbpo": (SWING_UP, ["--total-timesteps", "100", "--hyperparams", "learning_starts=40",
                        "model_train_freq=50", "rollouts_per_step=10", "gradient_steps=1", "batch_size=32",
                        "rollout_length=1", TINY_ENSEMBLE]),
    # the automatic settings on an env that has a YAML entry (the budget and sizes cut as for pets)
    "pets-auto": (SWING_UP, ["--total-timesteps", "100", "--hyperparams", "learning_starts=40",
                             "refit_every=50", "horizon=5", "population=16", "iterations=1", "particles=2",
                             TINY_ENSEMBLE]),
    "mbpo-auto": (SWING_UP, ["--total-timesteps", "100", "--hyperparams", "learning_starts=40",
                             "model_train_freq=50", "rollouts_per_step=10", "gradient_steps=1",
                             "batch_size=32", "rollout_length=1", TINY_ENSEMBLE]),
    # PILCO's cart-pole: one random 40-step episode, then one with the optimised policy
    "pilco": ("mbrl/CartPoleSwingUp-v0", ["--total-timesteps", "80", "--hyperparams", "horizon=5",
                                          "n_basis=5", "max_evaluations=3"]),
}
#: What an agent may add to the summary (``summary_extras``).
EXTRA_SUMMARY_KEYS = {"pilco": {"pilco_cost_history", "pilco_searches"}}
#: What an env's ``metadata["episode_metrics"]`` adds: the final evaluation's mean per metric.
ENV_SUMMARY_KEYS = {"mbrl/BallPaddle-v0": {"final_bounces_mean"}}
#: ... and each evaluation's per-episode counts and their mean.
ENV_RECORD_KEYS = {"mbrl/BallPaddle-v0": {"bounces", "bounces_mean"}}
#: The agents that fit a model inside ``learn``: their summaries add ``fit_wall_time_s``.
MODEL_FITTING = {"ilqr", "lqr", "mbpo", "mbpo-auto", "pets", "pets-auto", "pilco"}


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(TRAIN), *args], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=300)


def _without_smoke_budget(registered: Iterable[str]) -> list[str]:
    return sorted(set(registered) - set(SMOKE))


def test_every_registered_algo_has_a_smoke_budget() -> None:
    assert {"sac", "td3", "ppo", "pets", "mbpo"} <= set(ALGOS)
    assert _without_smoke_budget(ALGOS) == [], "add a smoke run to SMOKE for every registered algo"
    assert _without_smoke_budget([*ALGOS, "new-algo"]) == ["new-algo"]  # the check can fail
    assert set(SMOKE) <= set(ALGOS), f"smoke runs of algos that are not registered: {set(SMOKE) - set(ALGOS)}"


@pytest.mark.parametrize("algo", sorted(SMOKE))
def test_smoke_run_writes_summary_and_tensorboard(algo: str, tmp_path: Path) -> None:
    summary_path = tmp_path / "summary.json"
    env_id, args = SMOKE[algo]
    proc = _run(["--algo", algo, "--env", env_id, "--seed", "1", "--eval-freq", "100",
                 "--eval-episodes", "1", "--tensorboard-log", str(tmp_path / "tb"), "--json-summary",
                 str(summary_path), "--save-path", str(tmp_path / "model"), *args], tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(summary_path.read_text())
    fitting = {"fit_wall_time_s"} if algo in MODEL_FITTING else set()
    env_keys = ENV_SUMMARY_KEYS.get(env_id.partition("@")[0], set())
    assert set(summary) == SUMMARY_KEYS | EXTRA_SUMMARY_KEYS.get(algo, set()) | fitting | env_keys
    if fitting:  # the model fits' share of the training time (every smoke budget fits at least once)
        assert 0 < summary["fit_wall_time_s"] <= summary["wall_time_s"] - summary["eval_wall_time_s"]
    assert (summary["algo"], summary["env"], summary["seed"]) == (algo, env_id, 1)
    budget = int(args[args.index("--total-timesteps") + 1])
    assert summary["total_timesteps"] == budget
    assert summary["eval"], "no evaluation recorded"
    steps = [e["timesteps"] for e in summary["eval"]]
    assert steps == sorted(steps) and steps[-1] >= budget
    record_keys = ENV_RECORD_KEYS.get(env_id.partition("@")[0], set())
    for record in summary["eval"]:
        assert set(record) == {"timesteps", "return_mean", "return_std", "length_mean", "lengths",
                               "wall_s"} | record_keys
        assert len(record["lengths"]) == 1 and record["length_mean"] == record["lengths"][0]
        assert record["wall_s"] > 0
        if record_keys:  # the ball paddling's juggler: 500 steps, 20 bounces, return ~580
            assert record["lengths"] == [500] and record["bounces"] == [20] and record["return_mean"] > 400
        else:  # the other envs: 100-200 steps of a reward <= 0
            assert -10_000 < record["return_mean"] <= 0
    assert summary["final_return_mean"] == summary["eval"][-1]["return_mean"]
    # the evaluations' time is the sum of theirs, a part of the run's
    assert summary["eval_wall_time_s"] == pytest.approx(sum(e["wall_s"] for e in summary["eval"]), abs=1e-3)
    assert 0 < summary["eval_wall_time_s"] <= summary["wall_time_s"]
    saved = [p.name for p in tmp_path.glob("model.*")]
    assert "model.zip" in saved or "model.json" in saved, saved  # SB3's zip; act-only agents keep settings
    assert "eval @" in proc.stdout
    if budget == 0:  # act-only agents: no learn() call, so no TensorBoard run (the summary has the eval)
        return
    runs = list((tmp_path / "tb").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith(f"{algo}_{env_id.replace('/', '-')}_s1")
    assert any(p.name.startswith("events.out.tfevents") for p in runs[0].iterdir())
    config = yaml.safe_load((runs[0] / "config.yml").read_text())
    assert config["algo"] == algo and config["total_timesteps"] == budget
    assert "TensorBoard" in proc.stdout


def test_eval_lands_in_tensorboard(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    summary = train(TrainConfig(algo="sac", env="Pendulum-v1", total_timesteps=150, eval_freq=100,
                                eval_episodes=1, tensorboard_log=str(tmp_path), verbose=0,
                                hyperparams={"learning_starts": 50, "batch_size": 16}))
    (run,) = list(tmp_path.iterdir())
    acc = EventAccumulator(str(run))
    acc.Reload()
    events = acc.Scalars("eval/mean_reward")
    assert [e.step for e in events] == [e["timesteps"] for e in summary["eval"]]
    assert [e.value for e in events] == pytest.approx([e["return_mean"] for e in summary["eval"]], rel=1e-5)


def test_zero_timesteps_only_evaluates(tmp_path: Path) -> None:
    summary = train(TrainConfig(algo="sac", env="mbrl/PendulumSwingUp-v0", total_timesteps=0,
                                eval_episodes=2, tensorboard_log=None, verbose=0))
    assert summary["total_timesteps"] == 0
    assert [e["timesteps"] for e in summary["eval"]] == [0]


def test_same_seed_same_result() -> None:
    cfg = TrainConfig(algo="sac", env="mbrl/PendulumSwingUp-v0", total_timesteps=120, eval_freq=0,
                      eval_episodes=1, tensorboard_log=None, verbose=0,
                      hyperparams={"learning_starts": 60, "batch_size": 16}, seed=5)
    assert without_wall_times(train(cfg))["eval"] == without_wall_times(train(cfg))["eval"]


def test_bad_config_is_one_line_and_exit_code_2(tmp_path: Path) -> None:
    proc = _run(["--algo", "nope"], tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "unknown algo 'nope'" in proc.stderr and "sac" in proc.stderr


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--env", "Pendulum-v9"], "unknown env id 'Pendulum-v9'; did you mean"),
        (["--env", "NoSuchEnv-v0"], "unknown env id 'NoSuchEnv-v0'"),
        (["--hyperparams", "lerning_rate=0.1"], "no hyper-parameter 'lerning_rate'"),
        (["--hyperparams", "learning_rate"], "expected key=value"),
        (["--hyperparams", "noise_type=pink"], "unknown noise_type"),
        (["--env", "CartPole-v1"], "Discrete action space"),
        (["--total-timesteps", "-5"], "total_timesteps must be >= 0"),
        (["--env-kwargs", "obs=pixels"], "cannot make mbrl/PendulumSwingUp-v0 with env_kwargs"),
        (["--env-kwargs", "mass=2"], "cannot make mbrl/PendulumSwingUp-v0"),
        (["--hyperparams", "learning_rate.x=1"], "'learning_rate' is 0.001, not a mapping"),
        (["--hyperparams", "policy_kwargs..x=1"], "every part needs a name"),
    ],
)
def test_bad_config_in_process(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--algo", "td3", *argv, "--tensorboard-log", ""]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


def test_a_constructors_refusal_is_a_one_line_config_error(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--algo", "pets", "--env", "Pendulum-v1", "--total-timesteps", "0", "--tensorboard-log", ""]
    assert main([*argv, "--hyperparams", "ensemble.nonsense=1"]) == 2
    err = capsys.readouterr().err
    assert "pets on Pendulum-v1: unknown ensemble setting(s) ['nonsense']" in err and err.count("\n") == 1


def test_dotted_overrides_change_one_nested_entry_and_keep_the_rest() -> None:
    from mbrl_agents.algos import apply_overrides, default_hyperparams

    tuned = default_hyperparams(get_algo("pets"), "mbrl/BallPaddle-v0", {"action_mode": "joint_acc"})
    before = yaml.safe_dump(tuned)
    out = apply_overrides(tuned, {"ensemble.planning_dtype": "bfloat16", "iterations": 2})
    assert out["ensemble"] == {**tuned["ensemble"], "planning_dtype": "bfloat16"}
    assert out["iterations"] == 2 and out["planner_config"] == tuned["planner_config"]
    assert yaml.safe_dump(tuned) == before  # the tuned settings (YAML anchors shared by entries) untouched
    # a plain key replaces the whole mapping; dotted keys then edit the given one; new mappings are made
    out = apply_overrides(tuned, {"ensemble.hidden": [8], "ensemble": {"members": 2}, "a.b.c": 1})
    assert out["ensemble"] == {"members": 2, "hidden": [8]} and out["a"] == {"b": {"c": 1}}
    with pytest.raises(HyperparameterError, match="'horizon' is 25, not a mapping"):
        apply_overrides(tuned, {"horizon.x": 1})


def test_hyperparams_are_data_not_code() -> None:
    spec = get_algo("td3")
    raw = parse_overrides(["policy_kwargs={net_arch: [8, 8], activation_fn: tanh}", "train_freq=[1, episode]",
                           "learning_rate=lin_1e-3", "noise_type=normal", "noise_std=0.2"])
    kwargs, special = resolve_hyperparams(spec, raw, n_actions=2)
    assert kwargs["policy_kwargs"]["net_arch"] == [8, 8]
    assert kwargs["policy_kwargs"]["activation_fn"].__name__ == "Tanh"
    assert kwargs["train_freq"] == (1, "episode")
    assert kwargs["learning_rate"](0.5) == pytest.approx(5e-4)
    assert kwargs["action_noise"]._sigma.tolist() == [0.2, 0.2]
    assert special == {}
    with pytest.raises(HyperparameterError, match="activation_fn"):
        resolve_hyperparams(spec, {"policy_kwargs": {"activation_fn": "__import__('os')"}}, 1)


def test_shipped_hyperparams_are_rl_zoo_values() -> None:
    from mbrl_agents.algos import default_hyperparams

    assert default_hyperparams(get_algo("sac"), "Pendulum-v1") == {
        "n_timesteps": 20000, "policy": "MlpPolicy", "learning_rate": 1e-3}
    td3 = default_hyperparams(get_algo("td3"), "mbrl/PendulumSwingUp-v0")
    assert td3["policy_kwargs"] == {"net_arch": [400, 300]} and td3["learning_starts"] == 10000
    ppo = default_hyperparams(get_algo("ppo"), "Pendulum-v1")
    assert ppo["n_envs"] == 4 and ppo["use_sde"] is True and ppo["gamma"] == 0.9
    assert default_hyperparams(get_algo("sac"), "MountainCarContinuous-v0") == {"policy": "MlpPolicy"}


def test_rl_zoo_mujoco_entries_normalize_and_are_checked() -> None:
    from mbrl_agents.algos import default_hyperparams

    ppo = get_algo("ppo")
    cheetah = default_hyperparams(ppo, "HalfCheetah-v5")
    assert cheetah["normalize"] is True and cheetah["learning_rate"] == 2.0633e-05
    assert cheetah["policy_kwargs"]["net_arch"] == {"pi": [256, 256], "vf": [256, 256]}
    _, special = resolve_hyperparams(ppo, cheetah, n_actions=6)
    assert special["normalize"] == {"gamma": 0.98}  # the returns are discounted as the agent's
    _, special = resolve_hyperparams(ppo, {"normalize": {"norm_reward": False}}, n_actions=1)
    assert special["normalize"] == {"norm_reward": False}
    assert resolve_hyperparams(ppo, {"normalize": False}, n_actions=1)[1]["normalize"] is None
    with pytest.raises(HyperparameterError, match="normalize has no key 'clip'"):
        resolve_hyperparams(ppo, {"normalize": {"clip": 5.0}}, n_actions=1)
    with pytest.raises(HyperparameterError, match="normalize must be true, false or a mapping"):
        resolve_hyperparams(ppo, {"normalize": "yes"}, n_actions=1)
    with pytest.raises(HyperparameterError, match="is for SB3's model-free agents, not pets"):
        resolve_hyperparams(get_algo("pets"), {"normalize": True}, n_actions=1)
    td3 = default_hyperparams(get_algo("td3"), "HalfCheetah-v5")
    assert td3["learning_starts"] == 10000 and td3["noise_std"] == 0.1


def test_normalize_wraps_training_and_evaluation_and_is_saved(tmp_path: Path) -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    from mbrl_agents.training import prepare

    hyper = {"normalize": True, "n_envs": 1, "n_steps": 64, "batch_size": 32, "n_epochs": 1}
    run = prepare(TrainConfig(algo="ppo", env="Pendulum-v1", hyperparams=hyper))
    train_env, eval_env = run.model.get_env(), run.eval_env
    assert isinstance(train_env, VecNormalize) and train_env.training and train_env.norm_reward
    assert train_env.gamma == 0.9  # Pendulum-v1's PPO gamma
    assert isinstance(eval_env, VecNormalize) and not eval_env.training and not eval_env.norm_reward
    save = tmp_path / "ppo.zip"
    summary = train(TrainConfig(algo="ppo", env="Pendulum-v1", hyperparams=hyper, total_timesteps=128,
                                eval_freq=0, eval_episodes=1, save_path=str(save)))
    stats = VecNormalize.load(str(tmp_path / "ppo.vecnormalize.pkl"), run.eval_env.venv)
    assert stats.obs_rms.count > 128  # the statistics of the 128 training steps (+ epsilon)
    # the evaluation's return is the env's own: Pendulum's rewards lie in [-16.3, 0] per step
    assert -16.3 * 200 <= summary["final_return_mean"] <= 0 and summary["eval"][-1]["length_mean"] == 200


class _CountingEnv(gym.Env[np.ndarray, np.ndarray]):
    """Episodes of 3, 5, 3, 5, ... steps whose info counts ``hits`` = steps so far (a per-episode count)."""

    metadata = {"episode_metrics": ("hits",)}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode, self.t = -1, 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.zeros(1, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        done = self.t == (3 if self.episode % 2 == 0 else 5)
        return np.zeros(1, np.float32), 1.0, done, False, {"hits": self.t}


def test_episode_metrics_are_read_at_each_episode_end() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from mbrl_agents.training import _EpisodeInfo, episode_metric_keys

    class Zero:
        def predict(self, obs: np.ndarray, **_: Any) -> tuple[np.ndarray, None]:
            return np.zeros((len(obs), 1), np.float32), None

    for wrap in (Monitor, lambda e: e):
        venv = DummyVecEnv([lambda w=wrap: w(_CountingEnv())])  # type: ignore[misc]
        assert episode_metric_keys(venv) == ("hits",)
        collect = _EpisodeInfo(episode_metric_keys(venv))
        _, lengths = evaluate_policy(Zero(), venv, n_eval_episodes=4, return_episode_rewards=True, warn=False,
                                     callback=collect)
        assert list(lengths) == [3, 5, 3, 5]  # type: ignore[arg-type]
        assert collect.record() == {"hits": [3.0, 5.0, 3.0, 5.0], "hits_mean": 4.0}
    assert _EpisodeInfo(()).record() == {}


def test_ball_paddle_bounces_in_summary_tensorboard_and_log(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("mujoco")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    summary = train(TrainConfig(algo="sac", env="mbrl/BallPaddle-v0", total_timesteps=120, eval_freq=60,
                                eval_episodes=2, tensorboard_log=str(tmp_path), verbose=1,
                                hyperparams={"learning_starts": 50, "batch_size": 16}))
    assert [e["timesteps"] for e in summary["eval"]] == [60, 120]
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("eval @")]
    assert len(printed) == 2  # one line per evaluation, with its mean length and bounces
    for line, record in zip(printed, summary["eval"]):
        assert line.endswith(f"length {record['length_mean']:.1f}, bounces {record['bounces_mean']:.1f}")
    for record in summary["eval"]:
        assert len(record["bounces"]) == 2 and record["bounces_mean"] == np.mean(record["bounces"])
        assert all(b == int(b) >= 0 for b in record["bounces"])
    assert summary["final_bounces_mean"] == summary["eval"][-1]["bounces_mean"]
    (run,) = list(tmp_path.iterdir())
    acc = EventAccumulator(str(run))
    acc.Reload()
    events = acc.Scalars("eval/bounces")
    assert [e.step for e in events] == [60, 120]
    assert [e.value for e in events] == pytest.approx([e["bounces_mean"] for e in summary["eval"]])


def test_env_specs_carry_constructor_arguments(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from mbrl_agents.training import prepare

    spec = "mbrl/BallPaddle-v0@action_mode=joint_acc"
    config = TrainConfig(algo="random", env=spec, total_timesteps=0, eval_episodes=1, verbose=0,
                         tensorboard_log=None, json_summary=str(tmp_path / "s.json"))
    assert (config.env, dict(config.env_kwargs)) == ("mbrl/BallPaddle-v0", {"action_mode": "joint_acc"})
    run = prepare(config)
    assert run.eval_env.get_attr("action_mode") == ["joint_acc"]
    run.eval_env.close()
    summary = train(config)
    assert summary["env"] == spec and json.loads((tmp_path / "s.json").read_text())["env"] == spec
    # arguments given beside the spec win
    assert TrainConfig(algo="random", env=spec, env_kwargs={"action_mode": "torque"}).env_kwargs == {
        "action_mode": "torque"}
    with pytest.raises(ValueError, match="expected key=value"):
        TrainConfig(algo="random", env="mbrl/BallPaddle-v0@joint_acc")
