"""Reliable statistics for comparing RL agents, built on rliable (Agarwal et al., "Deep Reinforcement
Learning at the Edge of the Statistical Precipice", NeurIPS 2021).

Notation: the scores of one algorithm are normalised returns ``(N, M)`` (``N`` runs, i.e. seeds,
``M`` tasks) or ``(N, M, C)`` at ``C`` checkpoints of a learning curve; ``K`` thresholds ``tau`` of
a performance profile. Algorithms of one comparison share ``M`` (and ``C``) but may differ in ``N``.
Normalisation (:func:`normalise`) is per task: ``(R - R_random) / (R_oracle - R_random)``, so 0 is
the random policy and 1 the oracle.

Metrics (``rliable.metrics``):

- IQM: ``scipy.stats.trim_mean(scores, 0.25)`` over all ``N * M`` scores pooled. It drops the
  ``floor(0.25 * N * M)`` lowest and as many highest scores and takes the plain mean of the rest;
  there are no fractional weights: with ``N * M = 10`` it is the mean of the middle 6 scores, not
  of the middle 5 with half weights on the two at the edges.
- mean and median: of the per-task means over runs.
- optimality gap: ``1 - mean(min(scores, 1))`` over all scores (``gamma = 1``, the oracle).
- probability of improvement ``P(X > Y)``: per task the Mann-Whitney ``U`` of ``X`` against ``Y``
  over ``N_x * N_y`` (each pair of runs: 1 if ``x > y``, 1/2 if tied), then the mean over tasks.
  Counted here in one broadcast (:func:`_mann_whitney_probability`), the same number as
  ``rliable.metrics.probability_of_improvement`` at a hundredth of its cost.
- performance profile: the fraction of all ``N * M`` scores above each ``tau`` (score distribution;
  or of the ``M`` task means, with ``use_score_distribution=False``).

Confidence intervals are percentile intervals of a stratified bootstrap: every resample draws ``N``
runs with replacement within each task separately, so every task keeps its own column and a task
never borrows another task's scores (for curves, independently at each checkpoint, as rliable does).
The probability of improvement resamples ``X`` and ``Y`` independently.

Seeding: rliable's bootstraps draw their indices from numpy's *global* generator
(``np.random.choice`` in ``StratifiedBootstrap.update_indices``) and ignore the ``random_state``
they hand to arch. So every bootstrap here runs with the global generator seeded with ``seed`` and
puts the caller's global state back afterwards (:func:`_seeded_global_rng`): results depend on
``seed`` only and the caller's own ``np.random`` stream is untouched. Each algorithm is bootstrapped
from the same seed, so its interval does not depend on which other algorithms share the dict. A
lock serialises this module's bootstraps across threads; other code drawing from ``np.random`` in
another thread at the same moment would still interleave with them.

rliable, arch and seaborn are imported on first use (the ``compare`` extra:
``pip install -e .[compare]``), so importing this module costs nothing; figures are drawn on bare
``matplotlib.figure.Figure`` objects, never through pyplot, so no display or backend is needed.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "METRICS", "AggregateResult", "Curve", "Estimate", "Interval", "Profile", "aggregate",
    "bootstrap_interval", "normalise", "pairwise_probability_of_improvement", "performance_profile",
    "plot_aggregate", "plot_performance_profile", "plot_probability_of_improvement",
    "plot_sample_efficiency_curve", "probability_of_improvement", "sample_efficiency_curve",
]

FloatArray = NDArray[np.float64]

#: The metrics of :class:`AggregateResult`, in the order of its fields and of :func:`plot_aggregate`.
METRICS: tuple[str, ...] = ("iqm", "mean", "median", "optimality_gap")
#: Titles of the metrics in figures.
METRIC_TITLES: dict[str, str] = {"iqm": "IQM", "mean": "Mean", "median": "Median",
                                 "optimality_gap": "Optimality gap"}

_GLOBAL_RNG_LOCK = threading.Lock()


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap confidence interval."""

    point: float
    """The statistic on the scores as given (not resampled)."""
    low: float
    """Lower end of the confidence interval."""
    high: float
    """Upper end of the confidence interval."""

    @property
    def width(self) -> float:
        """``high - low``."""
        return self.high - self.low


