"""Training runs behind ``scripts/train.py``: build env + algorithm, learn, evaluate, summarise.

The run's outputs: TensorBoard events under ``<tensorboard_log>/<algo>_<env>_s<seed>_<k>/`` with
SB3's keys (``rollout/ep_rew_mean``, ``eval/mean_reward``, ``time/fps``, ...), the resolved
configuration as ``config.yml`` in the same folder, SB3's ``evaluations.npz`` there too, the saved
model at ``save_path`` and the JSON summary at ``json_summary``.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecNormalize, sync_envs_normalization

import envs  # noqa: F401  - registers the mbrl/ env ids
import mbrl_agents
from mbrl_agents.algos import (
    ALGOS,
    AlgoSpec,
    HyperparameterError,
    apply_overrides,
    default_hyperparams,
    env_label,
    get_algo,
    parse_env_spec,
    parse_overrides,
    resolve_hyperparams,
)
from mbrl_agents.checkpoint import CheckpointOnRollout, RecordResetRNG, has_checkpoint, load_checkpoint
from mbrl_agents.configs import plain

#: Budget when neither ``--total-timesteps`` nor the YAML's ``n_timesteps`` says one.
FALLBACK_TIMESTEPS = 10_000
#: Offset between the training and the evaluation env's seeds, so they never share episodes.
EVAL_SEED_OFFSET = 10_000


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs; the CLI maps its flags onto this."""

    algo: str
    """Registered algorithm name (``sac``, ``td3``, ``ppo``, ...)."""
    env: str
    """Gymnasium env id, ours (``mbrl/...``) or any registered one; an env spec
    ``ID@key=value,...`` is split into the id and ``env_kwargs`` (those given here win)."""
    total_timesteps: int | None = None
    """Env steps to train; None takes the YAML's ``n_timesteps`` (else 10,000); 0 only evaluates."""
    seed: int = 0
    """Seed of the algorithm, the training envs and (offset by 10,000) the evaluation env."""
    n_envs: int | None = None
    """Parallel training envs (DummyVecEnv); None takes the YAML's ``n_envs`` (else 1)."""
    tensorboard_log: str | None = "runs"
    """Folder for TensorBoard runs and the resolved config; None disables both."""
    eval_freq: int = 2_000
    """Evaluate every this many env steps (summed over training envs); 0 only at the end."""
    eval_episodes: int = 5
    """Episodes per evaluation (deterministic policy, separate env)."""
    hyperparams: Mapping[str, Any] = field(default_factory=dict)
    """Overrides of the shipped per-env hyper-parameters (raw YAML values); a dotted key
    (``"ensemble.planning_dtype"``) changes one entry of a nested mapping (:func:`apply_overrides`)."""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments for ``gym.make`` of both training and evaluation envs."""
    progress_bar: bool = False
    """Show SB3's progress bar (tqdm + rich)."""
    save_path: str | None = None
    """Where to save the trained model (SB3 zip), or None."""
    json_summary: str | None = None
    """Where to write the JSON summary, or None."""
    verbose: int = 1
    """0 quiet, 1 evaluation lines and the summary, 2 also SB3's training tables."""
    device: str = "auto"
    """Torch device for the algorithm (``auto`` picks CUDA when present)."""
    checkpoint_dir: str | None = None
    """Folder of the run's resumable checkpoint (:mod:`mbrl_agents.checkpoint`), or None for none."""
    checkpoint_freq: int = 1_000
    """Env steps between checkpoints (each at the next rollout start at an episode boundary)."""
    resume: bool = False
    """Continue from the checkpoint in ``checkpoint_dir`` when there is one (else start afresh)."""

    def __post_init__(self) -> None:
        env_id, spec_kwargs = parse_env_spec(self.env)
        if spec_kwargs:
            object.__setattr__(self, "env", env_id)
            object.__setattr__(self, "env_kwargs", {**spec_kwargs, **dict(self.env_kwargs)})
        if self.total_timesteps is not None and self.total_timesteps < 0:
            raise ValueError(f"total_timesteps must be >= 0, got {self.total_timesteps}")
        if self.n_envs is not None and self.n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {self.n_envs}")
        if self.eval_freq < 0:
            raise ValueError(f"eval_freq must be >= 0, got {self.eval_freq}")
        if self.eval_episodes < 1:
            raise ValueError(f"eval_episodes must be >= 1, got {self.eval_episodes}")
        if self.checkpoint_freq < 1:
            raise ValueError(f"checkpoint_freq must be >= 1, got {self.checkpoint_freq}")
        if self.resume and not self.checkpoint_dir:
            raise ValueError("resume needs a checkpoint_dir")


