"""Sweeps: algos x envs x seeds, each run one ``scripts/train.py`` job, on a local or Ray backend.

A sweep is described by a :class:`SweepConfig` (YAML or flags) and expands to :class:`RunSpec`\\ s.
Its results folder holds

- ``sweep.json``: the settings of every run that was ever started in it; a sweep that would run
  one of them with other settings (another budget, other evaluation settings) is refused before
  anything runs, naming the run -- several sweeps may share a folder as long as they agree;
- ``<algo>_<env>_s<seed>.json``: each run's JSON summary (written last, so its presence means the
  run finished; a restarted sweep skips those runs), the files ``scripts/compare.py report`` reads;
- ``tb/``: one TensorBoard root for all runs (``tensorboard --logdir <folder>/tb`` overlays them on
  the same ``eval/mean_reward`` axis);
- ``agents/<name>.zip``: each finished run's trained agent (``load`` it with its algorithm's class,
  e.g. to render it; not in git);
- ``checkpoints/<name>/``: a running run's checkpoint (removed when it completes); a sweep restarted
  after a kill skips the finished runs and continues the killed ones from their checkpoints
  (``train.py --resume``), their TensorBoard curves continuing in the same run folders;
- ``<name>.lock``: held while a sweep process runs the run (its host and process id): another
  sweep over the same folder skips that run instead of running it twice, and takes over a lock
  whose process has died (on this host; a lock of another host stays until removed by hand);
- ``<name>.log``: a running run's output -- one line per training episode and per evaluation
  (``tail -f`` it to watch a long run) -- removed when the run succeeds, kept when it fails.

Backends: ``local`` (default) runs ``jobs`` training processes at a time on this machine; ``ray``
submits each run as a Ray task with ``num_cpus`` / ``num_gpus`` (joining the cluster at
``address`` or ``RAY_ADDRESS``, else starting a local Ray), its results folder on storage every
node sees.
"""

from __future__ import annotations

import json
import os
import re
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mbrl_agents.configs import plain

#: The repository root (``scripts/train.py`` lives below it).
ROOT = Path(__file__).resolve().parents[2]
#: Environment of every training process: one BLAS/torch thread (each run gets one core).
RUN_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
BACKENDS = ("local", "ray")


class SweepError(ValueError):
    """A sweep that cannot run as described (unknown algo or env, missing budget, foreign folder)."""


@dataclass(frozen=True)
class RunSpec:
    """One training run of a sweep."""

    algo: str
    """Registered algorithm name."""
    env: str
    """Gymnasium env id."""
    seed: int
    """Seed of the run."""
    total_timesteps: int
    """Env steps to train (0: evaluate only, for the oracles and the random agent)."""
    eval_freq: int
    """Evaluate every this many env steps (0: at the end only)."""
    eval_episodes: int
    """Episodes per evaluation."""

    @property
    def name(self) -> str:
        """``<algo>_<env>_s<seed>`` with ``/`` in the env id replaced by ``-``."""
        return f"{self.algo}_{self.env.replace('/', '-')}_s{self.seed}"

    def summary_path(self, out: Path) -> Path:
        """Where the run's JSON summary goes."""
        return out / f"{self.name}.json"

    def log_path(self, out: Path) -> Path:
        """Where the run's output goes (kept only if it fails)."""
        return out / f"{self.name}.log"

    def lock_path(self, out: Path) -> Path:
        """The file a sweep process holds while it runs this run (see the module docstring)."""
        return out / f"{self.name}.lock"

    def settings(self) -> dict[str, Any]:
        """What must agree between two sweeps that share this run."""
        return {"total_timesteps": self.total_timesteps, "eval_freq": self.eval_freq,
                "eval_episodes": self.eval_episodes}

    def command(self, out: Path, tensorboard_log: Path | None = None) -> list[str]:
        """The ``scripts/train.py`` command line of this run, writing into ``out``.

        Args:
            out: the results folder.
            tensorboard_log: the TensorBoard root (default ``out / "tb"``).
        """
        return [sys.executable, str(ROOT / "scripts" / "train.py"), "--algo", self.algo, "--env", self.env,
                "--seed", str(self.seed), "--total-timesteps", str(self.total_timesteps),
                "--eval-freq", str(self.eval_freq), "--eval-episodes", str(self.eval_episodes),
                "--tensorboard-log", str(tensorboard_log or out / "tb"),
                "--json-summary", str(self.summary_path(out)), "--verbose", "1",
                "--checkpoint-dir", str(self.checkpoint_dir(out)), "--resume",
                "--save-path", str(self.agent_path(out))]

    def agent_path(self, out: Path) -> Path:
        """Where the trained agent is saved when the run completes (SB3 zip; its resolved
        configuration beside it as ``.config.yml``)."""
        return out / "agents" / f"{self.name}.zip"

    def checkpoint_dir(self, out: Path) -> Path:
        """Where the run keeps its resumable checkpoint while it runs (:mod:`mbrl_agents.checkpoint`)."""
        return out / "checkpoints" / self.name


