"""Section ``pilco``: a moment-matched trajectory and its gradient, a policy optimisation, and how far
Monte Carlo drifts from the moment-matched trajectory.

Shapes of PILCO's cart-pole: state ``n = 4`` (one angle), features ``F = 5``, action ``m = 1``, GP
inputs ``D = 6``, outputs ``E = 4``, an RBF policy of 50 centres, ``H = 40`` steps.
"""

from __future__ import annotations

import functools
import math
import os
import time
from typing import TYPE_CHECKING, Any

from mbrl_agents.bench.harness import Opts, Row, median_time

if TYPE_CHECKING:
    from torch import Tensor

REPORT_FIELDS = ("part", "N", "H", "evaluations", "ms", "seconds", "projected_s", "step", "max_z_refit",
                 "mean_rel_diff", "var_rel_diff", "load_1min", "status")
"""Columns of the section's Markdown table."""


def _problem(N: int, seed: int = 0) -> tuple[Any, Any, Any, Any, Any, Any, Any]:
    """A cart-pole-shaped GP (fixed hyper-parameters), RBF policy, start, action box and cost."""
    import torch

    from mbrl_agents.models.gp import GaussianProcess
    from mbrl_agents.models.pilco import RBFPolicy, SaturatingCost

    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    X = torch.randn(N, 6, generator=g, dtype=f64)
    Y = 0.3 * torch.sin(X @ torch.randn(6, 4, generator=g, dtype=f64))
    gp = GaussianProcess()
    gp.set_data(X, Y)
    gp.set_hyperparameters(torch.rand(4, 6, generator=g, dtype=f64) + 0.8, 0.1, 1e-3)
    pol = RBFPolicy(5, 1, 50)
    pol.reset(torch.randn(50, 5, generator=g, dtype=f64), torch.ones(5, dtype=f64), g)
    with torch.no_grad():
        pol.targets.mul_(5.0)
    mu = torch.tensor([0.0, 0.0, math.pi, 0.0], dtype=f64)
    Sigma = 0.01 * torch.eye(4, dtype=f64)
    cost = SaturatingCost(((1.0, 0.0, 0.0, -0.5, 0.0), (0.0, 0.0, 0.0, 0.0, 0.5)), (0.0, 0.5), 0.25)
    return gp, pol, mu, Sigma, torch.zeros(1, dtype=f64), torch.full((1,), 10.0, dtype=f64), cost


def _trajectory(problem: tuple[Any, ...], grad: bool) -> None:
    """One 40-step propagation of :func:`_problem`'s pieces (and its gradient when ``grad``)."""
    import torch

    from mbrl_agents.models.pilco import propagate

    gp, pol, mu, Sigma, mid, half, cost = problem
    if not grad:
        with torch.no_grad():
            propagate(gp, pol.bind(), mu, Sigma, 40, (2,), mid, half, cost)
        return
    for p in pol.parameters():
        p.grad = None
    propagate(gp, pol.bind(), mu, Sigma, 40, (2,), mid, half, cost)[1].sum().backward()


def _trajectory_rows(opts: Opts) -> list[Row]:
    rows: list[Row] = []
    for N in (40, 150) if opts.quick else (40, 150, 300):
        problem = _problem(N)
        for part, grad in (("trajectory forward", False), ("trajectory + gradient", True)):
            ms = 1e3 * median_time(functools.partial(_trajectory, problem, grad), max(2, opts.repeats))
            rows.append({"part": part, "N": N, "H": 40, "ms": ms, "projected_s": 150 * ms / 1e3,
                         "load_1min": os.getloadavg()[0],
                         "status": "projected_s: 150 evaluations (pilco-matlab: 150 line searches)"
                         if grad else ""})
    return rows


