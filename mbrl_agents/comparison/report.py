"""A sweep's report beyond the table: one figure per env and reliable statistics of the scores.

- :func:`env_figures`: for each env, every algo's evaluation return against env steps (log axis;
  median and interquartile band over seeds) with the oracle and random references as lines.
- :func:`score_statistics`: the normalised final scores ``(R - R_random) / (R_oracle - R_random)``
  of every algo over seeds (runs) and the envs with references (tasks), aggregated with
  :mod:`~mbrl_agents.comparison.stats` (IQM, mean, median, optimality gap with stratified-bootstrap
  95 % intervals), as a Markdown table and plain data. The algorithms compared are those that ran
  every such env, on the seeds they all have (stratified bootstraps need equal run counts); the
  others are named.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mbrl_agents.results import group, normalised_score, plot_env


def env_figures(summaries: Sequence[Mapping[str, Any]], folder: Path,
                references: Mapping[str, Mapping[str, Any]], thresholds: Mapping[str, float]) -> list[Path]:
    """Writes ``curves_<env>.png`` for every env with a learning run; returns the paths."""
    paths = []
    for env in sorted({s["env"] for s in summaries}):
        if not any(len(s["eval"]) > 1 or s["total_timesteps"] > 0 for s in summaries if s["env"] == env):
            continue
        name = f"curves_{env.replace('/', '-')}.png"
        paths.append(plot_env(summaries, env, folder / name, references.get(env), thresholds.get(env)))
    return paths


def pilco_cost_figure(summaries: Sequence[Mapping[str, Any]], folder: Path) -> Path | None:
    """Writes ``pilco_costs.png``: PILCO's predicted vs realised cost of every episode it ran with an
    optimised policy, one panel per env, one line pair per seed; None without PILCO runs.

    The predicted cost is the moment-matched expectation the optimiser minimised (summed over the
    first ``H + 1`` states); the realised one is the same cost of the episode's real states.
    """
    runs = [s for s in summaries if s.get("pilco_cost_history")]
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({s["env"] for s in runs})
    fig, axes = plt.subplots(1, len(envs), figsize=(5.0 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for i, s in enumerate(sorted((r for r in runs if r["env"] == env), key=lambda r: r["seed"])):
            hist = s["pilco_cost_history"]
            steps = [h["timesteps"] for h in hist]
            colour = f"C{i}"
            ax.plot(steps, [h["predicted_cost"] for h in hist], "o--", color=colour, mfc="none",
                    label=f"seed {s['seed']}: predicted")
            ax.plot(steps, [h["realised_cost"] for h in hist], "o-", color=colour,
                    label=f"seed {s['seed']}: realised")
        ax.set_title(f"PILCO on {env}", fontsize=10)
        ax.set_xlabel("env steps at the end of the episode")
        ax.set_ylabel("saturating cost, sum over the horizon")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = folder / "pilco_costs.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def normalised_final_scores(
    summaries: Sequence[Mapping[str, Any]], references: Mapping[str, Mapping[str, Any]]
) -> tuple[dict[str, np.ndarray], list[str]]:
    """Final scores ``{algo: (runs, tasks)}`` over the envs of the sweep that have references, for the
    learning algos that ran all of them, with the seeds all of those share; and those envs.

    Agents that do not learn (the oracles and the random agent: budget 0) are left out; they define
    the score.
    """
    grouped = group(summaries)
    learning = {a for (a, _), runs in grouped.items() if any(r["total_timesteps"] > 0 for r in runs)}
    envs = sorted({e for (_, e) in grouped if e in references})
    algos = sorted(a for a in learning if all((a, e) in grouped for e in envs))
    if not algos or not envs:
        return {}, []
    seeds = set.intersection(*[{r["seed"] for r in grouped[(a, e)]} for a in algos for e in envs])
    order = sorted(seeds)
    scores = {}
    for algo in algos:
        table = np.empty((len(order), len(envs)))
        for j, env in enumerate(envs):
            by_seed = {r["seed"]: r["final_return_mean"] for r in grouped[(algo, env)]}
            for i, seed in enumerate(order):
                table[i, j] = normalised_score(by_seed[seed], references[env])
        scores[algo] = table
    return scores, envs


def score_statistics(summaries: Sequence[Mapping[str, Any]], references: Mapping[str, Mapping[str, Any]],
                     folder: Path | None = None, reps: int = 2000,
                     seed: int = 0) -> tuple[str, dict[str, Any]]:
    """IQM, mean, median and optimality gap of the normalised final scores, with 95 % intervals.

    Args:
        summaries: the sweep's runs.
        references: ``{env: {"random", "oracle", ...}}`` (``normalisation.json``).
        folder: where to write ``aggregate.png`` (None: no figure).
        reps: bootstrap resamples.
        seed: the bootstraps' seed.

    Returns:
        ``(markdown, data)``: empty when there is nothing to compare (no references, or fewer
        than 2 shared seeds), or when rliable is not installed (``pip install -e ".[compare]"``;
        the Markdown then says so).
    """
    scores, envs = normalised_final_scores(summaries, references)
    if not scores or next(iter(scores.values())).shape[0] < 2:
        return "", {}
    try:
        from mbrl_agents.comparison import stats
        results = stats.aggregate(scores, reps=reps, seed=seed)
    except ImportError:
        return '\nScore statistics need the `compare` extra: `pip install -e ".[compare]"`.\n', {}
    runs = next(iter(scores.values())).shape[0]
    grouped = group(summaries)
    left_out = sorted({a for (a, _), rs in grouped.items() if any(r["total_timesteps"] > 0 for r in rs)}
                      - set(scores))
    lines = [f"\nNormalised final score over {runs} seeds x {len(envs)} env(s) "
             f"({', '.join(f'`{e}`' for e in envs)}), stratified bootstrap 95 % intervals "
             f"({reps} resamples):\n",
             "| algo | IQM | mean | median | optimality gap |", "|---|---|---|---|---|"]
    data: dict[str, Any] = {"envs": envs, "runs": runs, "reps": reps, "seed": seed, "algos": {}}
    for algo, res in results.items():
        cells = []
        data["algos"][algo] = {}
        for metric in ("iqm", "mean", "median", "optimality_gap"):
            iv = getattr(res, metric)
            cells.append(f"{iv.point:.2f} [{iv.low:.2f}, {iv.high:.2f}]")
            data["algos"][algo][metric] = {"point": iv.point, "low": iv.low, "high": iv.high}
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
    if left_out:
        lines.append(f"\nNot in these statistics (they did not run every env above): {', '.join(left_out)}.")
        data["left_out"] = left_out
    if folder is not None:
        stats.plot_aggregate(results, folder / "aggregate.png")
        lines.append("\n![aggregate metrics of the normalised scores](aggregate.png)")
    return "\n".join(lines) + "\n", data


__all__ = ["env_figures", "normalised_final_scores", "pilco_cost_figure", "score_statistics"]