@dataclass(frozen=True)
class SweepConfig:
    """What a sweep runs: every algo on every env with every seed, with a budget per (algo, env)."""

    algos: tuple[str, ...]
    """Registered algorithm names (``mbrl_agents.algos.ALGOS``)."""
    envs: tuple[str, ...]
    """Gymnasium env ids, or env specs ``ID@key=value,...`` with constructor arguments
    (``mbrl/BallPaddle-v0@action_mode=joint_acc``): each spec is an env of its own in the tables."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds; each (algo, env) pair runs once per seed."""
    total_timesteps: int | None = None
    """Default budget (env steps) of every pair without its own entry in ``budgets``; None takes
    the tuned ``n_timesteps`` of the algo's YAML for that env (0 for agents that do not learn)."""
    budgets: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    """Budgets per pair, ``{algo: {env: steps}}``; they override ``total_timesteps``."""
    eval_freq: int = 500
    """Evaluate every this many env steps (0: at the end only)."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    evaluations: Mapping[str, Mapping[str, Mapping[str, int]]] = field(default_factory=dict)
    """Evaluation settings per pair, ``{algo: {env: {"eval_freq": N, "eval_episodes": M}}}`` (either
    key may be left out); the algo ``"*"`` stands for every algo on that env, and a named algo's
    entry overrides it key by key. They override ``eval_freq`` and ``eval_episodes``: envs differ in
    how noisy one evaluation is, agents in how often it pays to look."""
    skip: Mapping[str, Sequence[str]] = field(default_factory=dict)
    """Pairs the sweep does not run, ``{algo: [env, ...]}``: where an agent does not apply (LQR on a
    non-linear env) or is not wanted."""
    extra_seeds: Mapping[str, Sequence[int]] = field(default_factory=dict)
    """Seeds some algos run besides ``seeds``, ``{algo: [seed, ...]}`` on every env they run: more
    seeds where a run is cheap (PPO's minutes against PETS' hour)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "algos", tuple(self.algos))
        object.__setattr__(self, "envs", tuple(self.envs))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if not self.algos or not self.envs or not self.seeds:
            raise SweepError("a sweep needs at least one algo, one env and one seed")
        if self.eval_freq < 0 or self.eval_episodes < 1:
            raise SweepError(f"need eval_freq >= 0 and eval_episodes >= 1, got {self.eval_freq}, "
                             f"{self.eval_episodes}")
        for algo, per_env in self.budgets.items():
            if algo not in self.algos:
                raise SweepError(f"budgets name algo {algo!r}, which the sweep does not run")
            for env, steps in per_env.items():
                if env not in self.envs:
                    raise SweepError(f"budgets[{algo!r}] name env {env!r}, which the sweep does not run")
                if int(steps) < 0:
                    raise SweepError(f"budget of ({algo}, {env}) must be >= 0, got {steps}")
        for algo, skipped in self.skip.items():
            if algo not in self.algos:
                raise SweepError(f"skip names algo {algo!r}, which the sweep does not run")
            if isinstance(skipped, str):
                raise SweepError(f"skip[{algo!r}] must be a list of envs, got the string {skipped!r}")
            for env in skipped:
                if env not in self.envs:
                    raise SweepError(f"skip[{algo!r}] names env {env!r}, which the sweep does not run")
        for algo, extra in self.extra_seeds.items():
            if algo not in self.algos:
                raise SweepError(f"extra_seeds names algo {algo!r}, which the sweep does not run")
            if isinstance(extra, (str, int)) or not all(isinstance(v, int) for v in extra):
                raise SweepError(f"extra_seeds[{algo!r}] must be a list of integer seeds, got {extra!r}")
        object.__setattr__(self, "extra_seeds", {a: tuple(v) for a, v in self.extra_seeds.items()})
        for algo, settings in self.evaluations.items():
            if algo != "*" and algo not in self.algos:
                raise SweepError(f"evaluations name algo {algo!r}, which the sweep does not run")
            for env, entry in settings.items():
                if env not in self.envs:
                    raise SweepError(f"evaluations[{algo!r}] name env {env!r}, which the sweep does not run")
                bad = sorted(set(entry) - {"eval_freq", "eval_episodes"})
                if bad:
                    raise SweepError(f"evaluations[{algo!r}][{env!r}]: unknown key(s) {bad}; valid: "
                                     "eval_freq, eval_episodes")
                freq, episodes = self.evaluation(algo, env)
                if freq < 0 or episodes < 1:
                    raise SweepError(f"evaluations[{algo!r}][{env!r}]: need eval_freq >= 0 and "
                                     f"eval_episodes >= 1, got {freq}, {episodes}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> SweepConfig:
        """A config from plain data (a parsed YAML file); unknown keys are refused."""
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(data) - known)
        if bad:
            raise SweepError(f"unknown sweep setting(s) {bad}; valid: {', '.join(sorted(known))}")
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: str | Path) -> SweepConfig:
        """A config from a YAML file with :class:`SweepConfig`'s fields as keys."""
        data = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(data, Mapping):
            raise SweepError(f"{path}: a sweep file must be a mapping of settings")
        return cls.from_mapping(data)

    def budget(self, algo: str, env: str, tuned: Callable[[str, str], int | None] | None = None) -> int:
        """The env steps of a pair: ``budgets``, else ``total_timesteps``, else ``tuned(algo, env)``.

        Raises:
            SweepError: if none of them gives one.
        """
        steps = self.budgets.get(algo, {}).get(env, self.total_timesteps)
        if steps is None and tuned is not None:
            steps = tuned(algo, env)
        if steps is None:
            raise SweepError(f"no budget for ({algo}, {env}): give total_timesteps or budgets[{algo}][{env}]")
        return int(steps)

    def evaluation(self, algo: str, env: str) -> tuple[int, int]:
        """``(eval_freq, eval_episodes)`` of a pair: ``evaluations[algo][env]``, then
        ``evaluations["*"][env]``, then the sweep's ``eval_freq`` / ``eval_episodes``."""
        entry = {**self.evaluations.get("*", {}).get(env, {}),
                 **self.evaluations.get(algo, {}).get(env, {})}
        return (int(entry.get("eval_freq", self.eval_freq)),
                int(entry.get("eval_episodes", self.eval_episodes)))

    def runs(self, tuned: Callable[[str, str], int | None] | None = None) -> list[RunSpec]:
        """Every run, algo-major (so that a partial sweep has whole algorithms first).

        Args:
            tuned: the tuned budget of a pair, for pairs the config gives none (see :func:`validate`).
        """
        return [RunSpec(a, e, s, self.budget(a, e, tuned), *self.evaluation(a, e))
                for a in self.algos for e in self.envs if e not in self.skip.get(a, ())
                for s in self.seeds_of(a)]

    def seeds_of(self, algo: str) -> tuple[int, ...]:
        """``seeds``, then the algo's ``extra_seeds`` that are not among them."""
        extra = dict.fromkeys(self.extra_seeds.get(algo, ()))
        return self.seeds + tuple(s for s in extra if s not in self.seeds)

    def to_plain(self) -> dict[str, Any]:
        """JSON-safe settings (what ``sweep.json`` holds)."""
        return plain(asdict(self))


