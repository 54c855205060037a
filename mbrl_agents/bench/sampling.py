"""Section ``cem_mpc``: sampling-based MPC (CEM, iCEM, MPPI) on the swing-up."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from mbrl_agents.bench.harness import Opts, Row
from mbrl_agents.bench.problems import EPISODE_STEPS, HORIZON, TARGET_MS, U_MAX, Act, episodes, swing_up

if TYPE_CHECKING:
    from torch import Tensor

REPORT_FIELDS = ("planner", "population", "iterations", "horizon", "median_ms", "p90_ms", "return",
                 "target_median_ms", "meets_target")
"""Columns of the section's Markdown table."""


def bench_cem_mpc(opts: Opts) -> list[Row]:
    """Sampling-based MPC on the swing-up (true model, horizon 30, warm start by shifting).

    CEM with population 500 and 3 iterations (50 elites), iCEM with population 300 (its defaults
    otherwise: 3 iterations, 10 elites, coloured noise beta 2, 30 % kept elites) and MPPI with
    K=1000 samples (1 iteration, sigma 1, lambda 1), side by side: decision time and the return of
    one 200-step episode. One seeded generator per episode feeds all of a planner's noise. The
    three planners do different amounts of work per decision (their own populations): the rows
    compare decision time and return, not a speed-up.
    """
    import torch

    from mbrl_agents.control import CEMConfig, ICEMConfig, MPPIConfig, cem, icem, mppi
    from mbrl_agents.control.mpc import MPC, MPCConfig

    sw = swing_up()
    steps = opts.size(EPISODE_STEPS, 10)
    p_cem, p_icem, p_mppi = opts.size(500, 50), opts.size(300, 30), opts.size(1000, 100)
    lo, hi = -U_MAX, U_MAX
    planners: list[tuple[str, Callable[..., Any], Any, float | None]] = [
        ("cem", cem, CEMConfig(population=p_cem, num_elites=min(50, p_cem // 5), iterations=3, u_min=lo,
                               u_max=hi), TARGET_MS),
        ("icem", icem, ICEMConfig(population=p_icem, iterations=3, u_min=lo, u_max=hi), None),
        ("mppi", mppi, MPPIConfig(population=p_mppi, iterations=1, u_min=lo, u_max=hi), None),
    ]
    rows = []
    for name, fn, cfg, target in planners:

        def make_act(fn: Callable[..., Any] = fn, cfg: Any = cfg) -> Act:
            gen = torch.Generator().manual_seed(0)

            def planner(x: Tensor, U0: Tensor) -> Any:
                return fn(sw.dynamics, sw.cost, x, U0, cfg, generator=gen)

            return MPC(planner, 1, MPCConfig(horizon=HORIZON), -U_MAX, U_MAX, sw.state_diff).act

        stats = episodes(make_act, sw, steps, opts.episodes)
        row: Row = {"planner": name, "population": cfg.population, "iterations": cfg.iterations,
                    "horizon": HORIZON, **stats}
        if target is not None:
            row.update(target_median_ms=target, meets_target=stats["median_ms"] <= target)
        rows.append(row)
    return rows
