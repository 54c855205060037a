"""A sweep's report beyond the table: one figure per env and reliable statistics of the scores.

- :func:`env_figures`: for each env, every algo's evaluation return against env steps (log axis;
  median and interquartile band over seeds) with the oracle and random references as lines.
- :func:`score_statistics`: the normalised final scores ``(R - R_random) / (R_oracle - R_random)``
  of every algo over seeds (runs) and the envs with references (tasks), aggregated with
  :mod:`~mbrl_agents.comparison.stats` (IQM, mean, median, optimality gap with stratified-bootstrap
  95 % intervals), the probability that each model-based algo improves on SAC, performance
  profiles and IQM sample-efficiency curves, as Markdown, figures and plain data. The algorithms
  compared are those that ran every env of the best-covered env set (:func:`scored_tasks`), on
  the seeds they all have (stratified bootstraps need equal run counts); the others are named.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from mbrl_agents.results import MODEL_FREE, group, normalised_score, plot_env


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


def scored_tasks(summaries: Sequence[Mapping[str, Any]], references: Mapping[str, Mapping[str, Any]],
                 among: Collection[str] | None = None) -> tuple[list[str], list[str]]:
    """The envs and the learning algos that the score statistics compare: ``(algos, envs)``.

    Stratified bootstraps need every algorithm on the same tasks. Among the env sets that some
    learning algo ran with at least 2 seeds (envs with references only), the one that covers the
    most ``(algo, env)`` pairs wins (ties: more algos, then more envs, then more seeds shared by
    all of them -- more runs per pair --, then the names); the algos are those that ran all of
    its envs. A sweep where one algo ran everything and others only part
    is therefore compared on the part the most of them share; the others are named as left out.

    Agents that do not learn (the oracles and the random agent: budget 0) are left out; they define
    the score.

    Args:
        summaries: the sweep's runs.
        references: the envs' score references.
        among: only the env sets of these algos are candidates (None: of every learning algo):
            the statistics of the algos a first comparison left out, on the envs they ran.
    """
    grouped = group(summaries)
    learning = sorted({a for (a, _), runs in grouped.items() if any(r["total_timesteps"] > 0 for r in runs)})
    # a bootstrap over runs needs at least 2 of them: a pair with one seed does not count
    ran = {a: frozenset(e for (b, e), rs in grouped.items() if b == a and e in references
                        and len({r["seed"] for r in rs}) >= 2) for a in learning}
    best: tuple[tuple[int, int, int, int, tuple[str, ...]], list[str], list[str]] | None = None
    for envs in {s for a, s in ran.items() if s and (among is None or a in among)}:
        algos = [a for a in learning if envs <= ran[a]]
        seeds = len(_shared_seeds(grouped, algos, sorted(envs)))
        key = (len(envs) * len(algos), len(algos), len(envs), seeds, tuple(sorted(envs)))
        if best is None or key > best[0]:
            best = (key, algos, sorted(envs))
    return ([], []) if best is None else (best[1], best[2])


def _shared_seeds(grouped: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]], algos: Sequence[str],
                  envs: Sequence[str]) -> list[int]:
    return sorted(set.intersection(*[{int(r["seed"]) for r in grouped[(a, e)]} for a in algos for e in envs]))


def normalised_final_scores(
    summaries: Sequence[Mapping[str, Any]], references: Mapping[str, Mapping[str, Any]],
    among: Collection[str] | None = None,
) -> tuple[dict[str, np.ndarray], list[str]]:
    """Final scores ``{algo: (runs, tasks)}`` over the envs of :func:`scored_tasks` (with
    ``among``), for its algos, with the seeds all of those share; and those envs."""
    algos, envs = scored_tasks(summaries, references, among)
    if not algos:
        return {}, []
    grouped = group(summaries)
    order = _shared_seeds(grouped, algos, envs)
    scores = {}
    for algo in algos:
        table = np.empty((len(order), len(envs)))
        for j, env in enumerate(envs):
            by_seed = {r["seed"]: r["final_return_mean"] for r in grouped[(algo, env)]}
            for i, seed in enumerate(order):
                table[i, j] = normalised_score(by_seed[seed], references[env])
        scores[algo] = table
    return scores, envs


def checkpoint_scores(summaries: Sequence[Mapping[str, Any]], references: Mapping[str, Mapping[str, Any]],
                      algo: str, envs: Sequence[str], seeds: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """One algo's normalised scores during training, for an IQM sample-efficiency curve.

    The checkpoints are the 1-2-5 steps of each decade between the step by which every run has
    evaluated and the last step all have reached, plus those two ends. A run's score at a
    checkpoint is that of its last evaluation at or before it (the policy it had then).

    Returns:
        ``(steps (C,), scores (runs, tasks, C))``, ``C = 0`` when the runs share no interval.
    """
    grouped = group(summaries)
    runs = [[next(r for r in grouped[(algo, e)] if r["seed"] == seed) for e in envs] for seed in seeds]
    evals = [[sorted((int(v["timesteps"]), float(v["return_mean"])) for v in r["eval"] if v["timesteps"] > 0)
              for r in row] for row in runs]
    flat = [ev for row in evals for ev in row]
    if not flat or any(not ev for ev in flat):
        return np.zeros(0, dtype=np.int64), np.zeros((len(seeds), len(envs), 0))
    first, last = max(ev[0][0] for ev in flat), min(ev[-1][0] for ev in flat)
    if first > last:
        return np.zeros(0, dtype=np.int64), np.zeros((len(seeds), len(envs), 0))
    steps = {m * 10**k for k in range(10) for m in (1, 2, 5)}
    grid = sorted({first, last} | {s for s in steps if first < s < last})
    out = np.empty((len(seeds), len(envs), len(grid)))
    for i, row in enumerate(evals):
        for j, ev in enumerate(row):
            for c, step in enumerate(grid):
                ret = [r for t, r in ev if t <= step][-1]
                out[i, j, c] = normalised_score(ret, references[envs[j]])
    return np.asarray(grid, dtype=np.int64), out


def plot_sample_efficiency(curves: Mapping[str, tuple[np.ndarray, Any]], path: Path) -> Path:
    """IQM normalised score against env steps (log axis) with its 95 % band, one line per algo; each
    algo on its own checkpoints (budgets differ by orders of magnitude between agents), which
    :func:`~mbrl_agents.comparison.stats.plot_sample_efficiency_curve` (one shared axis) cannot draw."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.2))
    ax = fig.add_subplot()
    for algo, (steps, curve) in curves.items():
        line, = ax.plot(steps, curve.iqm, "--" if algo in MODEL_FREE else "-", marker="o", ms=3, label=algo)
        ax.fill_between(steps, curve.low, curve.high, alpha=0.2, color=line.get_color())
    ax.axhline(1.0, color="black", lw=1, label="oracle")
    ax.axhline(0.0, color="gray", lw=1, ls=":", label="random")
    ax.set_xscale("log")
    ax.set_xlabel("env steps (log)")
    ax.set_ylabel("IQM normalised score, 95 % band")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _cell(iv: Any) -> str:
    """An :class:`~mbrl_agents.comparison.stats.Interval` as a table cell, ``point [low, high]``."""
    return f"{iv.point:.2f} [{iv.low:.2f}, {iv.high:.2f}]"