def validate(config: SweepConfig) -> list[RunSpec]:
    """Checks every algo, env and budget before anything runs; returns the runs.

    Raises:
        SweepError: naming the first unknown algo or env, or the pair without a budget.
    """
    import gymnasium as gym

    import envs  # noqa: F401  - registers the mbrl/ ids
    from mbrl_agents.algos import ALGOS, HyperparameterError, default_hyperparams, parse_env_spec

    def tuned(algo: str, env: str) -> int | None:
        spec = ALGOS[algo]
        if not spec.learns:
            return 0
        steps = default_hyperparams(spec, *parse_env_spec(env)).get("n_timesteps")
        return None if steps is None else int(steps)

    for algo in config.algos:
        if algo not in ALGOS:
            raise SweepError(f"unknown algo {algo!r} in the sweep; registered: {', '.join(sorted(ALGOS))}")
    for env in config.envs:
        try:
            env_id, _ = parse_env_spec(env)
        except HyperparameterError as err:
            raise SweepError(f"bad env spec {env!r} in the sweep: {err}") from None
        if env_id not in gym.registry:
            raise SweepError(f"unknown env {env!r} in the sweep (not a registered Gymnasium id; "
                             "arguments go after it as ID@key=value,key=value)")
    runs = config.runs(tuned)
    for run in runs:
        if run.total_timesteps > 0 and not ALGOS[run.algo].learns:
            raise SweepError(f"{run.algo} does not learn: its budget on {run.env} must be 0, "
                             f"got {run.total_timesteps}")
    return runs


