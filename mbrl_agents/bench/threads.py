"""Section ``threads``: a plain-Python ``learn`` against ``scripts/train.py`` on the same job.

``train.py`` sets one torch thread for the whole process; a user following the README's Python
tour sets nothing. The agents' ``threads="auto"`` (one torch thread inside their own ``learn`` /
``predict``) should make the two equally fast: the target is a plain-Python run within 1.3x of
``train.py``'s time. Both run as fresh processes, one after the other, with the same seed,
hyper-parameters (the shipped YAML for the env), budget and final evaluation; the plain one with
the thread variables (``OMP_NUM_THREADS``, ...) removed from its environment, as a user's shell has
them. The section is slow (two full training runs per agent), so it is not in the default run of
``make bench``: ask for it with ``--only threads``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

from mbrl_agents.bench.harness import ROOT, Opts, Row

REPORT_FIELDS = ("algo", "env", "steps", "train_py_s", "plain_python_s", "ratio", "meets_target",
                 "train_py_return", "plain_python_return")
"""Columns of the section's Markdown table."""
TARGET_RATIO = 1.3
"""A plain-Python run may take at most this multiple of ``train.py``'s time."""
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

PLAIN_SCRIPT = """
import json, sys, time
t0 = time.perf_counter()
import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy
import mbrl_agents
from mbrl_agents.algos import default_hyperparams, get_algo, resolve_hyperparams

algo, env_id, steps, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
spec = get_algo(algo)
raw = {k: v for k, v in default_hyperparams(spec, env_id).items() if k != "n_timesteps"}
kwargs, _ = resolve_hyperparams(spec, raw, 1)
agent = spec.cls(env_id, seed=seed, **kwargs)
agent.learn(steps)
eval_env = gym.make(env_id)
eval_env.reset(seed=seed + 10_000)
mean, _ = evaluate_policy(agent, eval_env, n_eval_episodes=1, deterministic=True)
print(json.dumps({"seconds": time.perf_counter() - t0, "return": float(mean)}))
"""


def _timed(command: list[str], env: dict[str, str]) -> tuple[float, str]:
    start = time.perf_counter()
    proc = subprocess.run(command, env=env, cwd=str(ROOT), capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(command[:4])} failed: {proc.stderr[-2000:]}")
    return seconds, proc.stdout


def bench_threads(opts: Opts) -> list[Row]:
    """Wall time of the same PETS / iLQR job through ``train.py`` and through plain Python."""
    rows: list[Row] = []
    steps = opts.size(400, 160)
    env_id = "mbrl/PendulumSwingUp-v0"
    plain_env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    cli_env = {**plain_env, **{k: "1" for k in THREAD_VARS}}  # what the Makefile gives train.py
    for algo in ("pets", "ilqr"):
        summary = opts.out / f"threads_{algo}_summary.json"
        cli = [sys.executable, str(ROOT / "scripts" / "train.py"), "--algo", algo, "--env", env_id,
               "--total-timesteps", str(steps), "--eval-freq", "0", "--eval-episodes", "1", "--seed", "0",
               "--tensorboard-log", "", "--json-summary", str(summary), "--verbose", "0"]
        cli_s, _ = _timed(cli, cli_env)
        cli_return = json.loads(summary.read_text())["final_return_mean"]
        summary.unlink()
        plain_s, out = _timed([sys.executable, "-c", PLAIN_SCRIPT, algo, env_id, str(steps), "0"], plain_env)
        plain: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        ratio = plain_s / cli_s
        rows.append({"algo": algo, "env": env_id, "steps": steps, "train_py_s": cli_s,
                     "plain_python_s": plain_s, "ratio": ratio, "meets_target": ratio <= TARGET_RATIO,
                     "target_ratio": TARGET_RATIO,
                     "train_py_return": cli_return, "plain_python_return": plain["return"],
                     "plain_thread_vars": "unset", "train_py_thread_vars": "1"})
    return rows
