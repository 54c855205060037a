"""Resumable training runs: checkpoints that a killed ``train.py`` continues from, exactly.

A checkpoint is a folder written atomically (a temporary folder, then a rename), at the start of a
rollout -- after the previous rollout's transitions are stored and its training step is done -- and
only when every training env has just begun an episode, at least ``freq`` env steps after the last
one. It holds

- ``agent.zip``: the algorithm, saved by its own ``save`` (our agents' never unpickle on load);
- ``buffers.npz``: the replay buffer's filled rows and position (and MBPO's model buffer), the last
  observations, and a ``VecNormalize``'s running statistics and discounted returns where the run
  normalises (RL-Zoo's ``normalize``) -- plain arrays, no pickle (a few MB for thousands of
  transitions, not the whole preallocated capacity);
- ``state.json``: the step count, every random generator the run draws from (Python's, NumPy's
  global one, torch's, the action space's, each env's as it was just before its last reset, the
  evaluation env's), the callbacks' counters and evaluation history, and SB3's episode buffer.

Resuming rebuilds the run as ``train.py`` would, loads the checkpoint into it, restores the
generators, replays each training env's last reset from its saved generator (so every env stands at
the very state it had), and continues ``learn`` without resetting the step count, logging into the
same TensorBoard run; at its first rollout start the torch generator and gSDE's exploration
matrices are put back as they were when the checkpoint was written (``collect_rollouts`` draws
those matrices just before ``on_rollout_start``). For the agents here the resumed run's summary
equals an uninterrupted one's (checked in the tests); an env whose reset draws from anything but
its own ``np_random`` would break that, and so would a run that never reaches an episode end at a
rollout start (on-policy PPO with ``n_steps`` not a multiple of the episode length): it never
checkpoints.
"""

from __future__ import annotations

import base64
import json
import random
import shutil
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import StateDependentNoiseDistribution
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize, unwrap_vec_normalize

from mbrl_agents.configs import plain

