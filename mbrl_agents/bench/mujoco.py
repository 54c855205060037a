"""Section ``mujoco``: a PETS decision on a Gymnasium MuJoCo task with exact vs learned reward and
termination, beside ``Pendulum-v1`` at the same planner size, and the cost of a warm-started refit.

Every PETS row uses the automatic settings of :mod:`mbrl_agents.autoconfig` for
``InvertedDoublePendulum-v5`` (population 100, 3 iterations, 5 particles, horizon 15, white iCEM
noise, ensemble 5 x 3 x 64): the same planner on ``Pendulum-v1`` is the reference a user compares
with. The
agent fits on random transitions, then plans closed loop on the real env (decisions after the
first two are timed; an episode that ends is reset). Target (issue 14): learned reward and
termination within 1.5x of the exact ones.

The refit rows fit the ensemble and the learned reward/termination of the automatic settings on
``N`` random transitions of the task: once from scratch (the ensemble for 30 epochs: ``cold_s``
is that, not the schedule's 200-epoch first fit), then warm-started on the same data grown by
10 % (what a refit of the schedule sees). Target: a warm refit costs <= 1 s per 1,000
transitions.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

from mbrl_agents.bench.harness import Opts, Row, closed_loop_decision_ms

REPORT_FIELDS = ("part", "env", "reward", "termination", "population", "horizon", "median_ms", "p90_ms",
                 "ratio_vs_exact", "ratio_vs_pendulum", "N", "cold_s", "warm_s", "warm_s_per_1000",
                 "target", "meets_target", "load_1min")
"""Columns of the section's Markdown table."""

TASK = "InvertedDoublePendulum-v5"
RATIO_TARGET = 1.5
REFIT_TARGET_S_PER_1000 = 1.0


def _random_transitions(env_id: str, n: int, seed: int) -> Any:
    import gymnasium as gym
    import numpy as np
    import torch

    from mbrl_agents.models.data import Transitions

    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows = []
    for _ in range(n):
        act = env.action_space.sample()
        nxt, rew, term, trunc, _ = env.step(act)
        rows.append((obs, act, nxt, float(rew), bool(term)))
        obs = nxt if not (term or trunc) else env.reset()[0]
    env.close()
    obs_, act_, nxt_, rew_, term_ = (torch.as_tensor(np.array(c)) for c in zip(*rows, strict=True))
    return Transitions(obs_, act_, nxt_, rew_, term_)


def _decisions(env_id: str, learned: bool, steps: int, sizes: dict[str, Any], quick: bool) -> list[float]:
    import gymnasium as gym

    from mbrl_agents.agents import PETS
    from mbrl_agents.models.reward import LearnedOutcome, RewardConfig

    ens = {**sizes["ensemble"], "epochs": 2 if quick else 30}
    agent = PETS(env_id, seed=0, horizon=sizes["horizon"], population=sizes["population"],
                 iterations=sizes["iterations"], particles=sizes["particles"], ensemble=ens,
                 planner_config=sizes.get("planner_config"), learning_starts=400, refit_every=400)
    wm = agent.policy.world_model
    if learned:  # forget the exact functions: learn both, as for a task without them
        wm.transition_reward = wm.known_reward = wm.known_termination = None
        wm.learn_termination = True
        wm.learned = LearnedOutcome(wm.obs_dim, wm.act_dim, RewardConfig(seed=0), wm.generator.device)
    agent.learn(400)
    agent.fit_model()
    return closed_loop_decision_ms(agent, gym.make(env_id), steps)


def bench_mujoco(opts: Opts) -> list[Row]:
    """The rows described in the module docstring."""
    import numpy as np

    from mbrl_agents.agents.forward_models import ensemble_config
    from mbrl_agents.autoconfig import auto_hyperparams
    from mbrl_agents.models.data import Transitions
    from mbrl_agents.models.ensemble import GaussianEnsemble
    from mbrl_agents.models.reward import LearnedOutcome, RewardConfig

    sizes = auto_hyperparams("pets", TASK)
    if opts.quick:
        sizes = {**sizes, "population": 20, "horizon": 10}
    steps = 5 if opts.quick else 30
    rows: list[Row] = []
    timed = {}
    for env_id, learned in ((TASK, False), (TASK, True), ("Pendulum-v1", False)):
        times = _decisions(env_id, learned, steps, sizes, opts.quick)
        key = (env_id, learned)
        timed[key] = statistics.median(times)
        rows.append({"part": "decision", "env": env_id,
                     "reward": "learned" if learned else "exact",
                     "termination": "learned" if learned else ("exact" if env_id == TASK else "none"),
                     "population": sizes["population"], "horizon": sizes["horizon"],
                     "median_ms": timed[key], "p90_ms": float(np.percentile(times, 90)),
                     "load_1min": os.getloadavg()[0]})
    exact, learned_ms, pend = timed[(TASK, False)], timed[(TASK, True)], timed[("Pendulum-v1", False)]
    for row in rows:
        row["ratio_vs_exact"] = row["median_ms"] / exact
        row["ratio_vs_pendulum"] = row["median_ms"] / pend
    rows[1].update(target=f"<= {RATIO_TARGET}x exact", meets_target=learned_ms <= RATIO_TARGET * exact)

    for n in ((300,) if opts.quick else (1000, 5000)):
        data = _random_transitions(TASK, int(1.1 * n), seed=2)
        d = data.to()
        first = Transitions(d.obs[:n], d.act[:n], d.next_obs[:n], d.reward[:n], d.terminated[:n])
        grown = d
        # the first fit only has to leave a fitted model behind: 30 epochs, not the schedule's 200
        ens = GaussianEnsemble(data.state_dim, data.action_dim,
                               ensemble_config({**sizes["ensemble"], "epochs": 30}, 0, "cpu"))
        outcome = LearnedOutcome(data.state_dim, data.action_dim, RewardConfig(seed=0))
        t0 = time.perf_counter()
        ens.fit(first)
        outcome.fit(first)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        ens.fit(grown)
        outcome.fit(grown)
        warm = time.perf_counter() - t0
        rows.append({"part": "refit (ensemble + learned reward/termination)", "env": TASK, "N": n,
                     "cold_s": cold, "warm_s": warm, "warm_s_per_1000": warm / (len(grown) / 1000),
                     "target": f"<= {REFIT_TARGET_S_PER_1000} s per 1000",
                     "meets_target": warm / (len(grown) / 1000) <= REFIT_TARGET_S_PER_1000,
                     "load_1min": os.getloadavg()[0]})
    return rows