def _score_tables(summaries: Sequence[Mapping[str, Any]], scores: Mapping[str, np.ndarray],
                  envs: Sequence[str], results: Mapping[str, Any], reps: int,
                  seed: int) -> tuple[list[str], dict[str, Any], Any]:
    """The aggregate table and the probability of improvement over SAC, as Markdown lines and data."""
    from mbrl_agents.comparison import stats

    runs = next(iter(scores.values())).shape[0]
    lines = [f"\nNormalised final score over {runs} seeds x {len(envs)} env(s) "
             f"({', '.join(f'`{e}`' for e in envs)}), stratified bootstrap 95 % intervals "
             f"({reps} resamples):\n",
             "| algo | IQM | mean | median | optimality gap |", "|---|---|---|---|---|"]
    data: dict[str, Any] = {"envs": list(envs), "runs": runs,
                            "seeds": _shared_seeds(group(summaries), list(scores), envs), "reps": reps,
                            "seed": seed, "algos": {}}
    for algo, res in results.items():
        cells = []
        data["algos"][algo] = {}
        for metric in ("iqm", "mean", "median", "optimality_gap"):
            iv = getattr(res, metric)
            cells.append(_cell(iv))
            data["algos"][algo][metric] = asdict(iv)
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
    pairs = [(a, "sac") for a in scores if a not in MODEL_FREE] if "sac" in scores else []
    improvement = (stats.pairwise_probability_of_improvement(dict(scores), pairs, reps=reps, seed=seed)
                   if pairs else {})
    if improvement:
        lines += ["\nProbability of improvement over SAC, `P(X > sac)`: that a run of X scores above a run "
                  "of SAC on an env drawn from these (0.5: neither is better; 95 % intervals):\n",
                  "| X | P(X > sac) |", "|---|---|"]
        lines += [f"| {x} | {_cell(iv)} |" for (x, _), iv in improvement.items()]
        data["probability_of_improvement_over_sac"] = {x: asdict(iv) for (x, _), iv in improvement.items()}
    return lines, data, improvement


