"""Reliable statistics (:mod:`mbrl_agents.comparison.stats`): every metric against a hand computation,
what the stratified bootstrap's intervals must do, seeding, bad input and the figures."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rliable")

from mbrl_agents.comparison import (  # noqa: E402  (after the skip: rliable is an optional extra)
    aggregate,
    bootstrap_interval,
    normalise,
    pairwise_probability_of_improvement,
    performance_profile,
    plot_aggregate,
    plot_performance_profile,
    plot_probability_of_improvement,
    plot_sample_efficiency_curve,
    probability_of_improvement,
    sample_efficiency_curve,
)

#: Bootstrap resamples for tests that need a real interval (the point estimates do not depend on it).
REPS = 200


def scores(seed: int, runs: int, tasks: int, *extra: int) -> np.ndarray:
    """Normally distributed normalised scores ``(runs, tasks, *extra)`` around 0.5."""
    return np.random.default_rng(seed).normal(0.5, 0.25, size=(runs, tasks, *extra))


def brute_force_probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """Mean over tasks of the fraction of run pairs with x > y, ties counting 1/2."""
    per_task = [np.mean((xi[:, None] > yi[None, :]) + 0.5 * (xi[:, None] == yi[None, :]))
                for xi, yi in zip(x.T, y.T)]
    return float(np.mean(per_task))


def test_importing_the_package_loads_neither_rliable_nor_matplotlib() -> None:
    code = ("import sys, mbrl_agents; assert 'mbrl_agents.comparison' not in sys.modules; "
            "import mbrl_agents.comparison; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rliable', 'arch', 'matplotlib', 'seaborn', 'pandas')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert out.stdout.strip() == "[]"


# ----------------------------------------------------------------------------------------------------
# Normalisation
# ----------------------------------------------------------------------------------------------------


def test_normalise_maps_random_to_zero_and_oracle_to_one_per_task() -> None:
    returns = np.array([[-100.0, 0.0], [50.0, 10.0], [100.0, 20.0]])
    out = normalise(returns, random=[-100.0, 0.0], oracle=[100.0, 20.0])
    np.testing.assert_allclose(out, [[0.0, 0.0], [0.75, 0.5], [1.0, 1.0]])
    # Curves: the per-task references line up with axis 1, whatever the checkpoint count.
    curves = np.stack([returns, 2 * returns], axis=-1)                      # (3, 2, 2)
    out3 = normalise(curves, random=[-100.0, 0.0], oracle=[100.0, 20.0])
    np.testing.assert_allclose(out3[..., 0], out)
    np.testing.assert_allclose(out3[1, :, 1], [(100 + 100) / 200, 20 / 20])
    np.testing.assert_allclose(normalise(returns, random=0.0, oracle=100.0), returns / 100.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(random=[0.0, 1.0], oracle=[1.0, 1.0]), r"task\(s\) \[1\]"),
    (dict(random=[0.0, 1.0, 2.0], oracle=1.0), "one per task"),
    (dict(random=np.nan, oracle=1.0), "finite"),
])
def test_normalise_rejects_bad_references(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        normalise(np.ones((3, 2)), **kwargs)


# ----------------------------------------------------------------------------------------------------
# Metrics against hand computations
# ----------------------------------------------------------------------------------------------------


def test_iqm_of_8_runs_is_the_mean_of_the_middle_four() -> None:
    x = np.array([9.0, -3.0, 0.5, 2.0, 7.0, 1.0, 100.0, 4.0])[:, None]     # sorted: -3 .5 | 1 2 4 7 | 9 100
    assert aggregate({"a": x}, reps=10)["a"].iqm.point == pytest.approx((1 + 2 + 4 + 7) / 4)


def test_iqm_with_a_fractional_quarter_trims_whole_scores_as_scipy_trim_mean() -> None:
    # 10 scores: 0.25 * 10 = 2.5. rliable (scipy.stats.trim_mean) drops floor(2.5) = 2 from each end
    # and averages the middle 6 with equal weights; it does NOT give the 3rd and 8th half weights.
    v = np.array([0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 1000.0])
    trimmed = (2 + 4 + 8 + 16 + 32 + 64) / 6                                  # 21
    fractional = (0.5 * 2 + 4 + 8 + 16 + 32 + 0.5 * 64) / 5                   # 18.6, not what rliable does
    shuffled = np.random.default_rng(0).permutation(v)
    assert aggregate({"a": shuffled[:, None]}, reps=10)["a"].iqm.point == pytest.approx(trimmed)
    assert trimmed != pytest.approx(fractional)
    # The IQM pools runs and tasks: the same 10 scores as 5 runs x 2 tasks give the same IQM.
    assert aggregate({"a": shuffled.reshape(5, 2)}, reps=10)["a"].iqm.point == pytest.approx(trimmed)


def test_mean_median_and_optimality_gap_by_hand() -> None:
    s = np.array([[0.2, 1.5, 0.4],
                  [0.6, 0.9, -0.2]])                                          # task means 0.4, 1.2, 0.1
    r = aggregate({"a": s}, reps=10)["a"]
    assert r.mean.point == pytest.approx((0.4 + 1.2 + 0.1) / 3)
    assert r.median.point == pytest.approx(0.4)
    # min(s, 1) = 0.2 1 0.4 0.6 0.9 -0.2: scores above the oracle do not make up for the others.
    assert r.optimality_gap.point == pytest.approx(1 - (0.2 + 1 + 0.4 + 0.6 + 0.9 - 0.2) / 6)


def test_probability_of_improvement_by_hand_ties_count_half() -> None:
    x = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    y = np.array([[2.0, 0.0], [0.0, 1.0]])
    # task 0: x>y in 4 of 6 pairs, one tie (2, 2): 4.5 / 6; task 1: (1, 0) wins, three ties: 2.5 / 6.
    expected = (4.5 / 6 + 2.5 / 6) / 2
    p = probability_of_improvement(x, y, reps=REPS)
    assert p.point == pytest.approx(expected)
    assert p.low <= p.point <= p.high
    assert probability_of_improvement(y, x, reps=10).point == pytest.approx(1 - expected)
    # Random scores with unequal run counts against the brute-force count.
    a, b = scores(1, 7, 3), np.round(scores(2, 5, 3), 1)
    assert probability_of_improvement(a, b, reps=10).point == pytest.approx(
        brute_force_probability_of_improvement(a, b))
    assert probability_of_improvement(a, a, reps=10).point == 0.5


def test_probability_of_improvement_equals_rliables_mann_whitney_metric() -> None:
    from rliable import metrics

    from mbrl_agents.comparison.stats import _mann_whitney_probability

    rng = np.random.default_rng(0)
    for nx, ny, m in [(5, 5, 1), (7, 3, 4), (2, 9, 2)]:
        x, y = np.round(rng.random((nx, m)), 1), np.round(rng.random((ny, m)), 1)   # with ties
        assert _mann_whitney_probability(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
        assert _mann_whitney_probability(x[:, :1], x[:, :1]) == 0.5


def test_pairwise_probability_of_improvement_takes_every_pair_in_order() -> None:
    d = {"a": scores(1, 4, 2), "b": scores(2, 4, 2), "c": scores(3, 4, 2)}
    pairs = pairwise_probability_of_improvement(d, reps=10)
    assert list(pairs) == [("a", "b"), ("a", "c"), ("b", "c")]
    assert pairs[("a", "c")] == probability_of_improvement(d["a"], d["c"], reps=10)
    assert list(pairwise_probability_of_improvement(d, [("c", "a")], reps=10)) == [("c", "a")]
    with pytest.raises(ValueError, match="'z'"):
        pairwise_probability_of_improvement(d, [("a", "z")], reps=10)


def test_performance_profile_is_the_fraction_of_scores_above_each_tau() -> None:
    s, taus = scores(0, 6, 3), np.linspace(0.0, 1.0, 11)
    prof = performance_profile({"a": s}, taus, reps=REPS)["a"]
    np.testing.assert_allclose(prof.fraction, [np.mean(s > t) for t in taus])
    assert prof.low.shape == prof.high.shape == (11,)
    assert np.all((0 <= prof.low) & (prof.low <= prof.fraction + 1e-12) & (prof.fraction <= prof.high + 1e-12)
                  & (prof.high <= 1))
    by_task = performance_profile({"a": s}, taus, reps=10, use_score_distribution=False)["a"]
    np.testing.assert_allclose(by_task.fraction, [np.mean(s.mean(axis=0) > t) for t in taus])


def test_sample_efficiency_curve_is_the_iqm_at_each_checkpoint() -> None:
    s = scores(0, 8, 2, 4) + np.arange(4)                                     # (8, 2, 4), rising
    curve = sample_efficiency_curve({"a": s}, reps=100)["a"]
    by_hand = [np.sort(s[..., c].ravel())[4:12].mean() for c in range(4)]     # 16 scores: middle 8
    np.testing.assert_allclose(curve.iqm, by_hand)
    assert curve.low.shape == curve.high.shape == (4,)
    assert np.all(curve.low <= curve.iqm) and np.all(curve.iqm <= curve.high)


# ----------------------------------------------------------------------------------------------------
# The stratified bootstrap
# ----------------------------------------------------------------------------------------------------


def test_intervals_contain_the_point_estimate() -> None:
    r = aggregate({"a": scores(0, 10, 3)}, reps=REPS)["a"]
    for iv in (r.iqm, r.mean, r.median, r.optimality_gap):
        assert iv.low <= iv.point <= iv.high
        assert iv.width > 0


def test_intervals_shrink_with_more_runs() -> None:
    few = aggregate({"a": scores(0, 8, 2)}, reps=150)["a"]
    many = aggregate({"a": scores(0, 128, 2)}, reps=150)["a"]
    # sqrt(128 / 8) = 4 times narrower in expectation; ask for half of it.
    for metric in ("iqm", "mean", "optimality_gap"):
        assert getattr(many, metric).width < getattr(few, metric).width / 2, metric


def test_a_lower_confidence_gives_a_narrower_interval() -> None:
    s = {"a": scores(0, 10, 2)}
    wide, narrow = aggregate(s, reps=REPS)["a"].mean, aggregate(s, reps=REPS, confidence=0.5)["a"].mean
    assert narrow.low > wide.low and narrow.high < wide.high


def test_resamples_are_stratified_each_task_keeps_its_own_column() -> None:
    s = np.stack([np.full(6, 0.3), np.linspace(0.0, 1.0, 6)], axis=1)      # task 0 constant
    seen: list[np.ndarray] = []

    def record(resample: np.ndarray) -> float:
        seen.append(resample.copy())
        return float(resample[:, 0].mean())

    est = bootstrap_interval(s, record, reps=100)
    # Task 0 alone: every resample draws from its own constant column, so its interval is a point.
    assert est.low[0] == est.high[0] == pytest.approx(0.3)
    assert len(seen) > 100
    for resample in seen:
        assert resample.shape == s.shape
        for task in range(2):
            assert set(resample[:, task]) <= set(s[:, task])
    # Task 1 varies, so its interval does not collapse.
    task1 = bootstrap_interval(s, lambda r: r[:, 1].mean(), reps=100)
    assert task1.high[0] - task1.low[0] > 0.1


# ----------------------------------------------------------------------------------------------------
# Seeding
# ----------------------------------------------------------------------------------------------------


def test_the_seed_makes_results_reproducible_and_leaves_numpys_global_rng_alone() -> None:
    s = {"a": scores(0, 6, 2), "b": scores(1, 5, 2)}
    np.random.seed(123)
    expected_next = np.random.random()
    np.random.seed(123)
    first = aggregate(s, reps=50, seed=7)
    assert np.random.random() == expected_next                                # caller's stream untouched
    np.random.seed(999)                                                       # global seed is irrelevant
    assert aggregate(s, reps=50, seed=7) == first
    assert aggregate(s, reps=50, seed=8) != first
    # An algorithm's interval does not depend on which others share the dict.
    assert aggregate({"b": s["b"]}, reps=50, seed=7)["b"] == first["b"]


@pytest.mark.parametrize("run", [
    lambda seed: performance_profile({"a": scores(0, 5, 2)}, [0.2, 0.5, 0.8], reps=20, seed=seed)["a"],
    lambda seed: probability_of_improvement(scores(0, 5, 2), scores(1, 5, 2), reps=20, seed=seed),
    lambda seed: sample_efficiency_curve({"a": scores(0, 5, 2, 3)}, reps=20, seed=seed)["a"],
    lambda seed: bootstrap_interval(scores(0, 5, 2), np.mean, reps=20, seed=seed),
], ids=["profile", "improvement", "curve", "bootstrap"])
def test_every_bootstrap_is_reproducible_from_its_seed(run: Callable[[int], Any]) -> None:
    def flat(result: Any) -> np.ndarray:
        if hasattr(result, "point") and np.isscalar(result.point):
            return np.array([result.point, result.low, result.high])
        return np.concatenate([np.ravel(part) for part in result])

    np.random.seed(42)
    np.testing.assert_array_equal(flat(run(3)), flat(run(3)))
    assert not np.array_equal(flat(run(3)), flat(run(4)))
    assert np.random.random() == np.random.RandomState(42).random_sample()   # global stream untouched


# ----------------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------------

OK = scores(0, 4, 3)
WITH_NAN = OK.copy()
WITH_NAN[2, 1] = np.nan


@pytest.mark.parametrize("call, match", [
    pytest.param(lambda: aggregate({}), "empty", id="empty-aggregate"),
    pytest.param(lambda: performance_profile({}, [0.5]), "empty", id="empty-profile"),
    pytest.param(lambda: sample_efficiency_curve({}), "empty", id="empty-curve"),
    pytest.param(lambda: pairwise_probability_of_improvement({}), "empty", id="empty-pairs"),
    pytest.param(lambda: aggregate({"ppo": OK, "pets": scores(0, 4, 2)}),
                 "'pets' has scores on 2 task.*'ppo' on 3", id="tasks-aggregate"),
    pytest.param(lambda: performance_profile({"ppo": OK, "pets": scores(0, 4, 2)}, [0.5]), "'pets'",
                 id="tasks-profile"),
    pytest.param(lambda: probability_of_improvement(OK, scores(0, 4, 2)), "'y' has scores on 2 task",
                 id="tasks-improvement"),
    pytest.param(lambda: aggregate({"ppo": OK, "pets": WITH_NAN}), r"'pets'.*NaN.*\(2, 1\)", id="nan"),
    pytest.param(lambda: aggregate({"ppo": OK, "pets": np.where(OK > 0.5, np.inf, OK)}), "'pets'.*infinite",
                 id="inf"),
    pytest.param(lambda: probability_of_improvement(OK, WITH_NAN, names=("ppo", "pets")), "'pets'.*NaN",
                 id="nan-improvement"),
    pytest.param(lambda: aggregate({"ppo": OK[:1]}), "'ppo': 1 run.*at least 2", id="one-run"),
    pytest.param(lambda: sample_efficiency_curve({"ppo": scores(0, 4, 3, 2)[:1]}), "'ppo': 1 run",
                 id="one-run-curve"),
    pytest.param(lambda: probability_of_improvement(OK[:1], OK), "'x': 1 run", id="one-run-improvement"),
    pytest.param(lambda: bootstrap_interval(OK[:1], np.mean), "'scores': 1 run", id="one-run-bootstrap"),
    pytest.param(lambda: aggregate({"ppo": OK[0]}), r"'ppo'.*\(runs, tasks\)", id="1d"),
    pytest.param(lambda: aggregate({"ppo": np.ones((3, 0))}), "'ppo'.*no task", id="no-task"),
    pytest.param(lambda: sample_efficiency_curve({"ppo": OK}), r"'ppo'.*\(runs, tasks, checkpoints\)",
                 id="2d-curve"),
    pytest.param(lambda: sample_efficiency_curve({"ppo": scores(0, 4, 3, 2), "pets": scores(0, 4, 3, 5)}),
                 "'pets' has 5 checkpoint", id="checkpoints"),
    pytest.param(lambda: probability_of_improvement(OK, OK, names=("ppo", "ppo")), "names", id="same-names"),
    pytest.param(lambda: performance_profile({"ppo": OK}, []), "taus", id="no-taus"),
    pytest.param(lambda: aggregate({"ppo": OK}, reps=0), "reps", id="reps"),
    pytest.param(lambda: aggregate({"ppo": OK}, confidence=1.0), "confidence", id="confidence"),
    pytest.param(lambda: aggregate({"ppo": OK}, seed=-1), "seed", id="seed"),
])
def test_bad_input_raises_a_value_error_naming_the_algorithm(call: Callable[[], Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


# ----------------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------------


def test_plot_helpers_write_non_empty_pngs(tmp_path: Path) -> None:
    final = {"pets": scores(0, 5, 3), "sac, v2": scores(1, 4, 3) - 0.2}      # a comma in a name
    curves = {"pets": scores(0, 5, 3, 4), "sac, v2": scores(1, 4, 3, 4)}
    taus = np.linspace(-0.5, 1.5, 9)
    paths = [
        plot_aggregate(aggregate(final, reps=30), tmp_path / "aggregate.png"),
        plot_performance_profile(performance_profile(final, taus, reps=30), taus, tmp_path / "profile.png"),
        plot_probability_of_improvement(pairwise_probability_of_improvement(final, reps=30),
                                        tmp_path / "sub" / "improvement.png"),
        plot_sample_efficiency_curve(sample_efficiency_curve(curves, reps=30), [1e4, 2e4, 3e4, 4e4],
                                     tmp_path / "curve.png"),
    ]
    for path in paths:
        data = Path(path).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, path
    import matplotlib.pyplot as plt

    assert plt.get_fignums() == []                                            # nothing left open in pyplot
    with pytest.raises(ValueError, match="'pets'"):
        plot_performance_profile(performance_profile(final, taus, reps=10), taus[:-1], tmp_path / "x.png")
    with pytest.raises(ValueError, match="empty"):
        plot_aggregate({}, tmp_path / "x.png")
