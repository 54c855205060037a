"""Section ``agents``: decision time of the model-based agents (PETS, iLQR) on a fitted ensemble."""

from __future__ import annotations

import statistics
import time
from typing import Any

from mbrl_agents.bench.harness import Opts, Row, mlp_flops, peak_gflops
from mbrl_agents.bench.problems import TARGET_MS

MBRL_LIB_SOURCE = ("quoted, not measured by this harness: mbrl-lib's time per decision at these sizes as "
                   "reported in the issue that asked for this section (entered in commit d948182); "
                   "mbrl-lib is not installed here and no measurement file of it is committed")
"""The ``mbrl_lib_ms_source`` of every row with an ``mbrl_lib_ms``."""
OURS_DEFAULT_SPEEDUP_NOTE = ("different amounts of work: mbrl-lib's planner at its sizes against our default "
                             "PETS (Pendulum-v1 config); work_ratio_vs_ours_default is the FLOP ratio; the "
                             "returns are not compared here")
"""The ``ours_default_speedup_note`` of every row with an ``ours_default_speedup_vs_mbrl_lib``."""
SAME_SIZES_SPEEDUP_NOTE = ("equal problem sizes (population, iterations, horizon, ensemble; particles "
                           "rounded up to a multiple of the members: at least mbrl-lib's work), against the "
                           "quoted mbrl-lib time")
"""The ``same_sizes_speedup_note`` of every row with a ``same_sizes_speedup_vs_mbrl_lib``."""
NOTES = (
    "`mbrl_lib_ms` is quoted, not measured by this harness: mbrl-lib's time per decision at those sizes as "
    "reported in the issue that asked for this section (mbrl-lib is not installed here).",
    "`same_sizes_speedup_vs_mbrl_lib` compares equal problem sizes;",
    "`ours_default_speedup_vs_mbrl_lib` compares different amounts of work (our default PETS sizes against "
    "mbrl-lib's: `work_ratio_vs_ours_default` in the JSON is the FLOP ratio), and no returns.",
)
"""Printed under the section's Markdown table."""
REPORT_FIELDS = ("config", "agent", "planner", "population", "particles", "iterations", "horizon", "members",
                 "hidden", "replan_every", "median_ms", "p90_ms", "replan_median_ms", "flops_per_decision",
                 "gflops_per_s", "fraction_of_peak", "mbrl_lib_ms", "ours_default_speedup_vs_mbrl_lib",
                 "same_sizes_speedup_vs_mbrl_lib", "target_median_ms", "meets_target")
"""Columns of the section's Markdown table."""

#: Decision configurations of the agents benchmark: ours, and mbrl-lib's shipped pendulum PETS
#: planner sizes run on our code (population 350 x 20 particles, horizon 15, 5 CEM iterations,
#: a 7 x 4 x 200 ensemble), and the cut one (280 x 5) the issue quotes. Our TS-infinity needs a
#: particle count that is a multiple of the members, so those run with 21 and 7 particles: at
#: least mbrl-lib's work.
AGENT_DECISIONS: tuple[dict[str, Any], ...] = (
    {"config": "ours (PETS, Pendulum-v1)", "agent": "pets", "planner": "icem", "population": 100,
     "iterations": 3, "particles": 5, "horizon": 30, "members": 5, "hidden": (64, 64, 64)},
    {"config": "ours (PETS, swing-up)", "agent": "pets", "planner": "icem", "population": 150,
     "iterations": 3, "particles": 5, "horizon": 40, "members": 5, "hidden": (64, 64, 64)},
    {"config": "mbrl-lib sizes", "agent": "pets", "planner": "cem", "population": 350, "iterations": 5,
     "particles": 21, "horizon": 15, "members": 7, "hidden": (200, 200, 200, 200), "mbrl_lib_s": (3.7, 4.2)},
    {"config": "mbrl-lib cut", "agent": "pets", "planner": "cem", "population": 280, "iterations": 5,
     "particles": 7, "horizon": 15, "members": 7, "hidden": (200, 200, 200, 200), "mbrl_lib_s": (0.42, 0.42)},
    {"config": "ours (iLQR, swing-up settings)", "agent": "ilqr", "horizon": 40, "iterations": 1,
     "replan_every": 1, "members": 5, "hidden": (64, 64, 64)},
    {"config": "ours (iLQR, swing-up, real-time iteration)", "agent": "ilqr", "horizon": 40, "iterations": 1,
     "replan_every": 1, "members": 5, "hidden": (64, 64, 64), "real_time": True},
    {"config": "ours (iLQR, horizon 30)", "agent": "ilqr", "horizon": 30, "iterations": 1,
     "replan_every": 1, "members": 5, "hidden": (64, 64, 64)},
)


