#!/usr/bin/env python
"""Benchmarks; each section prints a table and writes ``results/bench/<section>.json``.

Usage:
    python scripts/bench.py                # every section
    python scripts/bench.py --only envs    # one section

Thread setting: torch and BLAS run with one thread (``torch.set_num_threads(1)``,
``OPENBLAS_NUM_THREADS=1``) unless ``--threads`` says otherwise; every JSON records it, with the
machine's core count. Figures are medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _machine(threads: int) -> dict[str, Any]:
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "requested_threads": threads,
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "processor": platform.processor() or platform.machine(),
    }


def bench_envs(repeats: int) -> list[dict[str, Any]]:
    """Env steps per second of a single env with random actions (reset when an episode ends)."""
    import gymnasium as gym

    import envs  # noqa: F401

    rows = []
    for env_id, kwargs in (
        ("mbrl/PendulumSwingUp-v0", {}),
        ("mbrl/PendulumSwingUp-v0", {"obs": "angle"}),
        ("mbrl/LinearQuadratic-v0", {}),
        ("Pendulum-v1", {}),
    ):
        env = gym.make(env_id, **kwargs)
        env.reset(seed=0)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(2000)]
        rates = []
        for _ in range(repeats):
            start = time.perf_counter()
            for a in actions:
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    env.reset()
            rates.append(len(actions) / (time.perf_counter() - start))
        rows.append({"env": env_id, "kwargs": kwargs, "steps_per_s": statistics.median(rates)})
    return rows


SECTIONS: dict[str, Callable[[int], list[dict[str, Any]]]] = {"envs": bench_envs}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="*", choices=sorted(SECTIONS), default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(ROOT / "results" / "bench"))
    args = p.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.only or sorted(SECTIONS):
        rows = SECTIONS[name](args.repeats)
        record = {"section": name, "machine": _machine(args.threads), "repeats": args.repeats, "rows": rows}
        (out / f"{name}.json").write_text(json.dumps(record, indent=2) + "\n")
        print(f"## {name}  (torch threads {torch.get_num_threads()}, {os.cpu_count()} cores)")
        for row in rows:
            cells = (f"{k}={v:.0f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items())
            print("  " + "  ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