class ConfigError(ValueError):
    """A configuration the trainer cannot run (unknown algo or env, bad hyper-parameter)."""


def check_env_id(env_id: str) -> None:
    """Raises ConfigError, with close matches, unless ``env_id`` is registered with Gymnasium."""
    if env_id in gym.registry:
        return
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise ConfigError(f"unknown env id {env_id!r}{hint}")


def _run_name(config: TrainConfig) -> str:
    return f"{config.algo}_{env_label(config.env, config.env_kwargs).replace('/', '-')}_s{config.seed}"


class _SaveConfigCallback(BaseCallback):
    """Writes the resolved configuration into the run's log folder when training starts."""

    def __init__(self, resolved: Mapping[str, Any]) -> None:
        super().__init__()
        self.resolved = dict(resolved)
        self.run_dir: str | None = None

    def _on_training_start(self) -> None:
        self.run_dir = self.logger.get_dir()
        if self.run_dir:
            with open(os.path.join(self.run_dir, "config.yml"), "w") as fh:
                yaml.safe_dump(self.resolved, fh, sort_keys=False)

    def _on_step(self) -> bool:
        return True


@dataclass
class PreparedRun:
    """A built algorithm with its envs and resolved settings, ready to learn."""

    config: TrainConfig
    spec: AlgoSpec
    model: Any
    eval_env: VecEnv
    total_timesteps: int
    n_envs: int
    resolved: dict[str, Any]


def prepare(config: TrainConfig) -> PreparedRun:
    """Resolves hyper-parameters and builds the algorithm and its envs.

    Raises:
        ConfigError: for an unknown algo or env id or a bad hyper-parameter.
    """
    try:
        spec = get_algo(config.algo)
    except KeyError as err:
        raise ConfigError(str(err.args[0])) from None
    check_env_id(config.env)
    try:
        probe = gym.make(config.env, **dict(config.env_kwargs))
    except (TypeError, ValueError) as err:  # a bad --env-kwargs value or name
        kwargs_text = dict(config.env_kwargs)
        raise ConfigError(f"cannot make {config.env} with env_kwargs {kwargs_text}: {err}") from None
    try:
        raw = apply_overrides(default_hyperparams(spec, config.env, config.env_kwargs), config.hyperparams)
    except ValueError as err:  # spaces the automatic settings do not support, a bad dotted override
        probe.close()
        raise ConfigError(str(err)) from None
    if not isinstance(probe.action_space, gym.spaces.Box):
        probe.close()
        raise ConfigError(f"{config.env} has a {type(probe.action_space).__name__} action space; "
                          "the registered agents need a continuous Box")
    n_actions = int(np.prod(probe.action_space.shape))
    probe.close()
    try:
        kwargs, special = resolve_hyperparams(spec, raw, n_actions)
    except HyperparameterError as err:
        raise ConfigError(str(err)) from None
    n_envs = config.n_envs or int(special.get("n_envs", 1))
    total = config.total_timesteps
    if total is None:
        total = int(float(special.get("n_timesteps", FALLBACK_TIMESTEPS if spec.learns else 0)))
    if total > 0 and not spec.learns:
        raise ConfigError(f"{spec.name} does not learn: use --total-timesteps 0 (evaluation only)")
    env_kwargs = dict(config.env_kwargs)
    # RecordResetRNG: what a resumed run needs to replay each env's last reset exactly
    env = make_vec_env(config.env, n_envs=n_envs, seed=config.seed, env_kwargs=env_kwargs,
                       wrapper_class=RecordResetRNG)
    eval_env = make_vec_env(config.env, n_envs=1, seed=config.seed + EVAL_SEED_OFFSET,
                            env_kwargs=env_kwargs)
    norm = special.get("normalize")
    if norm is not None:  # RL-Zoo's `normalize`: the evaluations see the training statistics, raw rewards
        env = VecNormalize(env, **norm)
        eval_env = VecNormalize(eval_env, training=False, norm_reward=False,
                                **{k: v for k, v in norm.items() if k not in ("norm_reward", "gamma")})
    common: dict[str, Any] = dict(
        seed=config.seed,
        verbose=max(config.verbose - 1, 0),
        device=config.device,
        tensorboard_log=config.tensorboard_log,
    )
    try:
        if spec.takes_policy:
            policy = kwargs.pop("policy", "MlpPolicy")
            model = spec.cls(policy, env, **common, **kwargs)
        else:
            # model-based agents take the env first (no SB3 policy argument)
            model = spec.cls(env, **common, **kwargs)
    except ValueError as err:  # a setting the constructor refuses (an unknown nested key, a bad value)
        env.close()
        eval_env.close()
        raise ConfigError(f"{spec.name} on {config.env}: {err}") from None
    resolved = {
        **dataclasses.asdict(config),
        "total_timesteps": total,
        "n_envs": n_envs,
        "resolved_hyperparams": raw,
        "versions": _versions(),
    }
    return PreparedRun(config, spec, model, eval_env, total, n_envs, plain(resolved))