#: The record of a results folder's runs.
RECORD = "sweep.json"


def prepare_folder(out: Path, runs: Sequence[RunSpec]) -> None:
    """Creates the results folder and records the runs' settings, or checks they agree with it.

    A run already recorded (or with a summary from before records were kept) must have the same
    settings; new runs are added to the record.

    Raises:
        SweepError: naming the first run that the folder holds with other settings.
    """
    out.mkdir(parents=True, exist_ok=True)
    path = out / RECORD
    record: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {"runs": {}}
    known = record.setdefault("runs", {})
    for run in runs:
        mine = run.settings()
        theirs = known.get(run.name)
        if theirs is None and run.summary_path(out).exists():  # a summary without a record
            summary = json.loads(run.summary_path(out).read_text())
            theirs = {**mine, "total_timesteps": summary.get("total_timesteps")}
        if theirs is not None and theirs != mine:
            differ = {k: (theirs.get(k), mine[k]) for k in mine if theirs.get(k) != mine[k]}
            raise SweepError(f"{out} holds run {run.name} with other settings (folder vs this sweep: "
                             f"{differ}); use another folder or the same settings")
        known[run.name] = mine
    path.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")


def pending(runs: Sequence[RunSpec], out: Path) -> list[RunSpec]:
    """The runs without a summary yet (a summary is written last: its presence means done)."""
    return [r for r in runs if not r.summary_path(out).exists()]


#: Exit code reported for a run skipped because another live sweep process holds its lock.
BUSY = -1
#: A lock file still empty after this many seconds is stale (its writer died between create and write).
EMPTY_LOCK_GRACE_S = 30.0


def _lock_holder_alive(lock: Path) -> bool:
    """Whether the process named in a lock file (``host pid``) may still run: a live pid on this
    host, any pid of another host (it cannot be checked from here), or a lock just being written."""
    try:
        text = lock.read_text().split()
        age = time.time() - lock.stat().st_mtime
    except OSError:  # gone meanwhile
        return False
    if len(text) != 2 or not text[1].isdigit():
        return age < EMPTY_LOCK_GRACE_S
    host, pid = text[0], int(text[1])
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    return True


def acquire_lock(lock: Path) -> bool:
    """Takes a run's lock (atomically creates it with this host and pid); False if a live process
    holds it. A stale lock (its process died) is taken over."""
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if _lock_holder_alive(lock):
                return False
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{socket.gethostname()} {os.getpid()}\n")
        return True
    return False


def _run_locked(command: list[str], log: Path, lock: Path) -> int:
    """:func:`_run_process` under the run's lock; :data:`BUSY` if another process holds it."""
    if not acquire_lock(lock):
        return BUSY
    try:
        return _run_process(command, log)
    finally:
        lock.unlink(missing_ok=True)


def _run_process(command: list[str], log: Path, extra_env: Mapping[str, str] | None = None) -> int:
    """Runs one training process; keeps its output only if it fails. Returns the exit code."""
    env = {**os.environ, **RUN_ENV, **(extra_env or {})}
    with open(log, "w") as fh:
        rc = subprocess.call(command, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=str(ROOT))
    if rc == 0:
        log.unlink(missing_ok=True)
    return rc


#: What :func:`sweep_status` says of a run.
STATES = ("done", "running", "stopped", "pending")
#: A progress line of a run's log (``episode 7 @ 7000 steps: ...``, ``eval @ 7500 steps: ...``).
_PROGRESS = re.compile(r"@\s*(\d+) steps")
#: Bytes read from the end of a run's log for its progress.
_LOG_TAIL = 8192


