"""Reading JSON run summaries and turning them into tables and plots (used by scripts/compare.py).

A summary is what :func:`mbrl_agents.training.train` writes: ``{"algo", "env", "seed",
"total_timesteps", "wall_time_s", "eval": [{"timesteps", "return_mean", "return_std"}, ...],
"final_return_mean", "final_return_std"}``.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Files that ``scripts/compare.py report`` writes next to the summaries (not summaries themselves).
REPORT_FILES = frozenset({"normalisation.json", "sweep.json", "stats.json"})
#: Prefixes of other scripts' reference files kept next to the summaries
#: (``scripts/oracle_same_starts.py``, ``scripts/ball_paddle_demo.py``, ``scripts/ball_paddle_gif.py``,
#: ``scripts/ball_paddle_model_error.py``, ``scripts/ilqr_plan_quality.py``, ``scripts/exact_mpc.py``).
REFERENCE_PREFIXES = ("oracle_same_starts_", "scripted_", "learned_vs_scripted", "model_error",
                      "plan_quality")
#: ... and suffixes (``scripts/exact_mpc.py``'s ``<task>_exact_mpc.json``, one per task).
REFERENCE_SUFFIXES = ("_exact_mpc.json",)

REQUIRED_KEYS = (
    "algo", "env", "seed", "total_timesteps", "wall_time_s", "eval", "final_return_mean",
    "final_return_std",
)


def load_summaries(folder: str | Path) -> list[dict[str, Any]]:
    """Loads every ``*.json`` summary in a folder (sorted by algo, env, seed).

    Raises:
        ValueError: naming the file, if a summary lacks a required key.
    """
    out = []
    for path in sorted(Path(folder).glob("*.json")):
        if path.name in REPORT_FILES or path.name.startswith(REFERENCE_PREFIXES) \
                or path.name.endswith(REFERENCE_SUFFIXES):
            continue
        data = json.loads(path.read_text())
        missing = [k for k in REQUIRED_KEYS if k not in data]
        if missing:
            raise ValueError(f"{path}: not a run summary, missing {missing}")
        out.append(data)
    return sorted(out, key=lambda d: (d["algo"], d["env"], d["seed"]))


def first_crossing(summary: Mapping[str, Any], threshold: float) -> int | None:
    """The first evaluated step whose mean return is >= threshold, or None if none is."""
    for record in summary["eval"]:
        if record["return_mean"] >= threshold:
            return int(record["timesteps"])
    return None


def _episode_values(record: Mapping[str, Any], key: str) -> list[float] | None:
    """The per-episode values of an evaluation record: ``length`` (its ``lengths``) or a metric."""
    values = record.get("lengths" if key == "length" else key)
    return None if not isinstance(values, list) else [float(v) for v in values]


def first_success(summary: Mapping[str, Any], criterion: Mapping[str, float]) -> int | None:
    """The first evaluated step at which some evaluation episode met every minimum of ``criterion``.

    Args:
        summary: a run summary whose evaluation records hold per-episode lists (``lengths`` and the
            env's ``episode_metrics``, e.g. ``bounces``).
        criterion: per-episode quantity -> minimum, e.g. ``{"length": 500, "bounces": 10}`` (an env's
            ``metadata["episode_success"]``).

    Returns:
        The step, or None if no evaluation had such an episode (or the records lack a quantity).
    """
    for record in summary["eval"]:
        columns = [_episode_values(record, key) for key in criterion]
        if any(c is None for c in columns):
            continue
        for episode in zip(*columns):  # type: ignore[arg-type]
            if all(v >= m for v, m in zip(episode, criterion.values())):
                return int(record["timesteps"])
    return None


def record_at(summary: Mapping[str, Any], steps: int) -> Mapping[str, Any] | None:
    """The evaluation record at exactly ``steps`` env steps, or None."""
    return next((r for r in summary["eval"] if int(r["timesteps"]) == steps), None)


def criterion_text(criterion: Mapping[str, float]) -> str:
    """``{"length": 500, "bounces": 10}`` -> ``"length ≥ 500, bounces ≥ 10"``."""
    return ", ".join(f"{k} ≥ {v:g}" for k, v in criterion.items())


def _n_seeds(n: int) -> str:
    """``"1 seed"``, ``"3 seeds"``: a count of runs in tables and legends."""
    return f"{n} seed{'' if n == 1 else 's'}"


def variant_table(summaries: Sequence[Mapping[str, Any]], env_id: str, criterion: Mapping[str, float],
                  metric: str, at_steps: Sequence[int] = (10_000,)) -> str:
    """One env's variants (its ``ID@key=value`` specs) side by side: per algorithm the env steps
    until an evaluation episode met ``criterion`` (per seed), and ``metric`` and the return at
    fixed budgets (medians over seeds of the evaluations' means).

    Args:
        summaries: run summaries (those of other envs are ignored).
        env_id: the env's id; its runs' ``env`` labels (``ID`` or ``ID@...``) become the columns.
        criterion: per-episode minima (see :func:`first_success`).
        metric: the per-episode metric shown at the budgets (e.g. ``"bounces"``).
        at_steps: budgets to report besides each run's own; a budget no run evaluated is left out.

    Returns:
        Markdown (ends with a newline), or ``""`` when the env has no runs.
    """
    runs = [s for s in summaries if str(s["env"]).partition("@")[0] == env_id]
    if not runs:
        return ""
    variants = sorted({str(s["env"]) for s in runs}, key=lambda e: (e != env_id, e))
    names = [v.partition("@")[2] or "default" for v in variants]
    lines = [f"| `{env_id}` | " + " | ".join(f"`{n}`" for n in names) + " |",
             "|---|" + "---|" * len(variants)]
    grouped = group(runs)
    for algo in sorted({str(s["algo"]) for s in runs}):
        cells = []
        for v in variants:
            mine = grouped.get((algo, v), [])
            cells.append("–" if not mine else ", ".join(
                f"s{r['seed']}: " + ("never" if (st := first_success(r, criterion)) is None else f"{st:,}")
                for r in mine))
        lines.append(f"| {algo}: env steps until an eval episode has {criterion_text(criterion)} | "
                     + " | ".join(cells) + " |")
        budgets = sorted({int(r["total_timesteps"]) for r in runs if r["algo"] == algo} | set(at_steps))
        for steps in budgets:
            cells, any_cell = [], False
            for v in variants:
                records = [rec for r in grouped.get((algo, v), [])
                           if (rec := record_at(r, steps)) is not None]
                if not records:
                    cells.append("–")
                    continue
                any_cell = True
                values = [float(rec.get(f"{metric}_mean", np.nan)) for rec in records]
                returns = [float(rec["return_mean"]) for rec in records]
                cells.append(f"{np.median(values):.1f} {metric}, return {np.median(returns):.1f} "
                             f"({_n_seeds(len(records))})")
            if any_cell:
                lines.append(f"| {algo}: {metric} and return at {steps:,} steps | "
                             + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def group(summaries: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str], list[Mapping[str, Any]]]:
    """Groups summaries by ``(algo, env)``."""
    out: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for s in summaries:
        out[(s["algo"], s["env"])].append(s)
    return dict(out)


def _fmt_steps(steps: Sequence[int | None]) -> str:
    return ", ".join("never" if s is None else f"{s:,}" for s in steps)


#: The model-free baselines (SB3's own agents) that speed-ups in env steps are measured against.
MODEL_FREE = frozenset({"sac", "td3", "ppo"})


def steps_to_threshold(runs: Sequence[Mapping[str, Any]], threshold: float) -> float:
    """Median over seeds of the first evaluated step at or above ``threshold`` (inf for a seed that
    never got there, so that the median is inf when half of the seeds never did)."""
    steps = [first_crossing(r, threshold) for r in runs]
    return float(np.median([np.inf if s is None else s for s in steps]))


def speedups(summaries: Sequence[Mapping[str, Any]], thresholds: Mapping[str, float]
             ) -> dict[tuple[str, str], float | None]:
    """Per (algo, env): how many times fewer env steps it needed to reach the env's threshold than
    the best model-free agent of the same env (median steps over seeds each; None where either
    never reached it, or the env has no threshold or no model-free run)."""
    grouped = group(summaries)
    free = _model_free_steps(grouped, thresholds)
    out: dict[tuple[str, str], float | None] = {}
    for (algo, env), runs in grouped.items():
        thr = thresholds.get(env)
        best = min((steps for steps, _ in free.get(env, [])), default=np.inf)
        mine = steps_to_threshold(runs, thr) if thr is not None else np.inf
        reached = np.isfinite(best) and np.isfinite(mine) and mine > 0  # 0: an agent that does not learn
        out[(algo, env)] = float(best / mine) if reached else None
    return out


def speedup_lower_bounds(summaries: Sequence[Mapping[str, Any]], thresholds: Mapping[str, float]
                         ) -> dict[tuple[str, str], float]:
    """Per (algo, env) that reached the env's threshold where no model-free agent did: a lower bound
    on the speed-up, the smallest model-free budget on the env over the agent's median steps.

    A model-free agent whose median never crossed the threshold would have needed more than its
    budget, so the best of them more than the smallest budget; pairs with a :func:`speedups`
    factor, without a threshold or without model-free runs are absent.
    """
    grouped = group(summaries)
    free = _model_free_steps(grouped, thresholds)
    out: dict[tuple[str, str], float] = {}
    for (algo, env), runs in grouped.items():
        thr, others = thresholds.get(env), free.get(env, [])
        if thr is None or not others or any(np.isfinite(steps) for steps, _ in others):
            continue
        mine = steps_to_threshold(runs, thr)
        if np.isfinite(mine) and mine > 0:
            out[(algo, env)] = min(budget for _, budget in others) / mine
    return out


def _model_free_steps(grouped: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                      thresholds: Mapping[str, float]) -> dict[str, list[tuple[float, int]]]:
    """Per env with a threshold: ``(median steps to it, largest budget)`` of each model-free agent
    there, each computed once."""
    out: dict[str, list[tuple[float, int]]] = {}
    for (algo, env), runs in grouped.items():
        if algo in MODEL_FREE and env in thresholds:
            out.setdefault(env, []).append((steps_to_threshold(runs, thresholds[env]),
                                            max(int(x["total_timesteps"]) for x in runs)))
    return out


def markdown_table(
    summaries: Sequence[Mapping[str, Any]], thresholds: Mapping[str, float] | None = None
) -> str:
    """A Markdown table: one row per (algo, env) with final returns over seeds and threshold steps.

    Args:
        summaries: run summaries.
        thresholds: env id -> return threshold; adds the first step each seed reached it.

    Returns:
        The table as Markdown text (ends with a newline).
    """
    thresholds = dict(thresholds or {})
    speed = speedups(summaries, thresholds)
    bounds = speedup_lower_bounds(summaries, thresholds)
    lines = [
        "| algo | env | seeds | steps | final return, median (min … max) | "
        "first step ≥ threshold, per seed | speed-up in steps vs best model-free | wall time / run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (algo, env), runs in sorted(group(summaries).items()):
        finals = np.array([r["final_return_mean"] for r in runs])
        steps = sorted({int(r["total_timesteps"]) for r in runs})
        thr = thresholds.get(env)
        crossing = (
            f"{thr:g}: " + _fmt_steps([first_crossing(r, thr) for r in runs]) if thr is not None else "–"
        )
        wall = np.median([r["wall_time_s"] for r in runs])
        factor = speed[(algo, env)]
        speed_up = "–" if factor is None else f"{factor:.1f}×"
        if (algo, env) in bounds:  # no model-free agent got there within its budget
            speed_up = f"> {bounds[(algo, env)]:.1f}×"
        lines.append(
            f"| {algo} | `{env}` | {', '.join(str(r['seed']) for r in runs)} | "
            f"{', '.join(f'{s:,}' for s in steps)} | {np.median(finals):.1f} ({finals.min():.1f} … "
            f"{finals.max():.1f}) | {crossing} | {speed_up} | {wall:.0f} s |"
        )
    return "\n".join(lines) + "\n"


def csv_rows(
    summaries: Sequence[Mapping[str, Any]], thresholds: Mapping[str, float] | None = None
) -> list[dict[str, Any]]:
    """One flat row per run, for CSV: algo, env, seed, steps, final return, threshold step."""
    thresholds = dict(thresholds or {})
    rows = []
    for s in summaries:
        thr = thresholds.get(s["env"])
        rows.append({
            "algo": s["algo"], "env": s["env"], "seed": s["seed"],
            "total_timesteps": s["total_timesteps"], "wall_time_s": s["wall_time_s"],
            "final_return_mean": s["final_return_mean"], "final_return_std": s["final_return_std"],
            "threshold": "" if thr is None else thr,
            "first_step_at_threshold": "" if thr is None else (first_crossing(s, thr) or ""),
        })
    return rows


def _seeds_label(algo: str, n: int) -> str:
    """A curve's legend entry: the algo and its number of seeds (``"pets (1 seed)"``)."""
    return f"{algo} ({_n_seeds(n)})"


def plot_curves(
    summaries: Sequence[Mapping[str, Any]], path: str | Path,
    thresholds: Mapping[str, float] | None = None,
) -> None:
    """Eval return vs env steps, one panel per env, median and min-max band over seeds per algo."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    thresholds = dict(thresholds or {})
    grouped = group(summaries)
    env_ids = sorted({env for _, env in grouped})
    fig, axes = plt.subplots(1, len(env_ids), figsize=(5.5 * len(env_ids), 4), squeeze=False)
    for ax, env in zip(axes[0], env_ids):
        for (algo, e), runs in sorted(grouped.items()):
            if e != env:
                continue
            common = sorted(set.intersection(*[{r["timesteps"] for r in s["eval"]} for s in runs]))
            curves = np.array([[next(r["return_mean"] for r in s["eval"] if r["timesteps"] == t)
                                for t in common] for s in runs])
            line, = ax.plot(common, np.median(curves, axis=0), label=_seeds_label(algo, len(runs)))
            ax.fill_between(common, curves.min(axis=0), curves.max(axis=0), alpha=0.2,
                            color=line.get_color())
        if env in thresholds:
            ax.axhline(thresholds[env], color="gray", ls="--", lw=1, label=f"threshold {thresholds[env]:g}")
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel("eval return (deterministic)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _eval_matrix(runs: Sequence[Mapping[str, Any]]) -> tuple[list[int], np.ndarray]:
    """The evaluation steps every run has, and the returns there ``(seeds, steps)``."""
    common = sorted(set.intersection(*[{r["timesteps"] for r in s["eval"]} for s in runs]))
    return common, np.array([[next(r["return_mean"] for r in s["eval"] if r["timesteps"] == t)
                              for t in common] for s in runs])


def plot_env(summaries: Sequence[Mapping[str, Any]], env: str, path: str | Path,
             references: Mapping[str, Any] | None = None, threshold: float | None = None) -> Path:
    """One env's figure: every algo's eval return against env steps on a log axis (median and
    interquartile band over seeds), with the oracle and random references as lines.

    Agents that do not learn (one evaluation at step 0) are drawn as references, not curves.

    Returns:
        ``path``.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.5, 4.2))
    ax = fig.add_subplot()
    for (algo, e), runs in sorted(group(summaries).items()):
        if e != env:
            continue
        steps, curves = _eval_matrix(runs)
        learned = [i for i, t in enumerate(steps) if t > 0]
        if not learned:
            continue
        x = [steps[i] for i in learned]
        y = curves[:, learned]
        style = "--" if algo in MODEL_FREE else "-"
        line, = ax.plot(x, np.median(y, axis=0), style, marker="o", ms=3, label=_seeds_label(algo, len(runs)))
        ax.fill_between(x, np.percentile(y, 25, axis=0), np.percentile(y, 75, axis=0), alpha=0.2,
                        color=line.get_color())
    if references:
        ax.axhline(references["oracle"], color="black", lw=1, label=f"oracle ({references['oracle_algo']})")
        ax.axhline(references["random"], color="gray", lw=1, ls=":", label="random")
    if threshold is not None:
        ax.axhline(threshold, color="gray", lw=1, ls="--", label=f"threshold {threshold:g}")
    ax.set_xscale("log")
    ax.set_title(env)
    ax.set_xlabel("env steps (log)")
    ax.set_ylabel("eval return: median, IQR over seeds")
    ax.grid(alpha=0.3, which="both")
    # outside the axes: the model-based curves sit in the top-left corner where "best" would put it
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    return out


