#!/usr/bin/env python
"""Algorithms x envs x seeds: run train.py for each, then tabulate and plot the JSON summaries.

Usage:
    # the SAC baselines of results/baselines (about 25 minutes on 2 cores with --jobs 2)
    python scripts/compare.py run --algos sac --envs mbrl/PendulumSwingUp-v0 Pendulum-v1 \
        --seeds 0 1 2 --total-timesteps 20000 --eval-freq 500 --out results/baselines --jobs 2
    # tables, CSV and plot only, from the summaries already there
    python scripts/compare.py report results/baselines

A run whose summary already exists is skipped (interrupt and restart freely); ``--force`` reruns.
``report`` writes ``summary.csv``, ``curves.png`` and ``README.md`` into the folder, and the table
into the project README between ``<!-- results:<folder name>:start/end -->`` markers if present.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mbrl_agents.results import (  # noqa: E402
    csv_rows,
    load_summaries,
    markdown_table,
    plot_curves,
    replace_between_markers,
    score_references,
)

#: Return thresholds reported per env (Pendulum-v1: the usual "solved" line of -200).
THRESHOLDS = {"Pendulum-v1": -200.0}
#: Other envs with oracle references are thresholded at this normalised score.
SCORE_THRESHOLD = 0.9
#: Envs without a score threshold: the LQ env's random returns are ~10^6 times the optimum, so
#: score 0.9 means nothing there (LQR is checked against the true-model LQR in the tests).
UNSCORED = frozenset({"mbrl/LinearQuadratic-v0"})
NORMALISATION = ROOT / "results" / "oracle" / "normalisation.json"


def thresholds() -> dict[str, float]:
    """:data:`THRESHOLDS`, plus the return of score :data:`SCORE_THRESHOLD` for every other env
    in ``results/oracle/normalisation.json`` (``R_random + 0.9 (R_oracle - R_random)``)."""
    out = dict(THRESHOLDS)
    if NORMALISATION.exists():
        for env, ref in json.loads(NORMALISATION.read_text()).items():
            if env not in UNSCORED:
                out.setdefault(env, ref["random"] + SCORE_THRESHOLD * (ref["oracle"] - ref["random"]))
    return out


def _summary_path(out: Path, algo: str, env: str, seed: int) -> Path:
    return out / f"{algo}_{env.replace('/', '-')}_s{seed}.json"


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for algo in args.algos:
        for env in args.envs:
            for seed in args.seeds:
                path = _summary_path(out, algo, env, seed)
                if path.exists() and not args.force:
                    print(f"skip (done): {path}")
                    continue
                cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "--algo", algo, "--env", env,
                       "--seed", str(seed), "--eval-freq", str(args.eval_freq), "--eval-episodes",
                       str(args.eval_episodes), "--tensorboard-log", args.tensorboard_log,
                       "--json-summary", str(path), "--verbose", "0"]
                if args.total_timesteps is not None:
                    cmd += ["--total-timesteps", str(args.total_timesteps)]
                jobs.append((f"{algo} {env} seed {seed}", cmd, path))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def launch(job: tuple[str, list[str], Path]) -> int:
        name, cmd, path = job
        log = path.with_suffix(".log")
        with open(log, "w") as fh:
            rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
        print(f"{'done' if rc == 0 else f'FAILED (rc={rc}, see {log})'}: {name}", flush=True)
        if rc == 0:
            log.unlink()
        return rc

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        codes = list(pool.map(launch, jobs))
    report(argparse.Namespace(folder=str(out), readme=args.readme))
    return 1 if any(codes) else 0


def report(args: argparse.Namespace) -> int:
    folder = Path(args.folder)
    summaries = load_summaries(folder)
    if not summaries:
        print(f"no summaries in {folder}", file=sys.stderr)
        return 1
    limits = thresholds()
    table = markdown_table(summaries, limits)
    rows = csv_rows(summaries, limits)
    with open(folder / "summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    refs = score_references(summaries)
    extra = ""
    if refs:
        (folder / "normalisation.json").write_text(json.dumps(refs, indent=2) + "\n")
        extra = "\nEnds of the normalised score, `score = (R - R_random) / (R_oracle - R_random)` " \
                "(`normalisation.json`):\n\n| env | R_random | R_oracle | best oracle |\n|---|---|---|---|\n"
        extra += "".join(f"| `{env}` | {r['random']:.1f} | {r['oracle']:.1f} | {r['oracle_algo']} |\n"
                         for env, r in refs.items())
        table = table + extra
    scored = sorted(e for e in limits if e not in THRESHOLDS and any(s["env"] == e for s in summaries))
    if scored:
        table += ("\nThresholds: " + ", ".join(f"`{e}` {limits[e]:.1f} = normalised score {SCORE_THRESHOLD}"
                                                 for e in scored)
                  + " (`results/oracle/normalisation.json`); `Pendulum-v1` -200.\n")
    has_curves = any(len(s["eval"]) > 1 for s in summaries)
    if has_curves:
        plot_curves(summaries, folder / "curves.png", limits)
    (folder / "README.md").write_text(
        f"# {folder.name}\n\nGenerated by `python scripts/compare.py report {folder}` from the JSON "
        "summaries in this folder (each written by `scripts/train.py --json-summary`).\n\n"
        f"{table}" + ("\n![eval return curves](curves.png)\n" if has_curves else "")
    )
    readme = Path(args.readme)
    if readme.exists():
        text = readme.read_text()
        try:
            readme.write_text(replace_between_markers(text, f"results:{folder.name}", table))
        except ValueError:
            pass
    print(table)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train algos x envs x seeds, then report")
    r.add_argument("--algos", nargs="+", required=True)
    r.add_argument("--envs", nargs="+", required=True)
    r.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    r.add_argument("--total-timesteps", type=int, default=None)
    r.add_argument("--eval-freq", type=int, default=500)
    r.add_argument("--eval-episodes", type=int, default=5)
    r.add_argument("--out", required=True)
    r.add_argument("--tensorboard-log", default="runs/compare")
    r.add_argument("--jobs", type=int, default=2, help="runs in parallel (one core each)")
    r.add_argument("--force", action="store_true", help="rerun even if a summary exists")
    r.add_argument("--readme", default=str(ROOT / "README.md"))
    s = sub.add_parser("report", help="tables, CSV and plot from existing summaries")
    s.add_argument("folder")
    s.add_argument("--readme", default=str(ROOT / "README.md"))
    args = p.parse_args()
    return run(args) if args.cmd == "run" else report(args)


if __name__ == "__main__":
    sys.exit(main())
