"""Sections ``ilqr_mpc``, ``ilqr_batch`` and ``ilqr_scaling``: iLQR as MPC, batched, and its scaling."""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mbrl_agents.bench.harness import Opts, Row, median_time
from mbrl_agents.bench.problems import EPISODE_STEPS, HORIZON, TARGET_MS, U_MAX, Act, episodes, swing_up

if TYPE_CHECKING:
    from torch import Tensor

TARGET_SPEEDUP = 20.0
"""Target throughput ratio of one batched iLQR call over sequential single calls."""
TINY_TOL = 1e-300
"""iLQR tolerance that (practically) never declares convergence: a fixed number of iterations."""

MPC_REPORT_FIELDS = ("horizon", "max_iterations", "final_gains", "median_ms", "p90_ms", "return",
                     "target_median_ms", "meets_target")
"""Columns of the ``ilqr_mpc`` Markdown table."""
BATCH_REPORT_FIELDS = ("problems", "horizon", "iterations", "batched_s", "sequential_s", "speedup",
                       "target_speedup", "meets_target")
"""Columns of the ``ilqr_batch`` Markdown table."""
SCALING_REPORT_FIELDS = ("sweep", "T", "n", "m", "ms_per_iteration", "slope_ms_per_step", "exponent", "r2")
"""Columns of the ``ilqr_scaling`` Markdown table."""


def bench_ilqr_mpc(opts: Opts) -> list[Row]:
    """iLQR-MPC on the swing-up: per-decision wall time and the closed-loop return.

    Horizon 30, re-planning every step, warm-started with the previous plan shifted by one step,
    ``ILQRConfig(u_min=-3, u_max=3, max_iterations=1 or 2)``. Each setting is also run with
    ``final_gains=False``: with re-planning every step the MPC never uses the gains at the returned
    plan, and recomputing them costs one more linearisation and backward pass per decision.
    """
    from mbrl_agents.control import ILQRConfig, ilqr
    from mbrl_agents.control.mpc import MPC, MPCConfig

    sw = swing_up()
    steps = opts.size(EPISODE_STEPS, 10)
    rows = []
    for iterations in (1, 2):
        for final_gains in (True, False):
            cfg = ILQRConfig(u_min=-U_MAX, u_max=U_MAX, max_iterations=iterations, final_gains=final_gains)

            def make_act(cfg: ILQRConfig = cfg) -> Act:
                def planner(x: Tensor, U0: Tensor) -> Any:
                    return ilqr(sw.dynamics, sw.cost, x, U0, config=cfg)

                mpc = MPC(planner, 1, MPCConfig(horizon=HORIZON), -U_MAX, U_MAX, sw.state_diff)
                return mpc.act

            stats = episodes(make_act, sw, steps, opts.episodes)
            rows.append({
                "planner": "ilqr", "horizon": HORIZON, "max_iterations": iterations,
                "final_gains": final_gains, **stats, "target_median_ms": TARGET_MS,
                "meets_target": stats["median_ms"] <= TARGET_MS,
            })
    return rows


