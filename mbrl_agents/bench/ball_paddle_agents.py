"""Section ``ball_paddle_agents``: what a model-based agent needs on ``mbrl/BallPaddle-v0``.

- ``accuracy``: one-step error of the plain ensemble and of the structured model (the ball as
  known physics, :mod:`envs.ball_paddle_model`, the arm learned) on held-out transitions of the
  scripted juggler with action noise (``opspace_acc``), split into steps in flight and steps with
  a ball--paddle contact (the ball's vertical velocity changes by more than 0.05 m/s beyond
  gravity's). Errors are RMSEs in units of the spread of each dim's one-step change.
- ``decision``: a PETS decision at the shipped BallPaddle settings (``joint_acc``), plain and
  structured (and structured with the smaller :data:`SMALLER_POPULATIONS`, with the narrower
  arm ensemble :data:`NARROW_ARM`, also in ``accuracy``, and with both), beside ``Pendulum-v1``
  at its shipped settings, and the structured model with the arm's hidden products in bfloat16
  (:data:`LOW_PRECISION`) at the shipped width and the narrower one, and with bfloat16 and the
  planner's iterations cut to :data:`FEWER_ITERATIONS` (:data:`FAST_PLANNERS`); closed loop on the
  real env after a fit on random transitions, the planners taking turns in 6 rounds of 6 decisions
  (:func:`interleaved_decisions`); a row's ratio is the median over rounds of its ratio to
  ``Pendulum-v1``'s time in the same round. Target (issue 15): 50 ms where the ``Pendulum-v1`` decision takes
  30 ms, i.e. at most 5/3 of it on the same machine.
- ``refit``: the structured model's fit at 5,000 transitions of the juggler: from scratch (the
  schedule's first fit), then warm-started on 10 % more (what a refit of the schedule sees).
  Target: a warm refit <= 2 s.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

from mbrl_agents.bench.harness import Opts, Row, closed_loop_decision_ms

REPORT_FIELDS = ("part", "model", "env", "population", "iterations", "horizon", "median_ms", "p90_ms",
                 "ratio_vs_pendulum", "ball_vel_flight", "ball_vel_contact", "ball_pos_contact", "arm_flight",
                 "N", "cold_s", "warm_s", "target", "meets_target", "load_1min")
"""Columns of the section's Markdown table."""

ENV = "mbrl/BallPaddle-v0"
MODE = "joint_acc"
DECISION_RATIO_TARGET = 50.0 / 30.0
#: Smaller populations measured beside the shipped one with the structured model: the checkpointed
#: joint_acc agent of results/ball_paddle (4,722 steps) juggled as well with 50 samples as with
#: 100 (results/ball_paddle/README.md, "planner size").
SMALLER_POPULATIONS = (50,)
#: A narrower arm ensemble measured beside the shipped one (3 x 128, the automatic width for a
#: 21-D state): Pendulum-v1's width. Its one-step error and decision time are in the bench. With
#: population 50 it ran one 10,000-step seed (results/ball_paddle/README.md, "A faster planner"):
#: 9.3 bounces per episode at 10,000 steps like the shipped settings' seed 0, but its first
#: 500-step episode with >= 10 bounces came at 10,000 steps instead of 1,000, so the shipped
#: settings keep 128 and 100.
NARROW_ARM = (64, 64, 64)
#: The arm ensemble's hidden products in bfloat16 in the planner's hot path (``planning_dtype``
#: of :class:`~mbrl_agents.models.ensemble.EnsembleConfig`), measured at the shipped size and with
#: the narrower arm.
LOW_PRECISION = {"planning_dtype": "bfloat16"}
#: iCEM iterations per decision of the fast planners (shipped: 3). A decision's time is mostly a fixed
#: cost per model step of a rollout (the ball's kernel, the termination, the dispatch of the arm's
#: small products), paid once per iteration and horizon step whatever the population: an iteration
#: less saves more than half the samples do (a probe of 2026-12-25: bfloat16 with 2 iterations
#: 1.60x Pendulum-v1, with population 50 and 3 iterations 1.82x).
FEWER_ITERATIONS = 2
#: Populations measured with bfloat16 and :data:`FEWER_ITERATIONS`; how population 80 juggles is
#: in results/ball_paddle/README.md ("A fast planner that juggles").
FAST_PLANNERS = (100, 80)
REFIT_TARGET_S = 2.0