@dataclass(frozen=True)
class AggregateResult:
    """The aggregate metrics of one algorithm over all its runs and tasks (see the module header)."""

    iqm: Interval
    """Interquartile mean (25 % trimmed mean) of all scores."""
    mean: Interval
    """Mean over tasks of the per-task mean scores."""
    median: Interval
    """Median over tasks of the per-task mean scores."""
    optimality_gap: Interval
    """``1 - mean(min(score, 1))``: how far the runs fall short of the oracle; lower is better."""


class Estimate(NamedTuple):
    """A vector statistic with its bootstrap confidence band (:func:`bootstrap_interval`)."""

    point: FloatArray
    """``(K,)`` the statistic on the scores as given."""
    low: FloatArray
    """``(K,)`` lower ends of the confidence intervals."""
    high: FloatArray
    """``(K,)`` upper ends of the confidence intervals."""


class Profile(NamedTuple):
    """A performance profile with its pointwise confidence band (:func:`performance_profile`)."""

    fraction: FloatArray
    """``(K,)`` fraction of scores above each threshold ``tau``."""
    low: FloatArray
    """``(K,)`` lower ends of the confidence intervals."""
    high: FloatArray
    """``(K,)`` upper ends of the confidence intervals."""


class Curve(NamedTuple):
    """IQM over training with its pointwise confidence band (:func:`sample_efficiency_curve`)."""

    iqm: FloatArray
    """``(C,)`` IQM of the scores at each checkpoint."""
    low: FloatArray
    """``(C,)`` lower ends of the confidence intervals."""
    high: FloatArray
    """``(C,)`` upper ends of the confidence intervals."""


# ----------------------------------------------------------------------------------------------------
# Normalisation
# ----------------------------------------------------------------------------------------------------


def normalise(returns: ArrayLike, random: ArrayLike, oracle: ArrayLike) -> FloatArray:
    """Normalised scores ``(R - R_random) / (R_oracle - R_random)``, per task.

    Args:
        returns: ``(N, M)`` returns of ``N`` runs on ``M`` tasks, or ``(N, M, C)`` at ``C``
            checkpoints.
        random: the random policy's return, a scalar (every task) or ``(M,)``.
        oracle: the oracle's return, a scalar or ``(M,)``.

    Returns:
        Scores of the shape of ``returns``: 0 at the random policy's return, 1 at the oracle's.

    Raises:
        ValueError: if the shapes do not fit, a reference return is not finite, or the oracle's
            return equals the random policy's on some task.
    """
    r = np.asarray(returns, dtype=np.float64)
    if r.ndim not in (2, 3):
        raise ValueError(f"returns must be (runs, tasks) or (runs, tasks, checkpoints), got shape {r.shape}")
    refs = []
    for name, value in (("random", random), ("oracle", oracle)):
        v = np.asarray(value, dtype=np.float64)
        if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != r.shape[1]):
            raise ValueError(f"{name} must be a scalar or ({r.shape[1]},) (one per task), "
                             f"got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} returns must be finite, got {v}")
        # (M,) -> (M, 1, ...) so it lines up with axis 1 of returns.
        refs.append(v.reshape(v.shape + (1,) * (r.ndim - 2)) if v.ndim == 1 else v)
    low, high = refs
    span = high - low
    if np.any(span == 0):
        tasks = np.flatnonzero(np.broadcast_to(span, (r.shape[1],) + (1,) * (r.ndim - 2)) == 0)
        raise ValueError(f"oracle return equals random return on task(s) {tasks.tolist()}: cannot normalise")
    return (r - low) / span


