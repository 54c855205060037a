"""Benchmarks; each section prints a table and writes ``results/bench/<section>.json``.

The package behind ``scripts/bench.py`` (its thin CLI): :mod:`~mbrl_agents.bench.harness` (options,
machine record, timing, JSON, the Markdown report), :mod:`~mbrl_agents.bench.problems` (the
swing-up, its closed loop, transitions) and one module per area. Nothing in the library imports it.

Usage:
    python scripts/bench.py                # every section
    python scripts/bench.py --only envs    # one section
    python scripts/bench.py --quick        # every size shrunk: a smoke test (< 60 s), not a measurement

Sections:
    envs           env steps per second with random actions.
    ilqr_mpc       iLQR-MPC decision time on the swing-up (horizon 30, warm start, 1 and 2 iterations)
                   and the return of the 200-step closed loop on the torch model; target <= 10 ms.
    ilqr_batch     256 pendulum iLQR problems in one batched call vs 256 single calls; target >= 20x.
    cem_mpc        CEM (P=500), iCEM (P=300) and MPPI (K=1000) MPC decision time and return.
    ilqr_scaling   iLQR time per iteration vs horizon (pendulum) and vs state dimension (random LQ
                   systems), with plots ``ilqr_vs_horizon.png`` and ``ilqr_vs_state_dim.png``.
    peers          pytorch-mppi's MPPI and mpc.pytorch's box-DDP next to ours, where installed
                   (``pip install -e .[bench]``; mpc with ``pip install --no-deps mpc``, see setup.cfg).
    models_ensemble
                   probabilistic ensemble (E=5, 4x200, 10,000 pendulum transitions, 50 epochs): one
                   batched fit vs 5 sequential single-member fits (target >= 3x), predict_members
                   throughput on (500, 20), held-out one-step RMSE / z-variance and 30-step open-loop
                   rollout error (small config E=3, 64x64, 2,000 transitions).
    agents         decision time of the model-based agents (PETS, iLQR) on a fitted ensemble, ours and
                   at mbrl-lib's PETS sizes, with FLOPs per decision and the fraction of measured peak
                   (mbrl-lib's own times are quoted from the issue, not measured: it is not installed).
    mujoco         a PETS decision on InvertedDoublePendulum-v5 (automatic settings) with exact vs learned
                   reward and termination (target <= 1.5x), Pendulum-v1 at the same planner size, and
                   warm-started refits at 1,000 and 5,000 transitions (target <= 1 s per 1,000).
    ball_paddle_agents
                   mbrl/BallPaddle-v0: one-step error in flight and at contacts of the plain ensemble
                   and of the structured model (the ball as known physics), a PETS decision at the
                   shipped settings (target <= 5/3 of Pendulum-v1's), and the structured model's
                   warm refit at 5,000 transitions (target <= 2 s).
    threads        (only with ``--only threads``) the same PETS / iLQR training job through
                   ``scripts/train.py`` and through plain Python with no thread variables set
                   (the agents' ``threads="auto"``); target: plain Python within 1.3x.
    comparison     (only with ``--only comparison``) one iLQR run on the local and on the Ray sweep
                   backend: Ray's overhead beyond its start-up; target <= 5 % of the run.
    models_gp      GP fit (N=300, D=5, E=4; target <= 2 s), one moment-matching step (<= 2 ms), a
                   40-step moment-matched trajectory plus gradient (``mbrl_agents.models.trajectory``;
                   <= 0.2 s), and fit time vs N,
                   exact and sparse (M=200), with the plot ``gp_fit_vs_n.png``.

Thread setting: torch and BLAS run with one thread (``torch.set_num_threads(1)``,
``OPENBLAS_NUM_THREADS=1``) unless ``--threads`` says otherwise; every JSON records it, with the
machine's core count. Figures are medians over repeats (decision times: median and 90th percentile
over every decision of every repeated episode). Every section is deterministic apart from its
timings: all randomness comes from seeded generators, and the MPC sections check that repeated
episodes give the same return. All planning runs in float64 on the CPU.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from mbrl_agents.bench import (
    agents,
    ball_paddle_agents,
    comparison,
    envs,
    ilqr,
    models_ensemble,
    models_gp,
    mujoco,
    peers,
    pilco,
    sampling,
    threads,
)
from mbrl_agents.bench.harness import DEFAULT_OUT, ROOT, Opts, Section, cell, run_section, write_report

SECTIONS: dict[str, Section] = {s.name: s for s in (
    Section("envs", envs.bench_envs, envs.REPORT_FIELDS),
    Section("ilqr_mpc", ilqr.bench_ilqr_mpc, ilqr.MPC_REPORT_FIELDS),
    Section("ilqr_batch", ilqr.bench_ilqr_batch, ilqr.BATCH_REPORT_FIELDS),
    Section("cem_mpc", sampling.bench_cem_mpc, sampling.REPORT_FIELDS),
    Section("ilqr_scaling", ilqr.bench_ilqr_scaling, ilqr.SCALING_REPORT_FIELDS),
    Section("peers", peers.bench_peers, peers.REPORT_FIELDS),
    Section("models_ensemble", models_ensemble.bench_models_ensemble, models_ensemble.REPORT_FIELDS),
    Section("models_gp", models_gp.bench_models_gp, models_gp.REPORT_FIELDS),
    Section("pilco", pilco.bench_pilco, pilco.REPORT_FIELDS),
    Section("agents", agents.bench_agents, agents.REPORT_FIELDS, agents.NOTES),
    Section("mujoco", mujoco.bench_mujoco, mujoco.REPORT_FIELDS),
    Section("ball_paddle_agents", ball_paddle_agents.bench_ball_paddle_agents,
            ball_paddle_agents.REPORT_FIELDS),
    Section("threads", threads.bench_threads, threads.REPORT_FIELDS),
    Section("comparison", comparison.bench_comparison, comparison.REPORT_FIELDS),
)}
"""Every section, in run and report order."""
OPT_IN = frozenset({"threads", "comparison"})
"""Sections that run only when named in ``--only`` (several minutes of full training runs)."""


def parser() -> argparse.ArgumentParser:
    """The command line of ``scripts/bench.py``."""
    p = argparse.ArgumentParser(prog="bench.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="*", choices=sorted(SECTIONS), default=None)
    p.add_argument("--repeats", type=int, default=None, help="timed repeats (default 5; 1 with --quick)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="shrink every size (smoke test, < 60 s)")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--report-only", action="store_true", help="only rebuild the Markdown report")
    p.add_argument("--readme", default=None,
                   help="README to update between results:bench markers (default: the project's, "
                        "unless --quick or a non-default --out)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the chosen sections (all by default), writes their JSON files and the report.

    Args:
        argv: the arguments (default ``sys.argv[1:]``).

    Returns:
        The exit status.
    """
    args = parser().parse_args(argv)
    out = Path(args.out)
    default_out = out.resolve() == DEFAULT_OUT.resolve()
    readme = Path(args.readme) if args.readme else None
    if readme is None and default_out and not args.quick:
        readme = ROOT / "README.md"
    if args.report_only:
        print(write_report(out, readme, SECTIONS))
        return 0
    # before torch (and so BLAS) is first imported: nothing above imports it
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    out.mkdir(parents=True, exist_ok=True)
    opts = Opts(repeats=max(1, repeats), quick=args.quick, out=out)
    for name in args.only or [n for n in SECTIONS if n not in OPT_IN]:
        record = run_section(SECTIONS[name], opts, args.threads)
        print(f"## {name}  (torch threads {torch.get_num_threads()}, {os.cpu_count()} cores, "
              f"{record['seconds']:.1f} s)")
        for row in record["rows"]:
            print("  " + "  ".join(cell(k, v) for k, v in row.items()))
        sys.stdout.flush()
    write_report(out, readme, SECTIONS)
    return 0


__all__ = ["OPT_IN", "SECTIONS", "Opts", "Section", "main", "parser"]