def _versions() -> dict[str, str]:
    import stable_baselines3

    return {
        "mbrl_agents": mbrl_agents.__version__,
        "torch": str(torch.__version__),
        "gymnasium": str(gym.__version__),
        "stable_baselines3": str(stable_baselines3.__version__),
        "python": sys.version.split()[0],
    }


#: ``metadata`` key under which an env names the ``info`` entries that hold a per-episode count at
#: the episode's last step (``mbrl/BallPaddle-v0``: ``("bounces",)``); evaluations report them.
EPISODE_METRICS_KEY = "episode_metrics"


def episode_metric_keys(env: VecEnv) -> tuple[str, ...]:
    """The ``info`` keys an env reports per episode (its ``metadata["episode_metrics"]``), else ()."""
    metadata = env.get_attr("metadata", [0])[0] or {}
    return tuple(str(k) for k in metadata.get(EPISODE_METRICS_KEY, ()))


class _EpisodeInfo:
    """Collects ``info[key]`` at the last step of each evaluation episode (an ``evaluate_policy``
    callback)."""

    def __init__(self, keys: Sequence[str]) -> None:
        self.keys = tuple(keys)
        self.values: dict[str, list[float]] = {k: [] for k in self.keys}

    def reset(self) -> None:
        self.values = {k: [] for k in self.keys}

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        info = locals_["info"]
        # evaluate_policy counts an episode of a Monitor-wrapped env only when "episode" is in info
        if locals_["done"] and ("episode" in info or not locals_.get("is_monitor_wrapped", False)):
            for k in self.keys:
                if k in info:
                    self.values[k].append(float(info[k]))

    def record(self) -> dict[str, Any]:
        """``{"<key>": [per episode], "<key>_mean": mean}`` for each key seen."""
        out: dict[str, Any] = {}
        for k, v in self.values.items():
            if v:
                out[k] = v
                out[f"{k}_mean"] = float(np.mean(v))
        return out


class _MetricsEvalCallback(EvalCallback):
    """SB3's EvalCallback that also keeps episode lengths and the env's per-episode ``info`` counts
    (``eval/<key>`` in TensorBoard at the evaluation's step)."""

    def __init__(self, eval_env: VecEnv, **kwargs: Any) -> None:
        super().__init__(eval_env, **kwargs)
        self._episode_info = _EpisodeInfo(episode_metric_keys(self.eval_env))
        self.evaluations_metrics: list[dict[str, Any]] = []

    @property
    def metric_keys(self) -> tuple[str, ...]:
        """The env's per-episode ``info`` counts that the evaluations report."""
        return self._episode_info.keys

    def current_metrics(self) -> dict[str, Any]:
        """The per-episode counts of the evaluation under way (or the last one), and their means."""
        return self._episode_info.record()

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        before = {k: len(v) for k, v in self._episode_info.values.items()}
        self._episode_info(locals_, globals_)
        for k, v in self._episode_info.values.items():
            if len(v) > before[k]:  # the dump inside EvalCallback._on_step writes the final mean
                self.logger.record(f"eval/{k}", float(np.mean(v)))

    def _on_step(self) -> bool:
        due = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if due:
            self._episode_info.reset()
        t0 = time.perf_counter()
        go_on = super()._on_step()
        if due:
            self.evaluations_metrics.append({**self._episode_info.record(),
                                             "wall_s": round(time.perf_counter() - t0, 3)})
        return go_on