@dataclass(frozen=True)
class RunStatus:
    """Where one run of a sweep stands (:func:`sweep_status`)."""

    run: RunSpec
    """The run."""
    state: str
    """One of :data:`STATES`: ``done`` (its summary exists), ``running`` (a live process holds its
    lock; a lock of another host counts as live, as it does for the sweeps), ``stopped`` (started,
    ended without a summary: killed, or failed -- ``detail`` has its log's last line), ``pending``
    (never started)."""
    steps: int
    """Env steps reached: the budget when done; the log's latest progress line or the checkpoint's
    step when running; the step a rerun resumes from (its checkpoint's, else 0) when stopped."""
    summary: Mapping[str, Any] | None = None
    """The JSON summary when done."""
    detail: str = ""
    """The lock's holder (``pid <pid> on <host>``) when running; the log's last line when stopped."""


def checkpoint_steps(run: RunSpec, out: Path) -> int | None:
    """The env step of the run's resumable checkpoint, or None without one (read from its
    ``state.json`` without loading the agent, see :mod:`mbrl_agents.checkpoint`)."""
    try:
        return int(json.loads((run.checkpoint_dir(out) / "state.json").read_text())["num_timesteps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _log_tail(log: Path) -> list[str]:
    """The last lines of a run's log (none without one)."""
    try:
        with open(log, "rb") as fh:
            fh.seek(max(0, log.stat().st_size - _LOG_TAIL))
            return fh.read().decode(errors="replace").splitlines()
    except OSError:
        return []


def run_status(run: RunSpec, out: Path) -> RunStatus:
    """Where ``run`` stands in the results folder ``out``; reads files only, changes nothing."""
    if run.summary_path(out).exists():
        summary = json.loads(run.summary_path(out).read_text())
        return RunStatus(run, "done", int(summary.get("total_timesteps", run.total_timesteps)), summary)
    lock, lines = run.lock_path(out), _log_tail(run.log_path(out))
    checkpoint = checkpoint_steps(run, out)
    if lock.exists() and _lock_holder_alive(lock):
        logged = [int(m.group(1)) for line in lines if (m := _PROGRESS.search(line))]
        steps = max([*logged[-1:], checkpoint or 0])
        try:
            host, pid = lock.read_text().split()
            holder = f"pid {pid} on {host}"
        except (OSError, ValueError):  # gone meanwhile, or just being written
            holder = ""
        return RunStatus(run, "running", steps, detail=holder)
    if lock.exists() or lines or checkpoint is not None:
        last = next((line.strip() for line in reversed(lines) if line.strip()), "")
        return RunStatus(run, "stopped", checkpoint or 0, detail=last)
    return RunStatus(run, "pending", 0)


def sweep_status(config: SweepConfig, out: str | Path) -> list[RunStatus]:
    """Where every run of a sweep stands in its results folder (validated as :func:`run_sweep`
    does; nothing is written, so it may be called while the sweep runs)."""
    return [run_status(run, Path(out)) for run in validate(config)]


def remaining_seconds(statuses: Sequence[RunStatus]) -> tuple[float, list[RunStatus]]:
    """Training time the unfinished runs still need, at the pace of the finished ones.

    A run's pace is the median over the finished runs of its (algo, env) pair of wall time per
    env step; its remaining time is that pace times the steps it has left. It is one process's
    time, at whatever else ran beside the finished runs when they ran.

    Returns:
        ``(seconds, unestimated)``: the sum over the estimated runs, and the unfinished runs whose
        pair has no finished run to take a pace from.
    """
    paces: dict[tuple[str, str], list[float]] = {}
    for st in statuses:
        if st.state == "done" and st.summary and st.steps > 0 and st.summary.get("wall_time_s"):
            pace = float(st.summary["wall_time_s"]) / st.steps
            paces.setdefault((st.run.algo, st.run.env), []).append(pace)
    seconds, unestimated = 0.0, []
    for st in statuses:
        if st.state == "done" or st.run.total_timesteps == 0:
            continue
        pair = paces.get((st.run.algo, st.run.env))
        if pair is None:
            unestimated.append(st)
        else:
            seconds += statistics.median(pair) * max(0, st.run.total_timesteps - st.steps)
    return seconds, unestimated


def run_local(runs: Sequence[RunSpec], out: Path, jobs: int = 2,
              report: Callable[[RunSpec, int], None] | None = None,
              tensorboard_log: Path | None = None) -> dict[str, int]:
    """Runs ``runs`` as training processes, ``jobs`` at a time. Returns exit codes by run name."""
    if jobs < 1:
        raise SweepError(f"jobs must be >= 1, got {jobs}")

    def launch(run: RunSpec) -> int:
        rc = _run_locked(run.command(out, tensorboard_log), run.log_path(out), run.lock_path(out))
        if report is not None:
            report(run, rc)
        return rc

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        codes = list(pool.map(launch, runs))
    return {r.name: c for r, c in zip(runs, codes)}


def run_ray(runs: Sequence[RunSpec], out: Path, address: str | None = None, num_cpus: float = 1.0,
            num_gpus: float = 0.0, report: Callable[[RunSpec, int], None] | None = None,
            tensorboard_log: Path | None = None) -> dict[str, int]:
    """Runs ``runs`` as Ray tasks (each one training process). Returns exit codes by run name.

    Args:
        runs: the runs.
        out: the results folder (on storage every node of the cluster sees).
        address: a cluster's address (``ray start --head`` prints it); None takes ``RAY_ADDRESS``,
            and without one starts a local Ray instance.
        num_cpus: CPUs each run reserves.
        num_gpus: GPUs each run reserves.
        report: called with each run and its exit code as it finishes.
        tensorboard_log: the TensorBoard root (default ``out / "tb"``).

    Raises:
        SweepError: if Ray is not installed (``pip install "mbrl_agents[ray]"``).
    """
    try:
        import ray
    except ImportError:
        raise SweepError('the ray backend needs Ray: pip install "mbrl_agents[ray]"') from None
    address = address or os.environ.get("RAY_ADDRESS")
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)

    @ray.remote(num_cpus=num_cpus, num_gpus=num_gpus)
    def task(command: list[str], log: str, lock: str) -> int:
        return _run_locked(command, Path(log), Path(lock))

    try:
        refs = {task.remote(r.command(out, tensorboard_log), str(r.log_path(out)),
                            str(r.lock_path(out))): r for r in runs}
        codes: dict[str, int] = {}
        remaining = list(refs)
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1)
            run = refs[done[0]]
            codes[run.name] = int(ray.get(done[0]))
            if report is not None:
                report(run, codes[run.name])
        return {r.name: codes[r.name] for r in runs}
    finally:
        if started:
            ray.shutdown()


