"""Resumable runs: a train.py run killed (SIGKILL) after a checkpoint continues to the very summary
of an uninterrupted run, logging into the same TensorBoard run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import without_wall_times

from mbrl_agents.training import TrainConfig

ROOT = Path(__file__).resolve().parent.parent
TINY_ENSEMBLE = "ensemble={members: 2, hidden: [16, 16], epochs: 5}"
#: (algo, env, hyper-parameter overrides): small enough for a run of 600 steps in ~20 s
RUNS = {
    "pets": ("pets", "mbrl/PendulumSwingUp-v0", [TINY_ENSEMBLE, "horizon=8", "population=20", "iterations=1",
                                                 "particles=2", "planner_config={num_elites: 4}",
                                                 "learning_starts=50"]),
    "ilqr": ("ilqr", "mbrl/PendulumSwingUp-v0", [TINY_ENSEMBLE, "horizon=8", "learning_starts=50"]),
    "sac": ("sac", "Pendulum-v1", ["learning_starts=100", "policy_kwargs={net_arch: [32, 32]}"]),
    "td3": ("td3", "Pendulum-v1", ["learning_starts=100", "policy_kwargs={net_arch: [32, 32]}"]),
    "mbpo": ("mbpo", "Pendulum-v1", ["learning_starts=100", TINY_ENSEMBLE, "model_train_freq=100",
                                     "rollouts_per_step=10", "gradient_steps=2",
                                     "policy_kwargs={net_arch: [32, 32]}"]),
    # Pendulum-v1's PPO entry explores with gSDE, whose matrices are drawn at each rollout start;
    # rollouts of 200 steps in one env start at the 200-step episodes' boundaries, where checkpoints fall
    "ppo": ("ppo", "Pendulum-v1", ["n_envs=1", "n_steps=200", "batch_size=50", "n_epochs=2",
                                   "policy_kwargs={net_arch: [32, 32]}"]),
    # RL-Zoo's `normalize` (VecNormalize): its running statistics and discounted returns resume too
    "ppo_normalized": ("ppo", "Pendulum-v1", ["normalize=true", "n_envs=1", "n_steps=200", "batch_size=50",
                                              "n_epochs=2", "policy_kwargs={net_arch: [32, 32]}"]),
    "sac_normalized": ("sac", "Pendulum-v1", ["normalize={norm_reward: false}", "learning_starts=100",
                                              "policy_kwargs={net_arch: [32, 32]}"]),
    # trials of 100 steps (TrialLimit): checkpoints fall at trial starts, and a resumed run keeps them
    "pilco": ("pilco", "mbrl/PendulumSwingUp-v0", ["horizon=5", "n_basis=5", "max_evaluations=4",
                                                   "restarts=0", "trial_steps=100",
                                                   "gp={max_points: 100, inducing_points: 20}"]),
}


def command(name: str, out: Path, tb: str, summary: str, checkpoint: Path | None) -> list[str]:
    algo, env, hyper = RUNS[name]
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "--algo", algo, "--env", env,
           "--total-timesteps", "600", "--eval-freq", "200", "--eval-episodes", "1", "--seed", "0",
           "--verbose", "0", "--tensorboard-log", str(out / tb), "--json-summary", str(out / summary),
           "--checkpoint-freq", "200", "--hyperparams", *hyper]
    if checkpoint is not None:
        cmd += ["--checkpoint-dir", str(checkpoint), "--resume"]
    return cmd


def kill_after_first_checkpoint_and_resume(name: str, out: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(command(name, out, "tb_a", "a.json", None), env=env, check=True, timeout=600)
    checkpoint = out / "checkpoint"
    proc = subprocess.Popen(command(name, out, "tb_b", "b.json", checkpoint), env=env)
    deadline = time.monotonic() + 600
    while not (checkpoint / "state.json").exists():
        assert proc.poll() is None, "the run finished before its first checkpoint"
        assert time.monotonic() < deadline
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "b.json").exists()
    state = json.loads((checkpoint / "state.json").read_text())
    assert state["num_timesteps"] == 200
    before = state["extra"]["wall_time_s"]  # the killed run's time up to its checkpoint
    assert before > 0
    t0 = time.monotonic()
    subprocess.run(command(name, out, "tb_b", "b.json", checkpoint), env=env, check=True, timeout=600)
    resumed_s = time.monotonic() - t0
    a, b = (json.loads((out / f).read_text()) for f in ("a.json", "b.json"))
    # the resumed run's wall time counts the time before the interruption too (up to the checkpoint)
    assert before < b["wall_time_s"] < before + resumed_s
    a, b = without_wall_times(a), without_wall_times(b)
    for search in (*a.get("pilco_searches", ()), *b.get("pilco_searches", ())):
        search.pop("optimisation_s")  # wall-clock, like wall_time_s
    assert a == b  # every evaluation identical: the resumed run is the uninterrupted one
    assert [p.name for p in (out / "tb_b").iterdir()] == [p.name for p in (out / "tb_a").iterdir()]
    assert not checkpoint.exists()  # a finished run drops its checkpoint


def test_a_killed_pets_run_resumes_to_the_uninterrupted_summary(tmp_path: Path) -> None:
    kill_after_first_checkpoint_and_resume("pets", tmp_path)


def test_a_killed_normalized_ppo_run_resumes_to_the_uninterrupted_summary(tmp_path: Path) -> None:
    kill_after_first_checkpoint_and_resume("ppo_normalized", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ilqr", "sac", "td3", "ppo", "mbpo", "pilco", "sac_normalized"])
def test_killed_runs_of_every_kind_resume_exactly(name: str, tmp_path: Path) -> None:
    kill_after_first_checkpoint_and_resume(name, tmp_path)


def test_resume_needs_a_checkpoint_dir() -> None:
    with pytest.raises(ValueError, match="checkpoint_dir"):
        TrainConfig(algo="pets", env="Pendulum-v1", resume=True)
    with pytest.raises(ValueError, match="checkpoint_freq"):
        TrainConfig(algo="pets", env="Pendulum-v1", checkpoint_dir="x", checkpoint_freq=0)


def _spy(saves: list[int]) -> type:
    """A :class:`CheckpointOnRollout` that appends ``num_timesteps`` to ``saves`` at each save."""
    from mbrl_agents.checkpoint import CheckpointOnRollout

    class Spy(CheckpointOnRollout):
        def _on_rollout_start(self) -> None:
            before = self.saved
            super()._on_rollout_start()
            if self.saved > before:
                saves.append(self.model.num_timesteps)

    return Spy


def test_off_policy_checkpoints_wait_for_an_episode_boundary(tmp_path: Path) -> None:
    """SB3's SAC never updates ``_last_episode_starts``: the envs themselves say when an episode
    starts, so a checkpoint of a run with episodes of every length still resumes."""
    import numpy as np
    from stable_baselines3 import SAC
    from stable_baselines3.common.env_util import make_vec_env

    from mbrl_agents.checkpoint import RecordResetRNG, load_checkpoint

    def build() -> tuple[SAC, object]:
        env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0, wrapper_class=RecordResetRNG)
        eval_env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=99)
        return SAC("MlpPolicy", env, learning_starts=1000, seed=0, policy_kwargs={"net_arch": [8]}), eval_env

    model, eval_env = build()
    folder = tmp_path / "ckpt"
    saves: list[int] = []
    model.learn(300, callback=_spy(saves)(folder, 7, eval_env, []))  # 7: rarely a multiple of an episode
    assert saves, "no checkpoint was written"
    fresh, fresh_eval = build()
    load_checkpoint(folder, fresh, fresh_eval, [])  # raises if the replayed reset disagrees
    last = np.load(folder / "buffers.npz")["last_obs"]
    assert np.abs(last).max() <= 0.01 + 1e-12  # InvertedPendulum's reset noise: a reset observation


def test_model_based_runs_checkpoint_at_episode_ends_between_refits(tmp_path: Path) -> None:
    """A planner agent refits every ``refit_every`` steps, but its rollouts are single steps: a
    checkpoint waits for the next episode end, not for an episode end that falls on a refit."""
    from stable_baselines3.common.env_util import make_vec_env

    from mbrl_agents.agents import PETS
    from mbrl_agents.checkpoint import RecordResetRNG

    env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0, wrapper_class=RecordResetRNG)
    eval_env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=99)
    agent = PETS(env, seed=0, horizon=3, population=12, iterations=1, particles=1,
                 planner_config={"num_elites": 3}, ensemble={"members": 2, "hidden": (8,), "epochs": 1},
                 learning_starts=40, refit_every=1000)
    saves: list[int] = []
    agent.learn(120, callback=_spy(saves)(tmp_path / "ckpt", 30, eval_env, []))
    # every save is at an episode boundary, long before the first refit at step 1000
    assert len(saves) >= 2 and all(s < 120 for s in saves), saves
    assert agent.refit_slot == 0 and not agent.policy.ready  # no refit yet: random actions throughout


@pytest.mark.parametrize("steps", [7, 23])  # part-filled, and wrapped around a capacity of 10 or 1000
@pytest.mark.parametrize("capacity", [10, 1000])
def test_checkpoints_store_only_the_filled_rows_of_a_buffer_and_restore_them(steps: int,
                                                                             capacity: int) -> None:
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.buffers import ReplayBuffer

    from mbrl_agents.checkpoint import _load_buffer, _save_buffer

    obs_space = gym.spaces.Box(-1.0, 1.0, (3,))
    act_space = gym.spaces.Box(-1.0, 1.0, (2,))
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(capacity, obs_space, act_space, device="cpu")
    for _ in range(steps):
        buffer.add(rng.normal(size=(1, 3)), rng.normal(size=(1, 3)), rng.normal(size=(1, 2)),
                   rng.normal(size=1), np.array([rng.random() < 0.2]), [{}])
    arrays: dict[str, np.ndarray] = {}
    _save_buffer(arrays, "replay_", buffer)
    assert len(arrays["replay_observations"]) == min(steps, capacity)
    restored = ReplayBuffer(capacity, obs_space, act_space, device="cpu")
    _load_buffer(arrays, "replay_", restored)
    assert (restored.pos, restored.full) == (buffer.pos, buffer.full)
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(buffer, name))