def _evaluate(model: Any, env: VecEnv, episodes: int) -> dict[str, Any]:
    """One evaluation: ``{"return_mean", "return_std", "length_mean", **episode counts, "wall_s"}``."""
    collect = _EpisodeInfo(episode_metric_keys(env))
    t0 = time.perf_counter()
    rewards, lengths = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True,
                                       return_episode_rewards=True, callback=collect)
    return {**_eval_record(rewards, lengths), **collect.record(),  # type: ignore[arg-type]
            "wall_s": round(time.perf_counter() - t0, 3)}


def _eval_record(rewards: Sequence[float], lengths: Sequence[int]) -> dict[str, Any]:
    return {"return_mean": float(np.mean(rewards)), "return_std": float(np.std(rewards)),
            "length_mean": float(np.mean(lengths)), "lengths": [int(n) for n in lengths]}


def train(config: TrainConfig) -> dict[str, Any]:
    """Runs one training job and returns its summary.

    Returns:
        ``{"algo", "env", "seed", "total_timesteps", "wall_time_s", "eval": [{"timesteps",
        "return_mean", "return_std", "length_mean", "lengths", ...}, ...], "final_return_mean",
        "final_return_std"}``; also written to ``config.json_summary`` when set. An env that names
        per-episode ``info`` counts in ``metadata["episode_metrics"]`` (BallPaddle: ``bounces``)
        adds ``eval[]["<key>"]`` (per episode), ``eval[]["<key>_mean"]`` and
        ``"final_<key>_mean"``, and ``eval/<key>`` to TensorBoard. ``wall_time_s`` of a resumed
        run counts its time up to the checkpoint it resumed from as well (kept in the checkpoint);
        each evaluation record's ``wall_s`` is the time it took, and ``eval_wall_time_s`` their sum
        (what of ``wall_time_s`` went to evaluating rather than training); a model-based agent's
        ``fit_wall_time_s`` is the part of it spent fitting its model.

    Raises:
        ConfigError: for an unknown algo or env id or a bad hyper-parameter.
    """
    start = time.perf_counter()
    run = prepare(config)
    model = run.model
    with tempfile.TemporaryDirectory() as scratch:
        save_cfg = _SaveConfigCallback(run.resolved)
        eval_cb = _MetricsEvalCallback(
            run.eval_env,
            n_eval_episodes=config.eval_episodes,
            eval_freq=max(config.eval_freq // run.n_envs, 1) if config.eval_freq else 0,
            log_path=scratch,
            deterministic=True,
            verbose=0,
            warn=False,
            callback_after_eval=_PrintEval(config.verbose),
        )
        callbacks: list[BaseCallback] = [save_cfg, eval_cb, _PrintEpisodes(config.verbose)]
        resumed, last_checkpoint, before = False, 0, 0.0
        extra: dict[str, Any] = {}
        if config.resume and config.checkpoint_dir and has_checkpoint(config.checkpoint_dir):
            model, extra = load_checkpoint(config.checkpoint_dir, model, run.eval_env, callbacks)
            resumed, last_checkpoint = True, int(extra["last_checkpoint"])
            # the wall time up to the checkpoint (what came after it, until the interruption, is
            # done again); 0 for a checkpoint written before it was kept
            before = float(extra.get("wall_time_s", 0.0))
            if config.verbose:
                print(f"resumed from {config.checkpoint_dir} at {model.num_timesteps} steps", flush=True)
        if config.checkpoint_dir and run.total_timesteps > 0:
            at_start = extra.get("rollout_start") if resumed else None
            callbacks.append(CheckpointOnRollout(config.checkpoint_dir, config.checkpoint_freq, run.eval_env,
                                                 list(callbacks), last_checkpoint,
                                                 wall_time_s=lambda: before + time.perf_counter() - start,
                                                 rollout_start=at_start))
        remaining = run.total_timesteps - (model.num_timesteps if resumed else 0)
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=CallbackList(callbacks),
                tb_log_name=_run_name(config),
                reset_num_timesteps=not resumed,
                progress_bar=config.progress_bar,
            )
        # a checkpoint written before per-episode counts were kept has none for its evaluations
        metrics = eval_cb.evaluations_metrics
        metrics = [{}] * (len(eval_cb.evaluations_timesteps) - len(metrics)) + metrics
        records = [
            {"timesteps": int(t), **_eval_record(r, n), **m}
            for t, r, n, m in zip(eval_cb.evaluations_timesteps, eval_cb.evaluations_results,
                                  eval_cb.evaluations_length, metrics, strict=True)
        ]
        if not records or records[-1]["timesteps"] != model.num_timesteps:
            if isinstance(run.eval_env, VecNormalize):  # the last evaluation sees the final statistics
                sync_envs_normalization(model.get_env(), run.eval_env)
            records.append({"timesteps": int(model.num_timesteps),
                            **_evaluate(model, run.eval_env, config.eval_episodes)})
            if run.total_timesteps > 0:
                model.logger.record("eval/mean_reward", records[-1]["return_mean"])
                for key in eval_cb.metric_keys:
                    if f"{key}_mean" in records[-1]:
                        model.logger.record(f"eval/{key}", records[-1][f"{key}_mean"])
                model.logger.dump(model.num_timesteps)
            _print_eval(config.verbose, records[-1])
    run_dir = save_cfg.run_dir if config.tensorboard_log else None  # else SB3 logs to a temp dir
    if config.save_path:
        model.save(config.save_path)
        train_env = model.get_env()
        if isinstance(train_env, VecNormalize):  # what the saved policy's inputs are normalised with
            train_env.save(str(Path(config.save_path).with_suffix(".vecnormalize.pkl")))
        _write_yaml(Path(config.save_path).with_suffix(".config.yml"), run.resolved)
    model.get_env().close()  # type: ignore[union-attr]
    run.eval_env.close()
    summary = {
        "algo": config.algo,
        "env": env_label(config.env, config.env_kwargs),  # the id, with its arguments if any
        "seed": config.seed,
        "total_timesteps": int(run.total_timesteps),
        "wall_time_s": round(before + time.perf_counter() - start, 3),
        # the evaluations' share of it (a record from a checkpoint written before it was kept has none)
        "eval_wall_time_s": round(sum(float(r.get("wall_s", 0.0)) for r in records), 3),
        # a model-based agent's model fits' share of it
        **({"fit_wall_time_s": round(float(model.fit_time_s), 3)} if hasattr(model, "fit_time_s") else {}),
        "eval": records,
        "final_return_mean": records[-1]["return_mean"],
        "final_return_std": records[-1]["return_std"],
        **{f"final_{key}_mean": records[-1][f"{key}_mean"]
           for key in eval_cb.metric_keys if f"{key}_mean" in records[-1]},
    }
    extras = getattr(model, "summary_extras", None)
    if callable(extras):  # an agent's own per-run records (PILCO: predicted vs realised cost per episode)
        summary.update(extras())
    if config.json_summary:
        path = Path(config.json_summary)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=2) + "\n")
    if config.checkpoint_dir:  # the run is complete: its summary (and saved model) are what is kept
        shutil.rmtree(config.checkpoint_dir, ignore_errors=True)
    if config.verbose:
        print(f"final return {summary['final_return_mean']:.1f} +/- {summary['final_return_std']:.1f}"
              f" after {model.num_timesteps} steps, {summary['wall_time_s']:.0f} s")
        if run_dir:
            print(f"TensorBoard logs: {run_dir}  (view: tensorboard --logdir {config.tensorboard_log})")
    return summary