def score_references(summaries: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The ends of the normalised score per env, from ``random`` and ``*-oracle`` runs.

    ``R_random`` is the median final return of the ``random`` runs, ``R_oracle`` the best median
    among the oracles; ``score = (R - R_random) / (R_oracle - R_random)``.

    Returns:
        ``{env: {"random": R_random, "oracle": R_oracle, "oracle_algo": name, "oracles": {...}}}``
        for every env that has both.
    """
    out: dict[str, dict[str, Any]] = {}
    by_env: dict[str, dict[str, float]] = defaultdict(dict)
    for (algo, env), runs in group(summaries).items():
        by_env[env][algo] = float(np.median([r["final_return_mean"] for r in runs]))
    for env, medians in sorted(by_env.items()):
        oracles = {a: v for a, v in medians.items() if a.endswith("-oracle")}
        if "random" in medians and oracles:
            best = max(oracles, key=lambda a: oracles[a])
            out[env] = {"random": medians["random"], "oracle": oracles[best], "oracle_algo": best,
                        "oracles": oracles}
    return out


def normalised_score(ret: float, reference: Mapping[str, Any]) -> float:
    """``(R - R_random) / (R_oracle - R_random)`` for one env's :func:`score_references` entry."""
    span = reference["oracle"] - reference["random"]
    if span <= 0:
        raise ValueError(f"the oracle ({reference['oracle']}) does not beat random ({reference['random']})")
    return (ret - reference["random"]) / span


def replace_between_markers(text: str, name: str, body: str) -> str:
    """Replaces what stands between ``<!-- name:start -->`` and ``<!-- name:end -->``.

    Raises:
        ValueError: if the markers are missing.
    """
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"markers {start} ... {end} not found")
    return text[: i + len(start)] + "\n" + body + text[j:]


#: The heading of the hand-written part of a generated results README, kept on regeneration.
HISTORY_HEADING = "## History"


def keep_history(old: str | None, generated: str) -> str:
    """``generated`` followed by the hand-written ``## History`` section of ``old``, if it has one.

    Results READMEs are rewritten from the JSON summaries on every report; the history of earlier
    settings below :data:`HISTORY_HEADING` is written by hand and survives that.
    """
    if old is None:
        return generated
    text = "\n" + old  # a file that is nothing but its history starts with the heading
    i = text.find(f"\n{HISTORY_HEADING}\n")
    if i < 0:
        return generated
    return generated.rstrip("\n") + "\n" + text[i:]