def juggling_transitions(n: int, seed: int, mode: str = "opspace_acc") -> Any:
    """``n`` transitions of the scripted juggler (``opspace_acc``) with Gaussian action noise of a
    per-episode scale in {0.05, 0.2, 0.5}: flights and contacts. Returns a :class:`Transitions`."""
    import gymnasium as gym
    import numpy as np
    import torch

    import envs  # noqa: F401
    from envs.ball_paddle_scripted import ScriptedJuggler
    from mbrl_agents.models.data import Transitions

    env = gym.make(ENV, action_mode=mode)
    juggler, rng = ScriptedJuggler(), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    sigma, rows = 0.2, []  # type: ignore[var-annotated]
    while len(rows) < n:
        act = np.clip(juggler.predict(obs)[0] + sigma * rng.standard_normal(3), -1, 1).astype(np.float32)
        nxt, rew, term, trunc, _ = env.step(act)
        rows.append((obs, act, nxt, float(rew), bool(term)))
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
            sigma = float(rng.choice([0.05, 0.2, 0.5]))
    env.close()
    o, a, x, r, t = (torch.as_tensor(np.array(c)) for c in zip(*rows, strict=True))
    return Transitions(o.double(), a.double(), x.double(), r.double(), t)


def _accuracy(opts: Opts, settings: dict[str, Any]) -> list[Row]:
    import torch

    from envs.ball_paddle_model import contact_in_step
    from mbrl_agents.agents.forward_models import ensemble_config, ensemble_model
    from mbrl_agents.models.data import Transitions

    n = 600 if opts.quick else 3000
    data = juggling_transitions(n, seed=3)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    tr, te = perm[: int(0.8 * n)], perm[int(0.8 * n):]
    train = Transitions(data.obs[tr], data.act[tr], data.next_obs[tr], data.reward[tr], data.terminated[tr])
    delta = data.next_obs - data.obs
    spread = delta.std(0).clamp_min(1e-9)
    x, u, x1 = data.obs[te], data.act[te], data.next_obs[te]
    contact = contact_in_step(delta[te, 5])
    ens = {**settings["ensemble"], "epochs": 5 if opts.quick else settings["ensemble"].get("epochs", 200)}
    rows: list[Row] = []
    variants = [(None, ens), ("ball_paddle", ens)]
    if not opts.quick:
        variants.append(("ball_paddle", {**ens, "hidden": list(NARROW_ARM)}))
    for structure, ens_v in variants:
        model = ensemble_model(21, 3, ensemble_config(ens_v, 0, "cpu"), structure)
        t0 = time.perf_counter()
        model.fit(train)
        fit_s = time.perf_counter() - t0
        with torch.no_grad():
            err = (model.predict(x.float(), u.float())[0].double() - x1) / spread
        parts = {"ball_pos": slice(0, 3), "ball_vel": slice(3, 6), "arm": slice(9, 21)}
        errors = {f"{name}_{where}": _rmse(err, mask, dims) for name, dims in parts.items()
                  for where, mask in (("flight", ~contact), ("contact", contact))}
        rows.append({"part": "accuracy", "model": _label(structure, ens_v),
                     "env": f"{ENV} (opspace_acc juggler)", "N": n, "contact_rows": int(contact.sum()),
                     "fit_s": fit_s, **errors,
                     "load_1min": os.getloadavg()[0]})
    return rows


def _label(structure: str | None, ens: dict[str, Any]) -> str:
    """``plain`` or the structure's name, with the arm's width where it is not the shipped one."""
    name = structure or "plain"
    hidden = ens.get("hidden")
    if hidden and tuple(hidden) == NARROW_ARM:
        name += f", arm {len(hidden)} x {hidden[0]}"
    return name + (", bfloat16" if ens.get("planning_dtype") == "bfloat16" else "")


def _rmse(err: Any, rows: Any, dims: slice) -> float:
    """RMSE of ``err[rows][:, dims]`` (NaN for no rows)."""
    e = err[rows][:, dims]
    return float(e.square().mean().sqrt()) if e.numel() else float("nan")


def _planner(env_id: str, env_kwargs: dict[str, Any], settings: dict[str, Any], quick: bool) -> Any:
    """A PETS agent with ``settings`` whose model is fitted on 300 random transitions."""
    import gymnasium as gym

    from mbrl_agents.agents import PETS

    kw = {k: v for k, v in settings.items() if not k.startswith("_")}
    kw["ensemble"] = {**kw.get("ensemble", {}), "epochs": 2 if quick else 30}
    kw.update(learning_starts=300, refit_every=10**6)
    agent = PETS(gym.make(env_id, **env_kwargs), seed=0, **kw)
    agent.learn(300)  # 300 random steps (the schedule's first refit would come at 10**6) ...
    agent.fit_model()  # ... then one fit
    return agent


def interleaved_decisions(planners: list[tuple[Any, str, dict[str, Any]]], rounds: int,
                          steps: int) -> list[list[list[float]]]:
    """Decision times ``[round][planner] -> ms of each decision`` of ``(agent, env id, env kwargs)``
    planners, each closed loop for ``steps`` steps per round (two warm-up decisions dropped), the
    planners taking turns round by round: on a shared machine whose speed drifts by tens of per
    cent within a minute, a ratio of two planners' times within one round is what stays put."""
    import gymnasium as gym

    return [[closed_loop_decision_ms(agent, gym.make(env_id, **kw), steps + 2, seed=1 + r)
             for agent, env_id, kw in planners] for r in range(rounds)]


