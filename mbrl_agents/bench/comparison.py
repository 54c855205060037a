"""Section ``comparison``: the Ray backend's overhead per run against the local one, same run.

One iLQR training run (about a minute) through :func:`~mbrl_agents.comparison.sweep.run_local`
and through :func:`~mbrl_agents.comparison.sweep.run_ray` on a local Ray instance, one after the
other. Ray's start-up (``ray.init``) is timed apart; the overhead is the rest of the Ray run's wall
time beyond the local run's. Target: at most 5 % of the run's wall time. Opt-in (``--only
comparison``): two full training runs.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from mbrl_agents.bench.harness import Opts, Row

REPORT_FIELDS = ("algo", "env", "steps", "local_s", "ray_s", "ray_init_s", "overhead_frac", "meets_target")
"""Columns of the section's Markdown table."""
TARGET_OVERHEAD = 0.05
"""Ray's per-run overhead, start-up aside, as a fraction of the run's wall time."""


def bench_comparison(opts: Opts) -> list[Row]:
    """Wall time of the same run on the local and on the Ray backend (Ray started apart)."""
    import ray

    from mbrl_agents.comparison.sweep import RunSpec, prepare_folder, run_local, run_ray

    steps = opts.size(400, 100)
    run = RunSpec("ilqr", "mbrl/PendulumSwingUp-v0", 0, steps, 0, 1)
    scratch = Path(tempfile.mkdtemp(prefix="bench_comparison_"))
    try:
        local_out, ray_out = scratch / "local", scratch / "ray"
        for out in (local_out, ray_out):
            prepare_folder(out, [run])
        start = time.perf_counter()
        codes = run_local([run], local_out, jobs=1)
        local_s = time.perf_counter() - start
        start = time.perf_counter()
        ray.init(include_dashboard=False, log_to_driver=False)
        init_s = time.perf_counter() - start
        try:
            start = time.perf_counter()
            codes.update({f"ray:{k}": v for k, v in run_ray([run], ray_out).items()})
            ray_s = time.perf_counter() - start
        finally:
            ray.shutdown()
        if any(codes.values()):
            raise RuntimeError(f"a run failed: {codes}")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    overhead = (ray_s - local_s) / local_s
    return [{"algo": run.algo, "env": run.env, "steps": steps, "local_s": local_s, "ray_s": ray_s,
             "ray_init_s": init_s, "overhead_frac": overhead, "meets_target": overhead <= TARGET_OVERHEAD,
             "target_overhead_frac": TARGET_OVERHEAD}]