def run_sweep(config: SweepConfig, out: str | Path, backend: str = "local", jobs: int = 2,
              address: str | None = None, num_cpus: float = 1.0, num_gpus: float = 0.0,
              verbose: bool = True, force: bool = False,
              tensorboard_log: str | Path | None = None) -> dict[str, int]:
    """Validates, prepares the folder, and runs every run that has no summary yet.

    Args:
        config: the sweep.
        out: its results folder.
        backend: ``"local"`` or ``"ray"``.
        jobs: runs at a time on the local backend.
        address, num_cpus, num_gpus: the Ray backend's cluster address and per-run resources.
        verbose: print progress.
        force: run every run again, finished or not.
        tensorboard_log: the TensorBoard root (default ``out/tb``).

    Returns:
        Exit codes by run name of the runs started now (an empty dict when all were done;
        :data:`BUSY` for a run that another sweep process was running, which this one skipped).

    Raises:
        SweepError: for a bad sweep, a foreign results folder or an unknown backend.
    """
    if backend not in BACKENDS:
        raise SweepError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    folder = Path(out)
    runs = validate(config)
    prepare_folder(folder, runs)
    todo = list(runs) if force else pending(runs, folder)
    tb = Path(tensorboard_log) if tensorboard_log else None
    if verbose:
        print(f"{len(runs) - len(todo)} of {len(runs)} runs done; running {len(todo)} on {backend}",
              flush=True)

    def report(run: RunSpec, rc: int) -> None:
        if not verbose:
            return
        if rc == BUSY:
            print(f"skipped: {run.name} (another sweep process runs it: {run.lock_path(folder)}; remove "
                  "that file if none does)", flush=True)
            return
        where = run.log_path(folder)
        print(f"{'done' if rc == 0 else f'FAILED (rc={rc}, see {where})'}: {run.name}", flush=True)

    if not todo:
        return {}
    if backend == "ray":
        return run_ray(todo, folder, address, num_cpus, num_gpus, report, tb)
    return run_local(todo, folder, jobs, report, tb)


__all__ = ["BACKENDS", "BUSY", "RECORD", "STATES", "RunSpec", "RunStatus", "SweepConfig", "SweepError",
           "acquire_lock", "checkpoint_steps", "pending", "prepare_folder", "remaining_seconds", "run_local",
           "run_ray", "run_status", "run_sweep", "sweep_status", "validate"]