def score_statistics(summaries: Sequence[Mapping[str, Any]], references: Mapping[str, Mapping[str, Any]],
                     folder: Path | None = None, reps: int = 2000,
                     seed: int = 0) -> tuple[str, dict[str, Any]]:
    """IQM, mean, median and optimality gap of the normalised final scores, with 95 % intervals;
    the probability that each model-based algo improves on SAC; performance profiles; and IQM
    sample-efficiency curves.

    Args:
        summaries: the sweep's runs.
        references: ``{env: {"random", "oracle", ...}}`` (``normalisation.json``).
        folder: where to write ``aggregate.png``, ``performance_profile.png``,
            ``probability_of_improvement.png`` and ``sample_efficiency.png`` (None: no figures).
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
    grouped = group(summaries)
    seeds = _shared_seeds(grouped, list(scores), envs)
    left_out = sorted({a for (a, _), rs in grouped.items() if any(r["total_timesteps"] > 0 for r in rs)}
                      - set(scores))
    lines, data, improvement = _score_tables(summaries, scores, envs, results, reps, seed)
    also: list[str] = []
    if left_out:
        lines.append("\nNot in these statistics (they did not run all of these envs): "
                     f"{', '.join(left_out)}.")
        data["left_out"] = left_out
        # the algos left out, compared on the env set they ran (with every algo that ran it too)
        others, other_envs = normalised_final_scores(summaries, references, among=left_out)
        if others and set(others) & set(left_out) and next(iter(others.values())).shape[0] >= 2:
            more, more_data, _ = _score_tables(summaries, others, other_envs,
                                               stats.aggregate(others, reps=reps, seed=seed), reps, seed)
            also = [f"\nThe same statistics on the envs that {', '.join(a for a in left_out if a in others)} "
                    "ran (the figures above are the first comparison's):", *more]
            data["also"] = more_data
    curves: dict[str, tuple[np.ndarray, Any]] = {}
    for algo in scores:
        steps, per_checkpoint = checkpoint_scores(summaries, references, algo, envs, seeds)
        if len(steps) >= 2:
            curves[algo] = (steps, stats.sample_efficiency_curve({algo: per_checkpoint}, reps=reps,
                                                                 seed=seed)[algo])
    data["sample_efficiency"] = {a: {"steps": s.tolist(), "iqm": c.iqm.tolist(), "low": c.low.tolist(),
                                     "high": c.high.tolist()} for a, (s, c) in curves.items()}
    if folder is not None:
        stats.plot_aggregate(results, folder / "aggregate.png")
        lines.append("\n![aggregate metrics of the normalised scores](aggregate.png)")
        every = np.concatenate([s.ravel() for s in scores.values()])
        taus = np.linspace(min(0.0, float(every.min())), max(1.0, float(every.max())), 81)
        stats.plot_performance_profile(stats.performance_profile(scores, taus, reps=reps, seed=seed), taus,
                                       folder / "performance_profile.png")
        lines.append("\n![performance profiles of the normalised final scores](performance_profile.png)")
        if improvement:
            stats.plot_probability_of_improvement(improvement, folder / "probability_of_improvement.png")
            lines.append("\n![probability of improvement over SAC](probability_of_improvement.png)")
        if curves:
            plot_sample_efficiency(curves, folder / "sample_efficiency.png")
            lines.append("\n![IQM normalised score against env steps](sample_efficiency.png)")
    return "\n".join(lines + also) + "\n", data


__all__ = ["checkpoint_scores", "env_figures", "normalised_final_scores", "pilco_cost_figure",
           "plot_sample_efficiency", "score_statistics", "scored_tasks"]