# ----------------------------------------------------------------------------------------------------
# Bootstrap statistics
# ----------------------------------------------------------------------------------------------------


def bootstrap_interval(scores: ArrayLike, statistic: Callable[[FloatArray], ArrayLike], *,
                       reps: int = 2000, confidence: float = 0.95, seed: int = 0,
                       name: str = "scores") -> Estimate:
    """Any statistic of one algorithm's scores with a stratified-bootstrap confidence interval.

    The building block of :func:`aggregate` and :func:`sample_efficiency_curve`, exposed for
    statistics they do not cover (``rliable.library.get_interval_estimates``).

    Args:
        scores: ``(N, M)`` or ``(N, M, C)`` normalised scores, ``N >= 2``.
        statistic: maps scores of that shape (a resample) to a scalar or ``(K,)``.
        reps: bootstrap resamples (rliable's own default is 50,000; 2,000 keeps the Monte-Carlo
            error of a 95 % percentile bound well below the interval's width).
        confidence: coverage of the interval, in (0, 1).
        seed: seed of the resampling, ``0 <= seed < 2**32``.
        name: what to call the scores in error messages.

    Returns:
        The statistic and its interval, each ``(K,)`` (``(1,)`` for a scalar statistic).

    Raises:
        ValueError: naming ``name``, on scores that are not 2-D or 3-D, have fewer than 2 runs or no
            task, or hold NaN or infinite values; on bad ``reps``, ``confidence`` or ``seed``.
    """
    arr = _check_array(name, scores, ndims=(2, 3))
    _check_bootstrap_args(reps, confidence, seed)
    point, low, high = _interval_estimate(arr, statistic, reps=reps, confidence=confidence, seed=seed)
    return Estimate(point, low, high)


def aggregate(scores: Mapping[str, ArrayLike], *, reps: int = 2000, confidence: float = 0.95,
              seed: int = 0) -> dict[str, AggregateResult]:
    """IQM, mean, median and optimality gap of each algorithm, with stratified-bootstrap intervals.

    The four metrics of one algorithm come from the same resamples.

    Args:
        scores: algorithm -> ``(N, M)`` normalised scores (``N >= 2``; ``M`` equal for all).
        reps: bootstrap resamples (see :func:`bootstrap_interval`).
        confidence: coverage of the intervals, in (0, 1).
        seed: seed of the resampling, the same for every algorithm.

    Returns:
        algorithm -> its metrics, in the order of ``scores``.

    Raises:
        ValueError: naming the algorithm, on an empty dict, unequal task counts, NaN or infinite
            scores, fewer than 2 runs or a shape other than ``(N, M)``.
    """
    arrays = _check_scores(scores, ndim=2)
    _check_bootstrap_args(reps, confidence, seed)
    _, metrics = _rliable()

    def four_metrics(s: FloatArray) -> FloatArray:
        return np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s), metrics.aggregate_median(s),
                         metrics.aggregate_optimality_gap(s, gamma=1)])

    out = {}
    for algo, arr in arrays.items():
        point, low, high = _interval_estimate(arr, four_metrics, reps=reps, confidence=confidence, seed=seed)
        intervals = [Interval(float(p), float(lo), float(hi)) for p, lo, hi in zip(point, low, high)]
        out[algo] = AggregateResult(**dict(zip(METRICS, intervals)))
    return out