def bench_ilqr_batch(opts: Opts) -> list[Row]:
    """256 independent pendulum iLQR problems: one batched call vs one call per problem.

    Random start states (``phi ~ U(-pi, pi)``, ``phi_dot ~ U(-2, 2)``, seed 0), horizon 30, zero
    initial actions, a fixed 10 iterations (tolerance 1e-300). Both sides solve the same problems
    with the same iteration budget (equal work): every problem of the batched call runs every
    iteration; ``sequential_iterations_*`` shows whether a single call stopped earlier (which
    would favour the sequential side). ``max_rel_cost_diff`` checks that both give the same plans.
    """
    import torch

    from mbrl_agents.control import ILQRConfig, ilqr

    sw = swing_up()
    N, iterations = opts.size(256, 16), opts.size(10, 3)
    gen = torch.Generator().manual_seed(0)
    phi = (2 * torch.rand(N, generator=gen, dtype=torch.float64) - 1) * math.pi
    phi_dot = (2 * torch.rand(N, generator=gen, dtype=torch.float64) - 1) * 2.0
    x0 = torch.stack((phi, phi_dot), -1)
    U0 = torch.zeros(N, HORIZON, 1, dtype=torch.float64)
    cfg = ILQRConfig(u_min=-U_MAX, u_max=U_MAX, max_iterations=iterations, tol=TINY_TOL)

    batched = ilqr(sw.dynamics, sw.cost, x0, U0, config=cfg)
    t_batch = median_time(lambda: ilqr(sw.dynamics, sw.cost, x0, U0, config=cfg), opts.repeats, warmup=False)

    seq_repeats = opts.episodes  # at most 3: one sequential pass is N full solves
    singles: list[Any] = []

    def sequential() -> None:
        singles[:] = [ilqr(sw.dynamics, sw.cost, x0[i], U0[i], config=cfg) for i in range(N)]

    t_seq = median_time(sequential, seq_repeats, warmup=False)
    seq_cost = torch.stack([r.cost for r in singles])
    seq_iters = [r.iterations for r in singles]
    rel = ((batched.cost - seq_cost).abs() / seq_cost.abs().clamp_min(1e-12)).max()
    return [{
        "problems": N, "horizon": HORIZON, "iterations": iterations,
        "batched_iterations_run": batched.iterations,
        "sequential_iterations_min": min(seq_iters),
        "sequential_iterations_mean": statistics.fmean(seq_iters),
        "batched_s": t_batch, "sequential_s": t_seq, "sequential_repeats": seq_repeats,
        "batched_problems_per_s": N / t_batch, "sequential_problems_per_s": N / t_seq,
        "speedup": t_seq / t_batch, "target_speedup": TARGET_SPEEDUP,
        "meets_target": t_seq / t_batch >= TARGET_SPEEDUP, "max_rel_cost_diff": float(rel),
    }]


def linear_fit(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float]:
    """Least-squares ``y = intercept + slope x``; returns ``(slope, intercept, R^2)``."""
    import numpy as np

    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    slope, intercept = np.polyfit(xa, ya, 1)
    ss_res = float(((ya - (intercept + slope * xa)) ** 2).sum())
    ss_tot = float(((ya - ya.mean()) ** 2).sum())
    return float(slope), float(intercept), 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0


def _ms_per_iteration(
    dynamics: Callable[..., Any], cost: Callable[..., Any], x0: Tensor, U0: Tensor, cfg: Any, repeats: int
) -> tuple[float, int]:
    """Median wall time of one ``ilqr`` call divided by the iterations it ran (ms), and those.

    Args:
        dynamics: ``(..., n), (..., m) -> (..., n)``.
        cost: ``(..., n), (..., m) -> (...)``.
        x0: ``(n,)``.
        U0: ``(T, m)``.
        cfg: the ``ILQRConfig``.
        repeats: timed calls.
    """
    from mbrl_agents.control import ilqr

    iterations = ilqr(dynamics, cost, x0, U0, config=cfg).iterations  # also the warm-up
    t = median_time(lambda: ilqr(dynamics, cost, x0, U0, config=cfg), repeats, warmup=False)
    return 1e3 * t / iterations, iterations


