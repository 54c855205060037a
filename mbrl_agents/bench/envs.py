"""Section ``envs``: env steps per second with random actions."""

from __future__ import annotations

import statistics
import time
from typing import Any

from mbrl_agents.bench.harness import Opts, Row

REPORT_FIELDS = ("env", "kwargs", "steps_per_s")
"""Columns of the section's Markdown table."""


def bench_envs(opts: Opts) -> list[Row]:
    """Env steps per second of a single env with random actions (reset when an episode ends)."""
    import gymnasium as gym

    import envs  # noqa: F401

    rows = []
    settings: tuple[tuple[str, dict[str, Any]], ...] = (
        ("mbrl/PendulumSwingUp-v0", {}),
        ("mbrl/PendulumSwingUp-v0", {"obs": "angle"}),
        ("mbrl/LinearQuadratic-v0", {}),
        ("Pendulum-v1", {}),
    )
    for env_id, kwargs in settings:
        env = gym.make(env_id, **kwargs)
        env.reset(seed=0)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(opts.size(2000, 200))]
        rates = []
        for _ in range(opts.repeats):
            start = time.perf_counter()
            for a in actions:
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    env.reset()
            rates.append(len(actions) / (time.perf_counter() - start))
        rows.append({"env": env_id, "kwargs": kwargs, "steps_per_s": statistics.median(rates)})
    return rows