def bench_ball_paddle_agents(opts: Opts) -> list[Row]:
    """The rows described in the module docstring."""
    import numpy as np

    from mbrl_agents.agents.forward_models import ensemble_config, ensemble_model
    from mbrl_agents.algos import default_hyperparams, get_algo
    from mbrl_agents.models.data import Transitions

    pets = get_algo("pets")
    settings = default_hyperparams(pets, ENV, {"action_mode": MODE})
    pendulum = default_hyperparams(pets, "Pendulum-v1")
    if opts.quick:
        settings = {**settings, "population": 20, "horizon": 8}
        pendulum = {**pendulum, "population": 20, "horizon": 8}
    rows = _accuracy(opts, settings)
    shipped, pop, iters = settings["ensemble"], settings["population"], settings["iterations"]
    # (structure, population, iCEM iterations, ensemble settings) of each BallPaddle planner
    sizes = [(None, pop, iters, shipped), ("ball_paddle", pop, iters, shipped)]
    if not opts.quick:
        sizes += [("ball_paddle", p, iters, shipped) for p in SMALLER_POPULATIONS]
        narrow = {**shipped, "hidden": list(NARROW_ARM)}
        sizes += [("ball_paddle", pop, iters, narrow)]
        sizes += [("ball_paddle", p, iters, narrow) for p in SMALLER_POPULATIONS]
        sizes += [("ball_paddle", pop, iters, {**e, **LOW_PRECISION}) for e in (shipped, narrow)]
        sizes += [("ball_paddle", p, FEWER_ITERATIONS, {**shipped, **LOW_PRECISION}) for p in FAST_PLANNERS]
    ball = {"action_mode": MODE}
    planners: list[tuple[Any, str, dict[str, Any]]] = [
        (_planner("Pendulum-v1", {}, pendulum, opts.quick), "Pendulum-v1", {})]
    planners += [(_planner(ENV, ball, {**settings, "structure": structure, "population": population,
                                       "iterations": iterations, "ensemble": ens}, opts.quick), ENV, ball)
                 for structure, population, iterations, ens in sizes]
    rounds = 2 if opts.quick else 6
    times = interleaved_decisions(planners, rounds, 3 if opts.quick else 6)
    per_planner = [[t for rnd in times for t in rnd[i]] for i in range(len(planners))]
    # each row's ratio: the median over rounds of its median over Pendulum-v1's in that round
    ratios = [statistics.median(statistics.median(rnd[i]) / statistics.median(rnd[0]) for rnd in times)
              for i in range(len(planners))]
    rows.append({"part": "decision", "model": "plain", "env": "Pendulum-v1",
                 "population": pendulum["population"], "horizon": pendulum["horizon"],
                 "iterations": pendulum["iterations"],
                 "median_ms": statistics.median(per_planner[0]), "ratio_vs_pendulum": 1.0,
                 "load_1min": os.getloadavg()[0]})
    for (structure, population, iterations, ens), t, ratio in zip(sizes, per_planner[1:], ratios[1:],
                                                                 strict=True):
        rows.append({"part": "decision", "model": _label(structure, ens), "env": f"{ENV}@action_mode={MODE}",
                     "population": population, "iterations": iterations, "horizon": settings["horizon"],
                     "median_ms": statistics.median(t),
                     "p90_ms": float(np.percentile(t, 90)), "ratio_vs_pendulum": ratio,
                     "target": f"<= {DECISION_RATIO_TARGET:.2f}x Pendulum-v1",
                     "meets_target": ratio <= DECISION_RATIO_TARGET, "load_1min": os.getloadavg()[0]})

    n = 400 if opts.quick else 5000
    data = juggling_transitions(int(1.1 * n), seed=4)
    first = Transitions(data.obs[:n], data.act[:n], data.next_obs[:n], data.reward[:n], data.terminated[:n])
    ens = {**settings["ensemble"], **({"epochs": 3} if opts.quick else {})}
    model = ensemble_model(21, 3, ensemble_config(ens, 0, "cpu"), "ball_paddle")
    t0 = time.perf_counter()
    model.fit(first)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    model.fit(data)
    warm = time.perf_counter() - t0
    rows.append({"part": "refit (structured: arm ensemble + ball identification)", "model": "ball_paddle",
                 "env": ENV, "N": n, "cold_s": cold, "warm_s": warm, "target": f"<= {REFIT_TARGET_S} s",
                 "meets_target": warm <= REFIT_TARGET_S, "load_1min": os.getloadavg()[0]})
    return rows