def performance_profile(scores: Mapping[str, ArrayLike], taus: ArrayLike, *, reps: int = 2000,
                        confidence: float = 0.95, seed: int = 0,
                        use_score_distribution: bool = True) -> dict[str, Profile]:
    """Performance profiles (``rliable.library.create_performance_profile``) with pointwise intervals.

    Args:
        scores: algorithm -> ``(N, M)`` normalised scores (``N >= 2``; ``M`` equal for all).
        taus: ``(K,)`` thresholds.
        reps: bootstrap resamples.
        confidence: coverage of the intervals, in (0, 1).
        seed: seed of the resampling, the same for every algorithm.
        use_score_distribution: True: the fraction of all runs' scores above ``tau`` (rliable's
            default, the smaller variance); False: the fraction of per-task mean scores above it.

    Returns:
        algorithm -> its profile, each array ``(K,)``.

    Raises:
        ValueError: as :func:`aggregate`, and on ``taus`` that are empty, not 1-D or not finite.
    """
    arrays = _check_scores(scores, ndim=2)
    _check_bootstrap_args(reps, confidence, seed)
    tau = np.asarray(taus, dtype=np.float64)
    if tau.ndim != 1 or tau.size == 0 or not np.all(np.isfinite(tau)):
        raise ValueError(f"taus must be a non-empty 1-D array of finite thresholds, got shape {tau.shape}")
    library, _ = _rliable()
    out = {}
    for algo, arr in arrays.items():
        with _seeded_global_rng(seed):
            points, cis = library.create_performance_profile(
                {algo: arr}, tau, use_score_distribution=use_score_distribution, reps=reps,
                confidence_interval_size=confidence)
        ci = np.asarray(cis[algo], dtype=np.float64).reshape(2, -1)
        out[algo] = Profile(np.asarray(points[algo], dtype=np.float64).reshape(-1), ci[0], ci[1])
    return out


def probability_of_improvement(x: ArrayLike, y: ArrayLike, *, reps: int = 2000, confidence: float = 0.95,
                               seed: int = 0, names: tuple[str, str] = ("x", "y")) -> Interval:
    """``P(X > Y)``: the probability that a run of X beats a run of Y on a random task, with its interval.

    Args:
        x: ``(N_x, M)`` normalised scores of algorithm X, ``N_x >= 2``.
        y: ``(N_y, M)`` normalised scores of algorithm Y, ``N_y >= 2``; the same tasks as ``x``.
        reps: bootstrap resamples (X and Y resampled independently, each stratified by task).
        confidence: coverage of the interval, in (0, 1).
        seed: seed of the resampling.
        names: what to call X and Y in error messages.

    Returns:
        ``P(X > Y)`` (ties count 1/2): 0.5 means neither is better.

    Raises:
        ValueError: naming the algorithm, on unequal task counts, NaN or infinite scores, fewer than
            2 runs or a shape other than ``(N, M)``; on equal ``names``.
    """
    if names[0] == names[1]:
        raise ValueError(f"names must differ, got {names}")
    arrays = _check_scores({names[0]: x, names[1]: y}, ndim=2)
    _check_bootstrap_args(reps, confidence, seed)
    return _probability_of_improvement(arrays[names[0]], arrays[names[1]], reps=reps,
                                       confidence=confidence, seed=seed)


def pairwise_probability_of_improvement(
        scores: Mapping[str, ArrayLike], pairs: Sequence[tuple[str, str]] | None = None, *,
        reps: int = 2000, confidence: float = 0.95, seed: int = 0) -> dict[tuple[str, str], Interval]:
    """:func:`probability_of_improvement` for pairs of algorithms of one dict.

    Args:
        scores: algorithm -> ``(N, M)`` normalised scores (``N >= 2``; ``M`` equal for all).
        pairs: ``(X, Y)`` pairs to compare; None: every pair ``(a, b)`` with ``a`` before ``b`` in
            ``scores``.
        reps: bootstrap resamples.
        confidence: coverage of the intervals, in (0, 1).
        seed: seed of the resampling, the same for every pair.

    Returns:
        ``(X, Y)`` -> ``P(X > Y)`` with its interval, in the order of ``pairs``.

    Raises:
        ValueError: as :func:`aggregate`, and on a pair naming an algorithm not in ``scores``.
    """
    arrays = _check_scores(scores, ndim=2)
    _check_bootstrap_args(reps, confidence, seed)
    names = list(arrays)
    if pairs is None:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    for pair in pairs:
        unknown = [a for a in pair if a not in arrays]
        if unknown:
            raise ValueError(f"pair {pair}: no scores for {unknown[0]!r} (have {names})")
    return {(a, b): _probability_of_improvement(arrays[a], arrays[b], reps=reps, confidence=confidence,
                                                seed=seed)
            for a, b in pairs}