def _write_yaml(path: Path, data: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(dict(data), sort_keys=False))


def _print_eval(verbose: int, record: Mapping[str, Any]) -> None:
    if verbose:
        extra = "".join(f", {k.removesuffix('_mean')} {float(v):.1f}" for k, v in record.items()
                        if k.endswith("_mean") and k != "return_mean")
        print(f"eval @ {record['timesteps']:>7d} steps: return {record['return_mean']:9.1f}"
              f" +/- {record['return_std']:.1f}{extra}", flush=True)


class _PrintEpisodes(BaseCallback):
    """Prints the return of every finished training episode (from SB3's Monitor) as one line."""

    def __init__(self, verbose: int) -> None:
        super().__init__(verbose)
        self.episodes = 0

    def _on_step(self) -> bool:
        if self.verbose:
            for info in self.locals.get("infos", []):
                ep = info.get("episode")
                if ep is not None:
                    self.episodes += 1
                    print(f"episode {self.episodes:>4d} @ {self.num_timesteps:>7d} steps: return "
                          f"{float(ep['r']):9.1f} ({int(ep['l'])} steps)", flush=True)
        return True


class _PrintEval(BaseCallback):
    """Prints each evaluation of its parent EvalCallback (which sets ``parent``) as one line."""

    def _on_step(self) -> bool:
        assert isinstance(self.parent, EvalCallback)
        parent = self.parent
        r = parent.evaluations_results[-1]
        record = {"timesteps": parent.evaluations_timesteps[-1], "return_mean": float(np.mean(r)),
                  "return_std": float(np.std(r)),
                  "length_mean": float(np.mean(parent.evaluations_length[-1]))}
        if isinstance(parent, _MetricsEvalCallback):  # this evaluation's counts (bounces ...)
            record.update({k: v for k, v in parent.current_metrics().items() if k.endswith("_mean")})
        _print_eval(self.verbose, record)
        return True


