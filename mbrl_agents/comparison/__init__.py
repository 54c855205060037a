"""Comparison of agents: sweeps of algos x envs x seeds (:mod:`~mbrl_agents.comparison.sweep`,
local processes or Ray) and reliable statistics over their runs (:mod:`~mbrl_agents.comparison.stats`).

The statistics need the optional extra ``pip install -e .[compare]`` (rliable and its dependencies),
the Ray backend ``.[ray]``; neither is imported by ``mbrl_agents`` itself, and rliable and Ray are
loaded on first use, not by this import. ``scripts/compare.py`` is the thin CLI.
"""

from mbrl_agents.comparison.stats import (
    METRICS,
    AggregateResult,
    Curve,
    Estimate,
    Interval,
    Profile,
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
from mbrl_agents.comparison.sweep import (
    BACKENDS,
    RunSpec,
    SweepConfig,
    SweepError,
    run_sweep,
    validate,
)

__all__ = [
    "BACKENDS", "RunSpec", "SweepConfig", "SweepError", "run_sweep", "validate",
    "METRICS", "AggregateResult", "Curve", "Estimate", "Interval", "Profile", "aggregate",
    "bootstrap_interval", "normalise", "pairwise_probability_of_improvement", "performance_profile",
    "plot_aggregate", "plot_performance_profile", "plot_probability_of_improvement",
    "plot_sample_efficiency_curve", "probability_of_improvement", "sample_efficiency_curve",
]