def bench_agents(opts: Opts) -> list[Row]:
    """Decision time of the model-based agents on a fitted ensemble (swing-up data, float32 plans).

    Each configuration fits its ensemble on 400 random swing-up transitions (sincos
    observations), then runs the agent's ``predict`` in closed loop on the real env for 30 steps
    (warm-started); the median and 90th percentile (linearly interpolated, as in every section)
    are over those decisions but the first two. FLOPs per decision count the ensemble's matrix
    products (2 x multiply-adds) over every rollout row the planner evaluates (samples x particles
    x horizon, plus the returned plan's rollout); the fraction is of the measured single-core
    float32 matmul throughput.

    mbrl-lib's times (``mbrl_lib_ms``) are *quoted*, not measured here: the times per decision of
    mbrl-lib's PETS planner at these sizes reported in the issue that asked for this section
    (mbrl-lib is not installed here); each such row says so in ``mbrl_lib_ms_source``. Two ratios
    are formed with them: ``same_sizes_speedup_vs_mbrl_lib`` against our agent at the same sizes
    (equal problems, up to the particle count rounded up to a multiple of the members), and
    ``ours_default_speedup_vs_mbrl_lib`` against our default PETS configuration, which does a
    different (much smaller) amount of work per decision: ``work_ratio_vs_ours_default`` gives the
    FLOP ratio, and the section compares no returns, so that ratio is not a speed-up at equal
    work or at equal return.
    """
    import gymnasium as gym
    import numpy as np

    import mbrl_agents  # noqa: F401
    from mbrl_agents.agents import ILQR, PETS

    peak = peak_gflops(opts.quick)
    rows: list[Row] = []
    steps = 4 if opts.quick else 30
    for cfg in AGENT_DECISIONS:
        ens = {"members": cfg["members"], "hidden": list(cfg["hidden"]), "epochs": 2 if opts.quick else 50,
               "batch_size": 32}
        common = {"seed": 0, "learning_starts": 400, "refit_every": 400, "horizon": cfg["horizon"],
                  "ensemble": ens}
        if cfg["agent"] == "pets":
            pop = min(cfg["population"], 40) if opts.quick else cfg["population"]
            particles = cfg["particles"] if not opts.quick else cfg["members"]
            agent: Any = PETS("mbrl/PendulumSwingUp-v0", planner=cfg["planner"], population=pop,
                              iterations=cfg["iterations"], particles=particles,
                              planner_config={"num_elites": max(2, pop // 10)}, **common)
        else:
            agent = ILQR("mbrl/PendulumSwingUp-v0", max_iterations=cfg["iterations"],
                         replan_every=cfg["replan_every"], real_time=cfg.get("real_time", False), **common)
        agent.learn(400)
        agent.fit_model()
        env = gym.make("mbrl/PendulumSwingUp-v0")
        obs, _ = env.reset(seed=1)
        times, replans, start = [], [], True
        for _ in range(steps):
            t0 = time.perf_counter()
            action, _ = agent.predict(obs[None], episode_start=[start])
            times.append(1e3 * (time.perf_counter() - t0))
            replans.append(agent.policy.last_plan.get("replanned", 1.0))
            start = False
            obs, *_ = env.step(action[0])
        times = times[2:]
        widths = [agent.policy.model.transform.input_dim, *cfg["hidden"], 2 * agent.policy.obs_dim]
        row: Row = {"config": cfg["config"], "agent": cfg["agent"], "horizon": cfg["horizon"],
                    "members": cfg["members"], "hidden": "x".join(map(str, cfg["hidden"])),
                    "median_ms": statistics.median(times),
                    "p90_ms": float(np.percentile(times, 90))}
        if cfg["agent"] == "pets":
            # every model row (sample x particle x step) runs through one member's network
            flops = agent.policy.last_plan["model_rows"] * mlp_flops(widths)
            row.update(planner=cfg["planner"], population=pop, particles=particles,
                       iterations=cfg["iterations"], flops_per_decision=float(flops),
                       gflops_per_s=flops / (row["median_ms"] / 1e3) / 1e9,
                       fraction_of_peak=flops / (row["median_ms"] / 1e3) / 1e9 / peak)
            if "mbrl_lib_s" in cfg:
                row["mbrl_lib_ms"] = 1e3 * cfg["mbrl_lib_s"][0]
                row["mbrl_lib_ms_source"] = MBRL_LIB_SOURCE
        else:
            row.update(iterations=cfg["iterations"], replan_every=cfg["replan_every"],
                       real_time=cfg.get("real_time", False),
                       replan_median_ms=statistics.median([t for t, r in zip(times, replans[2:], strict=True)
                                                           if r] or [float("nan")]),
                       target_median_ms=TARGET_MS, meets_target=row["median_ms"] <= TARGET_MS)
        row["peak_gflops"] = peak
        rows.append(row)
    ours = next(r for r in rows if r["config"] == "ours (PETS, Pendulum-v1)")
    for r in rows:
        if "mbrl_lib_ms" in r:
            r["ours_default_speedup_vs_mbrl_lib"] = r["mbrl_lib_ms"] / ours["median_ms"]
            r["work_ratio_vs_ours_default"] = r["flops_per_decision"] / ours["flops_per_decision"]
            r["ours_default_speedup_note"] = OURS_DEFAULT_SPEEDUP_NOTE
            r["same_sizes_speedup_vs_mbrl_lib"] = r["mbrl_lib_ms"] / r["median_ms"]
            r["same_sizes_speedup_note"] = SAME_SIZES_SPEEDUP_NOTE
    return rows