def _plot(path: Path, x: list[float], y: list[float], xlabel: str, title: str, fit: str | None,
          loglog: bool) -> None:
    """Milliseconds per iteration against ``x``, with the linear fit labelled ``fit`` if given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(x, y, "o-", label="measured")
    if fit is not None:
        slope, intercept = np.polyfit(x, y, 1)
        xs = np.linspace(min(x), max(x), 50)
        ax.plot(xs, intercept + slope * xs, "--", label=fit)
    if loglog:
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("ms per iteration")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bench_ilqr_scaling(opts: Opts) -> list[Row]:
    """iLQR time per iteration vs horizon (pendulum) and vs state dimension (random LQ systems).

    Horizon sweep: the swing-up from hanging, zero initial actions, torque box. State-dimension
    sweep: ``x' = A x + B u`` with ``A`` Gaussian scaled to spectral radius 0.95, ``B`` Gaussian
    over ``sqrt(n)``, ``m = max(1, n // 4)``, cost ``|x|^2 + 0.1 |u|^2``, no action bounds, horizon
    30, seeded per ``n``. Fixed iterations (tolerance 1e-300, ``final_gains=False``); the time of
    one call, initial rollout included, is divided by the iterations run. An LQ problem is solved
    exactly in the first iteration, so later ones may be cut short by the expected-improvement
    test; every iteration still costs one linearisation, backward pass and line search. Writes
    ``ilqr_vs_horizon.png`` (with the linear fit) and ``ilqr_vs_state_dim.png`` (log-log).
    """
    import torch

    from mbrl_agents.control import ILQRConfig

    sw = swing_up()
    iterations = opts.size(5, 2)
    horizons = opts.size([10, 20, 50, 100, 200], [10, 20, 40])
    dims = opts.size([2, 4, 8, 16, 32, 64], [2, 4, 8])
    rows: list[Row] = []
    cfg = ILQRConfig(u_min=-U_MAX, u_max=U_MAX, max_iterations=iterations, tol=TINY_TOL, final_gains=False)
    h_ms = []
    for T in horizons:
        U0 = torch.zeros(T, 1, dtype=torch.float64)
        ms, run = _ms_per_iteration(sw.dynamics, sw.cost, sw.hanging, U0, cfg, opts.repeats)
        h_ms.append(ms)
        rows.append({"sweep": "horizon", "system": "pendulum", "T": T, "n": 2, "m": 1,
                     "iterations": run, "ms_per_iteration": ms, "us_per_iteration_step": 1e3 * ms / T})
    slope, intercept, r2 = linear_fit(horizons, h_ms)
    rows.append({"sweep": "horizon_fit", "model": "ms = intercept + slope * T", "slope_ms_per_step": slope,
                 "intercept_ms": intercept, "r2": r2})

    cfg = ILQRConfig(max_iterations=iterations, tol=TINY_TOL, final_gains=False)
    n_ms = []
    for n in dims:
        m = max(1, n // 4)
        gen = torch.Generator().manual_seed(n)
        A0 = torch.randn(n, n, generator=gen, dtype=torch.float64)
        A = 0.95 * A0 / torch.linalg.eigvals(A0).abs().max()
        B = torch.randn(n, m, generator=gen, dtype=torch.float64) / math.sqrt(n)
        x0 = torch.randn(n, generator=gen, dtype=torch.float64)

        def lq_dynamics(x: Tensor, u: Tensor, A: Tensor = A, B: Tensor = B) -> Tensor:
            return x @ A.T + u @ B.T

        def lq_cost(x: Tensor, u: Tensor) -> Tensor:
            return (x**2).sum(-1) + 0.1 * (u**2).sum(-1)

        U0 = torch.zeros(HORIZON, m, dtype=torch.float64)
        ms, run = _ms_per_iteration(lq_dynamics, lq_cost, x0, U0, cfg, opts.repeats)
        n_ms.append(ms)
        rows.append({"sweep": "state_dim", "system": "random LQ", "T": HORIZON, "n": n, "m": m,
                     "iterations": run, "ms_per_iteration": ms})
    big = [i for i, n in enumerate(dims) if n >= 8]
    idx = big if len(big) >= 2 else list(range(len(dims)))
    exponent, _, r2_log = linear_fit([math.log(dims[i]) for i in idx], [math.log(n_ms[i]) for i in idx])
    rows.append({"sweep": "state_dim_fit", "model": "log ms = c + exponent * log n",
                 "fit_n": ",".join(str(dims[i]) for i in idx), "exponent": exponent, "r2": r2_log})

    _plot(opts.out / "ilqr_vs_horizon.png", horizons, h_ms, "horizon T (steps)",
          f"iLQR on the pendulum swing-up (n=2, m=1), {iterations} iterations",
          f"fit {intercept:.2f} + {slope:.3f} T ms (R^2 = {r2:.3f})", loglog=False)
    _plot(opts.out / "ilqr_vs_state_dim.png", dims, n_ms, "state dimension n (m = max(1, n/4))",
          f"iLQR on random LQ systems, T={HORIZON}", None, loglog=True)
    return rows