#: Files of a checkpoint folder.
AGENT, BUFFERS, STATE = "agent.zip", "buffers.npz", "state.json"
_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class RecordResetRNG(gym.Wrapper[Any, Any, Any, Any]):
    """Remembers the env's generator state just before each ``reset``, so that a resumed run can
    replay that reset exactly (the auto-reset inside a VecEnv's ``step`` happens before any
    checkpoint could see it)."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.rng_before_reset: dict[str, Any] | None = None
        self.at_start = False
        """Whether no step has followed the last reset (the env sits at an episode boundary)."""

    def reset(self, **kwargs: Any) -> Any:
        if kwargs.get("seed") is None:
            self.rng_before_reset = _plain_rng(self.unwrapped.np_random)
        else:  # a seeded reset is replayed by its seed
            self.rng_before_reset = {"seed": int(kwargs["seed"])}
        out = super().reset(**kwargs)
        self.at_start = True
        return out

    def step(self, action: Any) -> Any:
        self.at_start = False
        return super().step(action)


def _plain_rng(rng: np.random.Generator) -> dict[str, Any]:
    state = rng.bit_generator.state
    return json.loads(json.dumps(state, default=int))


def _torch_state(state: torch.Tensor) -> str:
    return base64.b64encode(state.numpy().tobytes()).decode()


def _torch_tensor(text: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(text)), dtype=torch.uint8).clone()


def _recorder(env: gym.Env[Any, Any]) -> RecordResetRNG | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, RecordResetRNG):
            return env
        env = env.env
    return None


def _dummy(venv: VecEnv) -> DummyVecEnv:
    venv = venv.unwrapped  # below any VecEnvWrapper, e.g. PILCO's TrialLimit
    if not isinstance(venv, DummyVecEnv):
        raise TypeError(f"checkpoints need a DummyVecEnv, got {type(venv).__name__}")
    return venv


def _save_normalization(arrays: dict[str, np.ndarray], norm: VecNormalize) -> None:
    """Its running statistics, discounted returns and the last raw observations and rewards."""
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(norm, name)
        if not isinstance(rms, RunningMeanStd):
            raise TypeError(f"checkpoints support VecNormalize on Box observations only (its {name} is a "
                            f"{type(rms).__name__})")
        arrays[f"vecnorm_{name}_mean"], arrays[f"vecnorm_{name}_var"] = rms.mean, rms.var
        arrays[f"vecnorm_{name}_count"] = np.array([rms.count])
    arrays["vecnorm_returns"] = norm.returns
    arrays["vecnorm_old_obs"] = np.asarray(norm.old_obs)
    arrays["vecnorm_old_reward"] = np.asarray(norm.old_reward)


def _load_normalization(arrays: Any, norm: VecNormalize) -> None:
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(norm, name)
        rms.mean = arrays[f"vecnorm_{name}_mean"].copy()
        rms.var = arrays[f"vecnorm_{name}_var"].copy()
        rms.count = float(arrays[f"vecnorm_{name}_count"][0])
    norm.returns = arrays["vecnorm_returns"].copy()
    norm.old_obs = arrays["vecnorm_old_obs"].copy()
    norm.old_reward = arrays["vecnorm_old_reward"].copy()


def _sde_noise(model: Any) -> StateDependentNoiseDistribution | None:
    """The gSDE noise distribution whose exploration matrices the model draws at each rollout start
    (SAC's actor's, PPO's policy's), or None without gSDE."""
    for owner in (getattr(model, "actor", None), getattr(model, "policy", None)):
        dist = getattr(owner, "action_dist", None)
        if isinstance(dist, StateDependentNoiseDistribution) and hasattr(dist, "exploration_mat"):
            return dist
    return None


def restore_rollout_start(model: Any, saved: dict[str, Any]) -> None:
    """Puts back what a rollout's start drew before the checkpoint was written: the torch generator
    and gSDE's exploration matrices (``collect_rollouts`` draws them before ``on_rollout_start``, so
    a resumed run's first rollout start would draw them again from the restored generator).

    Args:
        model: the resumed algorithm, at its first rollout start.
        saved: :func:`load_checkpoint`'s ``extra["rollout_start"]``.
    """
    torch.set_rng_state(_torch_tensor(saved["torch_rng"]))
    dist = _sde_noise(model)
    if dist is not None and "exploration_mat" in saved:
        like = dist.exploration_mat
        dist.exploration_mat = torch.tensor(saved["exploration_mat"], dtype=like.dtype, device=like.device)
        dist.exploration_matrices = torch.tensor(saved["exploration_matrices"], dtype=like.dtype,
                                                 device=like.device)


def _save_buffer(arrays: dict[str, np.ndarray], prefix: str, buffer: ReplayBuffer) -> None:
    # only the filled rows: SB3 preallocates the whole capacity (1e6 rows by default), which made a
    # BallPaddle checkpoint at 4,722 steps 360 MB
    filled = buffer.buffer_size if buffer.full else buffer.pos
    for name in _BUFFER_FIELDS:
        value = getattr(buffer, name, None)
        if isinstance(value, np.ndarray):
            arrays[f"{prefix}{name}"] = value[:filled]
    arrays[f"{prefix}pos_full"] = np.array([buffer.pos, int(buffer.full)])


def _load_buffer(arrays: Any, prefix: str, buffer: ReplayBuffer) -> None:
    for name in _BUFFER_FIELDS:
        key = f"{prefix}{name}"
        if key not in arrays:
            continue
        saved, target = arrays[key], getattr(buffer, name, None)
        if (isinstance(target, np.ndarray) and target.shape[1:] == saved.shape[1:]
                and len(saved) <= len(target)):
            target[:len(saved)] = saved  # the filled rows into the preallocated buffer
        else:
            setattr(buffer, name, saved.copy())
    pos, full = arrays[f"{prefix}pos_full"]
    buffer.pos, buffer.full = int(pos), bool(full)


def has_checkpoint(folder: str | Path) -> bool:
    """Whether ``folder`` holds a complete checkpoint."""
    return (Path(folder) / STATE).exists()


def save_checkpoint(folder: str | Path, model: Any, eval_env: VecEnv, callbacks: Sequence[BaseCallback],
                    extra: dict[str, Any]) -> None:
    """Writes a checkpoint of ``model`` (at a rollout start) atomically into ``folder``.

    Args:
        folder: the checkpoint folder (replaced as a whole).
        model: the SB3 algorithm.
        eval_env: the evaluation VecEnv.
        callbacks: the run's callbacks whose ``n_calls`` (and evaluation history) must survive.
        extra: more plain data to keep (e.g. the run's own counters).
    """
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / AGENT)
    arrays: dict[str, np.ndarray] = {"last_obs": np.asarray(model._last_obs),
                                     "last_episode_starts": np.asarray(model._last_episode_starts)}
    if getattr(model, "replay_buffer", None) is not None and isinstance(model.replay_buffer, ReplayBuffer):
        _save_buffer(arrays, "replay_", model.replay_buffer)
    if isinstance(getattr(model, "model_buffer", None), ReplayBuffer):
        _save_buffer(arrays, "model_", model.model_buffer)
    norm = unwrap_vec_normalize(model.get_env())
    if norm is not None:
        _save_normalization(arrays, norm)
    sde = _sde_noise(model)
    if sde is not None:
        arrays["sde_exploration_mat"] = sde.exploration_mat.detach().cpu().numpy()
        arrays["sde_exploration_matrices"] = sde.exploration_matrices.detach().cpu().numpy()
    np.savez(tmp / BUFFERS, **arrays)  # type: ignore[arg-type]
    envs = _dummy(model.get_env()).envs
    recorders = [_recorder(e) for e in envs]
    state = {
        "num_timesteps": int(model.num_timesteps),
        "python_rng": _python_rng(),
        "numpy_rng": _numpy_rng(),
        "torch_rng": _torch_state(torch.get_rng_state()),
        "action_space_rng": _plain_rng(model.action_space.np_random),
        "env_rng_before_reset": [None if r is None else r.rng_before_reset for r in recorders],
        "eval_env_rng": [_plain_rng(e.unwrapped.np_random) for e in _dummy(eval_env).envs],
        "eval_env_seeds_used": getattr(eval_env, "_seeds", [None]) == [None] * eval_env.num_envs,
        "callbacks": [_callback_state(cb) for cb in callbacks],
        "ep_info_buffer": list(model.ep_info_buffer or []),
        "extra": extra,
    }
    (tmp / STATE).write_text(json.dumps(state, default=float))
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)


def load_checkpoint(folder: str | Path, model: Any, eval_env: VecEnv, callbacks: Sequence[BaseCallback]
                    ) -> tuple[Any, dict[str, Any]]:
    """Loads a checkpoint into a freshly built run; returns the loaded model and the ``extra`` data,
    with ``extra["rollout_start"]`` added: what :class:`CheckpointOnRollout` puts back at the
    resumed run's first rollout start (:func:`restore_rollout_start`).

    Args:
        folder: the checkpoint folder.
        model: the freshly built algorithm (its class, env and settings are the run's).
        eval_env: the freshly built evaluation VecEnv.
        callbacks: the run's callbacks, in the order they were saved.

    Raises:
        RuntimeError: if a training env's replayed reset does not give the saved observation.
    """
    folder = Path(folder)
    state = json.loads((folder / STATE).read_text())
    env = model.get_env()
    loaded = type(model).load(folder / AGENT, env=env, device=model.device)
    loaded.tensorboard_log = model.tensorboard_log
    with np.load(folder / BUFFERS) as arrays:
        if "replay_pos_full" in arrays and isinstance(loaded.replay_buffer, ReplayBuffer):
            _load_buffer(arrays, "replay_", loaded.replay_buffer)
        if "model_pos_full" in arrays and isinstance(getattr(loaded, "model_buffer", None), ReplayBuffer):
            _load_buffer(arrays, "model_", loaded.model_buffer)
        last_obs = arrays["last_obs"].copy()
        loaded._last_episode_starts = arrays["last_episode_starts"].copy()
        rollout_start: dict[str, Any] = {"torch_rng": state["torch_rng"]}
        if "sde_exploration_mat" in arrays:
            rollout_start["exploration_mat"] = arrays["sde_exploration_mat"].copy()
            rollout_start["exploration_matrices"] = arrays["sde_exploration_matrices"].copy()
        norm = unwrap_vec_normalize(env)
        if norm is not None:
            if "vecnorm_returns" not in arrays:
                raise RuntimeError("resuming: the run normalises its envs (VecNormalize) but the checkpoint "
                                   "has no normalisation statistics")
            _load_normalization(arrays, norm)
    # the envs' own observations (a VecNormalize keeps them beside the normalised ones it returned)
    raw_obs = last_obs if norm is None else np.asarray(norm.old_obs)
    # every training env back to the state it had: replay its last reset from the saved generator
    obs = []
    for e, before in zip(_dummy(env).envs, state["env_rng_before_reset"]):
        if before is None:
            raise RuntimeError("the training envs were not wrapped in RecordResetRNG")
        if "seed" in before:
            o, _ = e.reset(seed=before["seed"])
        else:
            e.unwrapped.np_random.bit_generator.state = before
            o, _ = e.reset()
        obs.append(o)
    if not np.allclose(np.stack(obs).reshape(raw_obs.shape), raw_obs, rtol=0, atol=0):
        raise RuntimeError("resuming: a training env's replayed reset does not give the saved observation "
                           "(does its reset draw from anything but its np_random?)")
    _dummy(env)._reset_seeds()  # the seeds were used by the first run's first reset
    loaded._last_obs = last_obs
    for e, rng in zip(_dummy(eval_env).envs, state["eval_env_rng"]):
        e.unwrapped.np_random.bit_generator.state = rng
    if state["eval_env_seeds_used"]:
        _dummy(eval_env)._reset_seeds()
    for cb, saved in zip(callbacks, state["callbacks"]):
        _restore_callback(cb, saved)
    loaded.ep_info_buffer = deque(state["ep_info_buffer"], maxlen=loaded._stats_window_size)
    loaded.ep_success_buffer = deque(maxlen=loaded._stats_window_size)
    random.setstate(_tuple(state["python_rng"]))
    np.random.set_state(tuple(state["numpy_rng"]))  # type: ignore[arg-type]
    torch.set_rng_state(_torch_tensor(state["torch_rng"]))
    loaded.action_space.np_random.bit_generator.state = state["action_space_rng"]
    return loaded, {**state["extra"], "rollout_start": rollout_start}


def _python_rng() -> list[Any]:
    version, internal, gauss = random.getstate()
    return [version, list(internal), gauss]


def _tuple(saved: list[Any]) -> tuple[Any, ...]:
    return (saved[0], tuple(saved[1]), saved[2])


def _numpy_rng() -> list[Any]:
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # type: ignore[misc]
    return [kind, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)]


def _callback_state(cb: BaseCallback) -> dict[str, Any]:
    out: dict[str, Any] = {"n_calls": int(cb.n_calls)}
    for name in ("evaluations_timesteps", "evaluations_length", "evaluations_metrics", "last_mean_reward",
                 "best_mean_reward", "episodes"):
        if hasattr(cb, name):
            out[name] = plain(getattr(cb, name))
    if hasattr(cb, "evaluations_results"):
        out["evaluations_results"] = [np.asarray(r, dtype=float).tolist() for r in cb.evaluations_results]
    return out


def _restore_callback(cb: BaseCallback, saved: dict[str, Any]) -> None:
    cb.n_calls = int(saved["n_calls"])
    for name, value in saved.items():
        if name != "n_calls":
            setattr(cb, name, value)


class CheckpointOnRollout(BaseCallback):
    """Saves a checkpoint at the first rollout start at an episode boundary of every training env,
    ``freq`` env steps or more after the last one.

    Args:
        folder: the checkpoint folder.
        freq: env steps between checkpoints (summed over training envs).
        eval_env: the evaluation VecEnv.
        callbacks: the run's other callbacks (their counters are saved too).
        last: the step of the last checkpoint (a resumed run's).
        wall_time_s: a callable giving the run's wall time so far (s), kept in each checkpoint
            (``extra["wall_time_s"]``) so that a resumed run's summary counts the time before the
            interruption too; None keeps none.
        rollout_start: a resumed run's ``extra["rollout_start"]`` from :func:`load_checkpoint`,
            put back at its first rollout start (:func:`restore_rollout_start`).
    """

    def __init__(self, folder: str | Path, freq: int, eval_env: VecEnv, callbacks: Sequence[BaseCallback],
                 last: int = 0, wall_time_s: Callable[[], float] | None = None,
                 rollout_start: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.rollout_start = rollout_start  # a resumed run's: put back at its first rollout start
        if freq < 1:
            raise ValueError(f"checkpoint freq must be >= 1, got {freq}")
        self.folder, self.freq, self.eval_env = Path(folder), int(freq), eval_env
        self.others = list(callbacks)
        self.last = int(last)
        self.saved = 0
        self.wall_time_s = wall_time_s

    def _on_rollout_start(self) -> None:
        model = self.model
        if self.rollout_start is not None:
            restore_rollout_start(model, self.rollout_start)
            self.rollout_start = None
        if model.num_timesteps - self.last < self.freq or model._last_obs is None:
            return
        # the envs' own word, not the algorithm's _last_episode_starts: SB3's off-policy algorithms
        # never update that flag (it stays True), which once checkpointed SAC mid-episode
        venv = model.get_env()
        assert venv is not None
        recorders = [_recorder(e) for e in _dummy(venv).envs]
        if any(r is None or not r.at_start for r in recorders):
            return
        extra: dict[str, Any] = {"last_checkpoint": int(model.num_timesteps)}
        if self.wall_time_s is not None:
            extra["wall_time_s"] = round(float(self.wall_time_s()), 3)
        save_checkpoint(self.folder, model, self.eval_env, self.others, extra)
        self.last = model.num_timesteps
        self.saved += 1

    def _on_step(self) -> bool:
        return True


__all__ = ["CheckpointOnRollout", "RecordResetRNG", "has_checkpoint", "load_checkpoint",
           "restore_rollout_start", "save_checkpoint"]