def sample_efficiency_curve(scores_by_checkpoint: Mapping[str, ArrayLike], *, reps: int = 2000,
                            confidence: float = 0.95, seed: int = 0) -> dict[str, Curve]:
    """IQM at each checkpoint of training, with pointwise stratified-bootstrap intervals.

    Args:
        scores_by_checkpoint: algorithm -> ``(N, M, C)`` normalised scores at ``C`` checkpoints
            (``N >= 2``; ``M`` and ``C`` equal for all).
        reps: bootstrap resamples (each checkpoint resampled independently, as rliable does).
        confidence: coverage of the intervals, in (0, 1).
        seed: seed of the resampling, the same for every algorithm.

    Returns:
        algorithm -> its curve, each array ``(C,)``.

    Raises:
        ValueError: naming the algorithm, on an empty dict, unequal task or checkpoint counts, NaN or
            infinite scores, fewer than 2 runs or a shape other than ``(N, M, C)``.
    """
    arrays = _check_scores(scores_by_checkpoint, ndim=3)
    _check_bootstrap_args(reps, confidence, seed)
    _, metrics = _rliable()

    def iqm_per_checkpoint(s: FloatArray) -> FloatArray:
        return np.array([metrics.aggregate_iqm(s[..., c]) for c in range(s.shape[-1])])

    out = {}
    for algo, arr in arrays.items():
        point, low, high = _interval_estimate(arr, iqm_per_checkpoint, reps=reps, confidence=confidence,
                                              seed=seed)
        out[algo] = Curve(point, low, high)
    return out


# ----------------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------------


def plot_aggregate(results: Mapping[str, AggregateResult], path: str | Path, *,
                   metrics: Sequence[str] = METRICS, xlabel: str = "Normalised score",
                   dpi: int = 150) -> Path:
    """One panel per metric, one bar per algorithm spanning its interval, a tick at its point estimate.

    Args:
        results: algorithm -> metrics, from :func:`aggregate`.
        path: the PNG file to write (parent folders are created).
        dpi: resolution of the PNG.
        metrics: which fields of :class:`AggregateResult` to show, in order.
        xlabel: label under the panels.

    Returns:
        ``path``.

    Raises:
        ValueError: on empty ``results`` or ``metrics``, or an unknown metric.
    """
    if not results:
        raise ValueError("results is empty: nothing to plot")
    unknown = [m for m in metrics if m not in METRICS]
    if not metrics or unknown:
        raise ValueError(f"metrics must be a non-empty subset of {METRICS}, got {list(metrics)}")
    algos = list(results)
    colors = _colors(len(algos))
    fig = _figure((3.4 * len(metrics), 0.6 + 0.45 * len(algos)))
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    height = 0.6
    for ax, metric in zip(axes, metrics):
        for i, algo in enumerate(algos):
            iv: Interval = getattr(results[algo], metric)
            ax.barh(y=i, width=iv.high - iv.low, height=height, left=iv.low, color=colors[i], alpha=0.75)
            ax.vlines(x=iv.point, ymin=i - height / 2, ymax=i + height / 2, color="k", alpha=0.6)
        ax.set_yticks(range(len(algos)))
        ax.set_yticklabels(algos if ax is axes[0] else [])
        ax.tick_params(axis="y", length=0)
        ax.invert_yaxis()                                                   # first algorithm on top
        ax.set_title(METRIC_TITLES[metric])
        ax.set_xlabel(xlabel)
        ax.grid(True, axis="x", alpha=0.25)
        for side in ("top", "right", "left"):
            ax.spines[side].set_visible(False)
    return _save(fig, path, dpi)