def build_parser() -> argparse.ArgumentParser:
    """The CLI of ``scripts/train.py``."""
    p = argparse.ArgumentParser(
        prog="train.py",
        description="Train an agent on a Gymnasium env with TensorBoard logs and a JSON summary.",
    )
    p.add_argument("--algo", default="sac", help=f"algorithm: {', '.join(sorted(ALGOS))}")
    p.add_argument("--env", default="mbrl/PendulumSwingUp-v0", help="Gymnasium env id")
    p.add_argument("--total-timesteps", type=int, default=None,
                   help="env steps (default: the tuned n_timesteps); 0 only evaluates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=None, help="parallel training envs")
    p.add_argument("--tensorboard-log", default="runs", help="TensorBoard folder ('' disables)")
    p.add_argument("--eval-freq", type=int, default=2_000, help="evaluate every N env steps (0: at the end)")
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--hyperparams", nargs="*", default=[], metavar="KEY=VALUE",
                   help="override tuned hyper-parameters (values read as YAML); a dotted key "
                        "(ensemble.planning_dtype=bfloat16) changes one entry of a nested mapping")
    p.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE",
                   help="keyword arguments for gym.make (values read as YAML)")
    p.add_argument("--progress-bar", action="store_true")
    p.add_argument("--save-path", default=None, help="save the trained model here (SB3 zip)")
    p.add_argument("--json-summary", default=None, metavar="PATH", help="write the JSON summary here")
    p.add_argument("--device", default="auto")
    p.add_argument("--checkpoint-dir", default=None, metavar="DIR",
                   help="keep a resumable checkpoint here (removed when the run completes)")
    p.add_argument("--checkpoint-freq", type=int, default=1_000,
                   help="env steps between checkpoints (each at the next episode boundary)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint in --checkpoint-dir if there is one")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (default 1: fastest for small nets on few cores; "
                   "0 keeps torch's)")
    p.add_argument("--verbose", type=int, default=1)
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Maps parsed CLI flags onto a TrainConfig.

    Raises:
        ConfigError: for malformed ``key=value`` items or out-of-range numbers.
    """
    try:
        hyper = parse_overrides(args.hyperparams)
        env_kwargs = parse_overrides(args.env_kwargs)
        return TrainConfig(
            algo=args.algo, env=args.env, total_timesteps=args.total_timesteps, seed=args.seed,
            n_envs=args.n_envs, tensorboard_log=args.tensorboard_log or None,
            eval_freq=args.eval_freq, eval_episodes=args.eval_episodes, hyperparams=hyper,
            env_kwargs=env_kwargs, progress_bar=args.progress_bar, save_path=args.save_path,
            json_summary=args.json_summary, verbose=args.verbose, device=args.device,
            checkpoint_dir=args.checkpoint_dir, checkpoint_freq=args.checkpoint_freq, resume=args.resume,
        )
    except ValueError as err:  # HyperparameterError is a ValueError too
        raise ConfigError(str(err)) from None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``scripts/train.py``; returns the exit code (2 for a bad configuration)."""
    args = build_parser().parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        config = config_from_args(args)
        train(config)
    except ConfigError as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        return 2
    return 0