def _optimisation_row(opts: Opts) -> Row:
    """One policy optimisation of the agent after one random cart-pole episode (40 GP points)."""
    from gymnasium import spaces

    from mbrl_agents.agents.base import buffer_transitions
    from mbrl_agents.agents.pilco import PILCO

    evals = 10 if opts.quick else 30
    agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=0, max_evaluations=1, restarts=0, time_budget_s=1e6)
    agent.learn(40)
    assert agent.replay_buffer is not None and isinstance(agent.action_space, spaces.Box)
    data = buffer_transitions(agent.replay_buffer, agent.action_space)
    agent.policy.max_evaluations = evals
    t0 = time.perf_counter()
    out = agent.policy.improve(data, agent._buffer_starts(len(data)))
    seconds = time.perf_counter() - t0
    return {"part": "policy optimisation (agent)", "N": len(data), "H": agent.policy.horizon,
            "evaluations": int(out["evaluations"]), "seconds": seconds,
            "projected_s": seconds / max(1, out["evaluations"]) * 150, "load_1min": os.getloadavg()[0],
            "status": f"expected cost {out['first_start_cost']:.2f} (t = 1..H) after "
                      f"{int(out['evaluations'])} evaluations"}


def _sample(mean: Tensor, cov: Tensor, n: int, g: Any) -> Tensor:
    import torch

    L = torch.linalg.cholesky(cov + 1e-12 * torch.eye(cov.shape[0], dtype=cov.dtype))
    return mean + torch.randn(n, mean.shape[0], generator=g, dtype=mean.dtype) @ L.T


def _mc_step(x: Tensor, gp: Any, pol: Any, mid: Tensor, half: Tensor, refit: bool, g: Any) -> Tensor:
    """Samples of the next state from samples ``x (S, 4)``; ``refit``: re-fit a joint Gaussian after
    every stage (PILCO's approximation), else push the samples through as they are."""
    import torch

    from mbrl_agents.models.pilco import features, squash

    def stage(s: Tensor) -> Tensor:
        return _sample(s.mean(0), torch.cov(s.T), s.shape[0], g) if refit else s

    with torch.no_grad():
        x = stage(x)
        xf = stage(torch.cat((x, features(x, (2,))), 1))
        xfu = stage(torch.cat((xf, pol(xf[:, 4:])), 1))
        xfs = stage(torch.cat((xfu[:, :9], squash(xfu[:, 9:], mid, half)), 1))
        mean, var = gp.predict(xfs[:, 4:])
    return xfs[:, :4] + mean + var.sqrt() * torch.randn(mean.shape, generator=g, dtype=mean.dtype)


def _drift_rows(opts: Opts) -> list[Row]:
    """20 steps: Monte Carlo recursions (10^5 samples) against the moment-matched trajectory."""
    import torch

    from mbrl_agents.models.pilco import propagate

    gp, pol, mu, Sigma, mid, half, cost = _problem(40, seed=7)
    Sigma = 0.02 * torch.eye(4, dtype=torch.float64)
    with torch.no_grad():
        traj, _ = propagate(gp, pol.bind(), mu, Sigma, 20, (2,), mid, half, cost)
    n = 20_000 if opts.quick else 100_000
    rows: list[Row] = []
    for label, refit in (("MC recursion, re-fitted per stage", True), ("plain MC (no re-fitting)", False)):
        g = torch.Generator().manual_seed(1)
        x = _sample(mu, Sigma, n, g)
        for t in range(20):
            x = _mc_step(x, gp, pol, mid, half, refit, g)
            if t + 1 in (1, 5, 10, 20):
                m, v = traj.means[t + 1], torch.diagonal(traj.covs[t + 1])
                se = x.std(0) / math.sqrt(n)
                rows.append({"part": label, "step": t + 1,
                             "max_z_refit": float(((x.mean(0) - m).abs() / se).max()),
                             "mean_rel_diff": float(((x.mean(0) - m).abs() / v.sqrt()).max()),
                             "var_rel_diff": float(((x.var(0) - v).abs() / v).max()),
                             "status": "max_z: |mean diff| / MC standard error; rel: per std / per variance"})
    return rows


def bench_pilco(opts: Opts) -> list[Row]:
    """The section's rows (one thread, float64)."""
    return [*_trajectory_rows(opts), _optimisation_row(opts), *_drift_rows(opts)]