def plot_performance_profile(profiles: Mapping[str, Profile], taus: ArrayLike, path: str | Path, *,
                             xlabel: str = r"Normalised score ($\tau$)",
                             ylabel: str = r"Fraction of runs with score $> \tau$", dpi: int = 150) -> Path:
    """Performance profiles with their confidence bands (``rliable.plot_utils``).

    Args:
        profiles: algorithm -> profile, from :func:`performance_profile`.
        taus: ``(K,)`` the thresholds the profiles were computed at.
        path: the PNG file to write (parent folders are created).
        dpi: resolution of the PNG.
        xlabel: x-axis label.
        ylabel: y-axis label.

    Returns:
        ``path``.

    Raises:
        ValueError: naming the algorithm, on empty ``profiles`` or a profile not of length ``K``.
    """
    tau = _check_bands("profiles", profiles, taus)
    plot_utils = _plot_utils()
    fig = _figure((7.0, 4.5))
    ax = fig.add_subplot()
    plot_utils.plot_performance_profiles(
        {a: p.fraction for a, p in profiles.items()}, tau,
        performance_profile_cis={a: (p.low, p.high) for a, p in profiles.items()},
        colors=dict(zip(profiles, _colors(len(profiles)))), ax=ax, xlabel=xlabel, ylabel=ylabel,
        legend=True, legendsize="large", labelsize="large", ticklabelsize="large")
    return _save(fig, path, dpi)


def plot_probability_of_improvement(probabilities: Mapping[tuple[str, str], Interval],
                                    path: str | Path, *, dpi: int = 150) -> Path:
    """One bar per pair ``(X, Y)`` spanning the interval of ``P(X > Y)`` (``rliable.plot_utils``).

    Args:
        probabilities: ``(X, Y)`` -> ``P(X > Y)``, from :func:`pairwise_probability_of_improvement`.
        path: the PNG file to write (parent folders are created).
        dpi: resolution of the PNG.

    Returns:
        ``path``.

    Raises:
        ValueError: on empty ``probabilities``.
    """
    if not probabilities:
        raise ValueError("probabilities is empty: nothing to plot")
    names = {a for pair in probabilities for a in pair}
    # rliable keys a pair by one string "X<sep>Y" and splits it again: pick a separator no name holds.
    sep = next(s for s in (",", ";", "|", " vs ", "\x1f") if not any(s in a for a in names))
    plot_utils = _plot_utils()
    fig = _figure((4.5, 0.8 + 0.45 * len(probabilities)))
    ax = fig.add_subplot()
    plot_utils.plot_probability_of_improvement(
        {f"{x}{sep}{y}": iv.point for (x, y), iv in probabilities.items()},
        {f"{x}{sep}{y}": (iv.low, iv.high) for (x, y), iv in probabilities.items()},
        pair_separator=sep, ax=ax, colors=_colors(len(probabilities)))
    return _save(fig, path, dpi)


def plot_sample_efficiency_curve(curves: Mapping[str, Curve], checkpoints: ArrayLike, path: str | Path, *,
                                 xlabel: str = "Environment steps",
                                 ylabel: str = "IQM normalised score", dpi: int = 150) -> Path:
    """IQM against training progress with confidence bands (``rliable.plot_utils``).

    Args:
        curves: algorithm -> curve, from :func:`sample_efficiency_curve`.
        checkpoints: ``(C,)`` x-axis values of the checkpoints (e.g. environment steps).
        path: the PNG file to write (parent folders are created).
        dpi: resolution of the PNG.
        xlabel: x-axis label.
        ylabel: y-axis label.

    Returns:
        ``path``.

    Raises:
        ValueError: naming the algorithm, on empty ``curves`` or a curve not of length ``C``.
    """
    frames = _check_bands("curves", curves, checkpoints)
    plot_utils = _plot_utils()
    fig = _figure((7.0, 4.5))
    ax = fig.add_subplot()
    plot_utils.plot_sample_efficiency_curve(
        frames, {a: c.iqm for a, c in curves.items()},
        {a: np.stack([c.low, c.high]) for a, c in curves.items()},
        colors=dict(zip(curves, _colors(len(curves)))), ax=ax, xlabel=xlabel, ylabel=ylabel, legend=True,
        legendsize="large", labelsize="large", ticklabelsize="large")
    return _save(fig, path, dpi)


