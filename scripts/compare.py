#!/usr/bin/env python
"""Algorithms x envs x seeds: run train.py for each, then tabulate and plot the JSON summaries.

Usage:
    # the SAC baselines of results/baselines (about 25 minutes on 2 cores with --jobs 2)
    python scripts/compare.py run --algos sac --envs mbrl/PendulumSwingUp-v0 Pendulum-v1 \
        --seeds 0 1 2 --total-timesteps 20000 --eval-freq 500 --out results/baselines --jobs 2
    # tables, CSV and plot only, from the summaries already there
    python scripts/compare.py report results/baselines
    # one report over several folders (one table, one figure per env, the statistics)
    python scripts/compare.py report results/baselines results/mbrl results/mbpo --out results/headline

    # a sweep file (algos, envs, seeds, budgets per pair, evaluation), on Ray
    python scripts/compare.py run --config sweep.yml --out results/sweep --backend ray
    # where it stands: done, running, stopped (resumable) and pending runs, the time left
    python scripts/compare.py status --config sweep.yml --out results/sweep --brief

The sweep itself is :mod:`mbrl_agents.comparison.sweep`: bad algos, envs and budgets, and a
results folder that holds a run with other settings, are refused before anything runs. A run whose
summary already exists is skipped (interrupt and restart freely); ``--force`` reruns.
``report`` writes ``summary.csv``, ``curves.png``, one ``curves_<env>.png`` per env (log axis,
median and interquartile band, oracle and random lines), ``stats.json`` with ``aggregate.png``,
``performance_profile.png``, ``probability_of_improvement.png`` (each model-based algo against SAC)
and ``sample_efficiency.png`` (IQM against env steps) of the normalised scores (with the ``compare``
extra), and ``README.md`` into the folder, and the table into the project README between
``<!-- results:<folder name>:start/end -->`` markers if present. A combined report (several
folders, ``--out``) is the headline: its statistics and figures go into the README block too
(``make report`` writes ``results/headline`` from every results folder; ``make headline`` first runs
every folder's ``sweep.yml`` into it).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mbrl_agents.comparison.report import env_figures, pilco_cost_figure, score_statistics  # noqa: E402
from mbrl_agents.comparison.sweep import (  # noqa: E402
    BACKENDS,
    BUSY,
    STATES,
    SweepConfig,
    SweepError,
    remaining_seconds,
    run_sweep,
    sweep_status,
)
from mbrl_agents.results import (  # noqa: E402
    csv_rows,
    keep_history,
    load_summaries,
    markdown_table,
    plot_curves,
    replace_between_markers,
    score_references,
    speedup_lower_bounds,
    variant_table,
)

#: Return thresholds reported per env (Pendulum-v1: the usual "solved" line of -200).
THRESHOLDS = {"Pendulum-v1": -200.0}
#: Other envs with oracle references are thresholded at this normalised score.
SCORE_THRESHOLD = 0.9
#: Envs without a score threshold: the LQ env's random returns are ~10^6 times the optimum, so
#: score 0.9 means nothing there (LQR is checked against the true-model LQR in the tests).
UNSCORED = frozenset({"mbrl/LinearQuadratic-v0"})
NORMALISATION = ROOT / "results" / "oracle" / "normalisation.json"


def reference_file() -> dict[str, dict[str, Any]]:
    """The committed score references (``results/oracle/normalisation.json``), or none."""
    return json.loads(NORMALISATION.read_text()) if NORMALISATION.exists() else {}


def thresholds() -> dict[str, float]:
    """:data:`THRESHOLDS`, plus the return of score :data:`SCORE_THRESHOLD` for every other env
    in ``results/oracle/normalisation.json`` (``R_random + 0.9 (R_oracle - R_random)``)."""
    out = dict(THRESHOLDS)
    if NORMALISATION.exists():
        for env, ref in json.loads(NORMALISATION.read_text()).items():
            if env not in UNSCORED:
                out.setdefault(env, ref["random"] + SCORE_THRESHOLD * (ref["oracle"] - ref["random"]))
    return out


def success_criteria(env_ids: set[str]) -> dict[str, tuple[dict[str, float], str]]:
    """Per env id whose class declares ``metadata["episode_success"]`` (``mbrl/BallPaddle-v0``):
    that criterion and the metric its tables show (the first of ``metadata["episode_metrics"]``)."""
    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    import envs  # noqa: F401  (registers the mbrl/ ids)

    out = {}
    for env_id in sorted(env_ids):
        try:
            spec = gym.spec(env_id)
        except gym.error.Error:
            continue
        creator = spec.entry_point if callable(spec.entry_point) else load_env_creator(spec.entry_point)
        metadata = getattr(creator, "metadata", None) or {}
        criterion, metrics = metadata.get("episode_success"), tuple(metadata.get("episode_metrics", ()))
        if criterion and metrics:
            out[env_id] = ({str(k): float(v) for k, v in criterion.items()}, str(metrics[0]))
    return out


def sweep_config(args: argparse.Namespace) -> SweepConfig | None:
    """The sweep of ``run`` / ``status``: ``--config``'s file or the flags; None (after an error
    line) when both or neither are given."""
    if args.config:
        if args.algos or args.envs:
            print("compare.py: error: give either --config or --algos/--envs", file=sys.stderr)
            return None
        return SweepConfig.from_yaml(args.config)
    if not args.algos or not args.envs:
        print("compare.py: error: --algos and --envs are required without --config", file=sys.stderr)
        return None
    return SweepConfig(algos=tuple(args.algos), envs=tuple(args.envs), seeds=tuple(args.seeds),
                       total_timesteps=args.total_timesteps, eval_freq=args.eval_freq,
                       eval_episodes=args.eval_episodes)


def status(args: argparse.Namespace) -> int:
    """Prints where every run of the sweep stands in ``--out`` and the time the rest needs."""
    try:
        config = sweep_config(args)
        if config is None:
            return 2
        statuses = sweep_status(config, args.out)
    except SweepError as err:
        print(f"compare.py: error: {err}", file=sys.stderr)
        return 2
    shown = [st for st in statuses if not (args.brief and st.state == "done")]
    width = max((len(st.run.name) for st in shown), default=0)
    if shown:
        print(f"{'run':<{width}}  {'state':<8} {'env steps':>17}  {'final return':>12}  {'wall':>7}  detail")
    for st in shown:
        steps = f"{st.steps:,} / {st.run.total_timesteps:,}"
        final = f"{st.summary['final_return_mean']:.1f}" if st.summary else "–"
        wall = f"{st.summary['wall_time_s']:.0f} s" if st.summary and "wall_time_s" in st.summary else "–"
        print(f"{st.run.name:<{width}}  {st.state:<8} {steps:>17}  {final:>12}  {wall:>7}  {st.detail[:80]}")
    counts = {state: sum(st.state == state for st in statuses) for state in STATES}
    seconds, unestimated = remaining_seconds(statuses)
    tally = ", ".join(f"{n} {state}" for state, n in counts.items())
    print(("\n" if shown else "") + f"{len(statuses)} runs: {tally}")
    if counts["done"] < len(statuses):
        left = f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"
        skipped = f"; not counted: {len(unestimated)} run(s) of pairs with none finished" * bool(unestimated)
        print(f"left: about {left} of training (one process each; at the pace of the "
              f"pair's finished runs, with whatever ran beside them){skipped}")
    if counts["stopped"]:
        print("stopped runs continue from their checkpoints with the same `compare.py run`; a failed "
              "one's log (OUT/<run>.log) says why")
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        config = sweep_config(args)
        if config is None:
            return 2
        codes = run_sweep(config, args.out, backend=args.backend, jobs=args.jobs, address=args.address,
                          num_cpus=args.num_cpus, num_gpus=args.num_gpus, force=args.force,
                          tensorboard_log=args.tensorboard_log)
    except SweepError as err:
        print(f"compare.py: error: {err}", file=sys.stderr)
        return 2
    report(argparse.Namespace(folder=[str(args.out)], out=None, readme=args.readme))
    return 1 if any(c not in (0, BUSY) for c in codes.values()) else 0


def report(args: argparse.Namespace) -> int:
    sources = [Path(f) for f in (args.folder if isinstance(args.folder, list) else [args.folder])]
    if len(sources) > 1 and not getattr(args, "out", None):
        print("compare.py: error: several folders need --out (where the combined report goes)",
              file=sys.stderr)
        return 2
    folder = Path(args.out) if getattr(args, "out", None) else sources[0]
    folder.mkdir(parents=True, exist_ok=True)
    summaries = [s for src in sources for s in load_summaries(src)]
    if not summaries:
        print(f"no summaries in {', '.join(map(str, sources))}", file=sys.stderr)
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
    if speedup_lower_bounds(summaries, limits):
        table += ("\nA speed-up `> N×`: no model-free agent reached the threshold within its budget; N is "
                  "the smallest model-free budget on the env over the agent's median steps to it.\n")
    criteria = success_criteria({str(s["env"]).partition("@")[0] for s in summaries})
    for env_id, (criterion, metric) in criteria.items():
        table += (f"\nThe variants of `{env_id}` side by side (an env's `metadata[\"episode_success\"]`; "
                  "medians over seeds of the evaluations' means):\n\n"
                  + variant_table(summaries, env_id, criterion, metric))
    has_curves = any(len(s["eval"]) > 1 for s in summaries)
    if has_curves:
        plot_curves(summaries, folder / "curves.png", limits)
    references = {e: r for e, r in {**reference_file(), **refs}.items() if e not in UNSCORED}
    figures = env_figures(summaries, folder, references, limits) if has_curves else []
    costs = pilco_cost_figure(summaries, folder)
    if costs is not None:
        figures.append(costs)
    statistics, data = score_statistics(summaries, references, folder)
    if data:
        (folder / "stats.json").write_text(json.dumps(data, indent=2) + "\n")
    origin = "this folder" if sources == [folder] else ", ".join(f"`{src}`" for src in sources)
    command = " ".join(str(src) for src in sources) + ("" if sources == [folder] else f" --out {folder}")
    generated = (f"# {folder.name}\n\nGenerated by `python scripts/compare.py report {command}` from the "
                 f"JSON summaries in {origin} (each written by `scripts/train.py --json-summary`).\n\n"
                 f"{table}{statistics}" + ("\n![eval return curves](curves.png)\n" if has_curves else "")
                 + "".join(f"\n![{p.stem}]({p.name})\n" for p in figures))
    target = folder / "README.md"
    target.write_text(keep_history(target.read_text() if target.exists() else None, generated))
    readme = Path(args.readme)
    if readme.exists():
        block = table
        if sources != [folder]:
            # a combined report is the headline: its statistics and figures go into the README too
            where = Path(os.path.relpath(folder.resolve(), readme.resolve().parent)).as_posix()
            block += re.sub(r"\]\(([^)/]+\.png)\)", lambda m: f"]({where}/{m.group(1)})",
                            statistics + "".join(f"\n![{p.stem}]({p.name})\n" for p in figures))
        text = readme.read_text()
        try:
            readme.write_text(replace_between_markers(text, f"results:{folder.name}", block))
        except ValueError:
            pass
    print(table)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train algos x envs x seeds, then report")
    t = sub.add_parser("status", help="where each run of a sweep stands (done, running, stopped, pending) "
                       "and the training time left; changes nothing")
    t.add_argument("--brief", action="store_true", help="list only the runs not done yet")
    for q in (r, t):
        q.add_argument("--config", default=None,
                       help="a sweep YAML (SweepConfig's fields) instead of the flags")
        q.add_argument("--algos", nargs="+", default=None)
        q.add_argument("--envs", nargs="+", default=None,
                       help="env ids, or ID@key=value,... with constructor arguments (e.g. "
                       "mbrl/BallPaddle-v0@action_mode=joint_acc)")
        q.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
        q.add_argument("--total-timesteps", type=int, default=None,
                       help="budget of every pair (default: the tuned n_timesteps of each algo's YAML)")
        q.add_argument("--eval-freq", type=int, default=500)
        q.add_argument("--eval-episodes", type=int, default=5)
        q.add_argument("--out", required=True)
    r.add_argument("--tensorboard-log", default=None, help="TensorBoard root (default: OUT/tb)")
    r.add_argument("--backend", choices=BACKENDS, default="local")
    r.add_argument("--jobs", type=int, default=2, help="local backend: runs in parallel (one core each)")
    r.add_argument("--address", default=None, help="ray backend: cluster address (default: RAY_ADDRESS, "
                   "else a local Ray)")
    r.add_argument("--num-cpus", type=float, default=1.0, help="ray backend: CPUs per run")
    r.add_argument("--num-gpus", type=float, default=0.0, help="ray backend: GPUs per run")
    r.add_argument("--force", action="store_true", help="rerun even if a summary exists")
    r.add_argument("--readme", default=str(ROOT / "README.md"))
    s = sub.add_parser("report", help="tables, CSV and plot from existing summaries")
    s.add_argument("folder", nargs="+", help="results folder(s); several are reported together into --out")
    s.add_argument("--out", default=None, help="where a combined report of several folders goes")
    s.add_argument("--readme", default=str(ROOT / "README.md"))
    args = p.parse_args()
    return {"run": run, "status": status, "report": report}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