# ----------------------------------------------------------------------------------------------------
# Internals
# ----------------------------------------------------------------------------------------------------


def _rliable() -> tuple[ModuleType, ModuleType]:
    """``rliable.library`` and ``rliable.metrics``, imported on first use (a few seconds: arch)."""
    try:
        from rliable import library, metrics
    except ImportError as err:
        raise ImportError("mbrl_agents.comparison.stats needs rliable: pip install -e .[compare]") from err
    return library, metrics


def _plot_utils() -> ModuleType:
    """``rliable.plot_utils`` (matplotlib and seaborn), imported on first use."""
    try:
        from rliable import plot_utils
    except ImportError as err:
        raise ImportError("mbrl_agents.comparison.stats needs rliable: pip install -e .[compare]") from err
    return plot_utils


@contextmanager
def _seeded_global_rng(seed: int) -> Iterator[None]:
    """Runs the block with numpy's global generator seeded with ``seed``, then restores its state.

    rliable's bootstraps call ``np.random.choice`` (see the module header); this makes them depend
    on ``seed`` alone and leaves the caller's ``np.random`` stream where it was.
    """
    with _GLOBAL_RNG_LOCK:
        state = np.random.get_state()
        np.random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(state)


def _interval_estimate(arr: FloatArray, statistic: Callable[[FloatArray], ArrayLike], *, reps: int,
                       confidence: float, seed: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """rliable's stratified bootstrap of ``statistic`` on one ``(N, M, ...)`` array, seeded.

    Returns:
        point, low, high, each ``(K,)``.
    """
    library, _ = _rliable()

    def func(s: FloatArray) -> FloatArray:
        return np.atleast_1d(np.asarray(statistic(s), dtype=np.float64))

    with _seeded_global_rng(seed):
        points, cis = library.get_interval_estimates({"scores": arr}, func, reps=reps,
                                                     confidence_interval_size=confidence)
    ci = np.asarray(cis["scores"], dtype=np.float64).reshape(2, -1)
    return np.asarray(points["scores"], dtype=np.float64).reshape(-1), ci[0], ci[1]


def _mann_whitney_probability(x: FloatArray, y: FloatArray) -> float:
    """``P(X > Y)`` of ``x (N_x, M)`` over ``y (N_y, M)``: rliable's ``metrics.probability_of_improvement``.

    The same number (per task the fraction of run pairs with ``x > y``, ties 1/2, then the mean over
    tasks; identical columns give 1/2 either way), counted in one broadcast instead of a
    ``scipy.stats.mannwhitneyu`` call per task, whose exact p-value (unused) costs milliseconds:
    about 100 times faster in the bootstrap. The tests check it against rliable's function.
    """
    xs, ys = x[:, None, :], y[None, :, :]                                   # pairs (N_x, N_y, M)
    return float(np.mean(np.mean(xs > ys, axis=(0, 1)) + 0.5 * np.mean(xs == ys, axis=(0, 1))))


def _probability_of_improvement(x: FloatArray, y: FloatArray, *, reps: int, confidence: float,
                                seed: int) -> Interval:
    """``P(X > Y)`` with rliable's independent stratified bootstrap of X and Y, seeded."""
    library, _ = _rliable()
    with _seeded_global_rng(seed):
        points, cis = library.get_interval_estimates({"x,y": [x, y]}, _mann_whitney_probability,
                                                     reps=reps, confidence_interval_size=confidence)
    low, high = np.asarray(cis["x,y"], dtype=np.float64).reshape(2)
    return Interval(float(points["x,y"]), float(low), float(high))


def _check_array(name: str, scores: ArrayLike, ndims: tuple[int, ...]) -> FloatArray:
    """One algorithm's scores as float64, checked for a bootstrap: shape, at least 2 runs, finite."""
    arr = np.asarray(scores, dtype=np.float64)
    if arr.ndim not in ndims:
        shapes = {2: "(runs, tasks)", 3: "(runs, tasks, checkpoints)"}
        expected = " or ".join(shapes[d] for d in ndims)
        raise ValueError(f"{name!r}: scores must be {expected}, got shape {arr.shape}")
    if arr.shape[0] < 2:
        raise ValueError(f"{name!r}: {arr.shape[0]} run(s); a bootstrap needs at least 2 runs")
    if arr.shape[1] < 1 or arr.size == 0:
        raise ValueError(f"{name!r}: scores of shape {arr.shape} hold no task (or no checkpoint)")
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        kind = "NaN" if np.isnan(arr[where]) else "infinite"
        raise ValueError(f"{name!r}: {int(bad.sum())} score(s) are NaN or infinite "
                         f"(first at index {where}: {kind})")
    return arr


def _check_scores(scores: Mapping[str, ArrayLike], ndim: int) -> dict[str, FloatArray]:
    """Every algorithm's scores checked (:func:`_check_array`), with equal task (and checkpoint) counts."""
    if not scores:
        raise ValueError("scores is empty: give at least one algorithm's scores")
    arrays: dict[str, FloatArray] = {}
    for algo, value in scores.items():
        arrays[algo] = arr = _check_array(algo, value, ndims=(ndim,))
        first, ref = next(iter(arrays.items()))
        if arr.shape[1] != ref.shape[1]:
            raise ValueError(f"{algo!r} has scores on {arr.shape[1]} task(s) but {first!r} on "
                             f"{ref.shape[1]}: every algorithm must be scored on the same tasks")
        if ndim == 3 and arr.shape[2] != ref.shape[2]:
            raise ValueError(f"{algo!r} has {arr.shape[2]} checkpoint(s) but {first!r} has {ref.shape[2]}")
    return arrays


def _check_bootstrap_args(reps: int, confidence: float, seed: int) -> None:
    """Raises ValueError on reps < 1, confidence outside (0, 1) or a seed numpy cannot take."""
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps!r}")
    if not (isinstance(confidence, (int, float, np.floating)) and 0.0 < float(confidence) < 1.0):
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32), got {seed!r}")


def _check_bands(what: str, bands: Mapping[str, Profile] | Mapping[str, Curve], x: ArrayLike) -> FloatArray:
    """The x values of a band plot, checked against every band's length."""
    if not bands:
        raise ValueError(f"{what} is empty: nothing to plot")
    xs = np.asarray(x, dtype=np.float64)
    if xs.ndim != 1:
        raise ValueError(f"x values of the {what} must be 1-D, got shape {xs.shape}")
    for algo, band in bands.items():
        if any(np.shape(v) != xs.shape for v in band):
            raise ValueError(f"{algo!r}: {what} band of length {np.shape(band[0])} does not match "
                             f"{xs.shape[0]} x values")
    return xs


def _colors(n: int) -> list[Any]:
    """``n`` colours of seaborn's colour-blind palette (rliable's default)."""
    import seaborn as sns

    return list(sns.color_palette("colorblind", n_colors=n))


def _figure(figsize: tuple[float, float]) -> Figure:
    """A bare matplotlib figure: no pyplot, so no backend or display and nothing left open."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def _save(fig: Figure, path: str | Path, dpi: int) -> Path:
    """Writes ``fig`` as PNG to ``path`` (creating its folder) and returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=dpi, bbox_inches="tight")
    return out
