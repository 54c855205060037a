#!/usr/bin/env python
"""Benchmarks; each section prints a table and writes ``results/bench/<section>.json``.

Usage:
    python scripts/bench.py                # every section
    python scripts/bench.py --only envs    # one section
    python scripts/bench.py --quick        # every size shrunk: a smoke test (< 60 s), not a measurement

Sections:
    envs           env steps per second with random actions.
    ilqr_mpc       iLQR-MPC decision time on the swing-up (horizon 30, warm start, 1 and 2 iterations)
                   and the return of the 200-step closed loop on the torch model; target <= 10 ms.
    ilqr_batch     256 pendulum iLQR problems in one batched call vs 256 single calls; target >= 20x.
    cem_mpc        CEM (P=500), iCEM (P=300) and MPPI (K=1000) MPC decision time and return.
    ilqr_scaling   iLQR time per iteration vs horizon (pendulum) and vs state dimension (random LQ
                   systems), with plots ``ilqr_vs_horizon.png`` and ``ilqr_vs_state_dim.png``.
    peers          pytorch-mppi's MPPI and mpc.pytorch's box-DDP next to ours, where installed
                   (``pip install -e .[bench]``; mpc with ``pip install --no-deps mpc``, see setup.cfg).
    models_ensemble
                   probabilistic ensemble (E=5, 4x200, 10,000 pendulum transitions, 50 epochs): one
                   batched fit vs 5 sequential single-member fits (target >= 3x), predict_members
                   throughput on (500, 20), held-out one-step RMSE / z-variance and 30-step open-loop
                   rollout error (small config E=3, 64x64, 2,000 transitions).
    agents         decision time of the model-based agents (PETS, iLQR) on a fitted ensemble, ours and
                   at mbrl-lib's PETS sizes, with FLOPs per decision and the fraction of measured peak.
    models_gp      GP fit (N=300, D=5, E=4; target <= 2 s), one moment-matching step (<= 2 ms), a
                   40-step moment-matched trajectory plus gradient (<= 0.2 s), and fit time vs N,
                   exact and sparse (M=200), with the plot ``gp_fit_vs_n.png``.

Thread setting: torch and BLAS run with one thread (``torch.set_num_threads(1)``,
``OPENBLAS_NUM_THREADS=1``) unless ``--threads`` says otherwise; every JSON records it, with the
machine's core count. Figures are medians over repeats (decision times: median and 90th percentile
over every decision of every repeated episode). Every section is deterministic apart from its
timings: all randomness comes from seeded generators, and the MPC sections check that repeated
episodes give the same return. All planning runs in float64 on the CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from torch import Tensor

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

HORIZON = 30
"""Planning horizon of the MPC sections (steps of 0.05 s)."""
EPISODE_STEPS = 200
"""Length of the swing-up episode (the env's truncation)."""
U_MAX = 3.0
"""The swing-up's torque limit."""
TARGET_MS = 10.0
"""Target median decision time of iLQR-MPC and CEM-MPC."""
TARGET_SPEEDUP = 20.0
"""Target throughput ratio of one batched iLQR call over sequential single calls."""
TINY_TOL = 1e-300
"""iLQR tolerance that (practically) never declares convergence: a fixed number of iterations."""
INSTALL_HINT = "not installed: pip install -e .[bench]"

Row = dict[str, Any]
Act = Callable[["Tensor"], "Tensor"]


@dataclass(frozen=True)
class Opts:
    """What every section gets from the command line."""

    repeats: int
    """Timed repeats (medians are taken over them)."""
    quick: bool
    """Shrink every size (smoke test)."""
    out: Path
    """Folder of the JSON files and plots."""

    def size(self, full: Any, quick: Any) -> Any:
        """``quick`` in quick mode, else ``full``."""
        return quick if self.quick else full

    @property
    def episodes(self) -> int:
        """Repeated closed-loop episodes per MPC controller (at most 3: each has 200 decisions)."""
        return max(1, min(self.repeats, 3))


def _machine(threads: int) -> dict[str, Any]:
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "requested_threads": threads,
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "processor": platform.processor() or platform.machine(),
    }


def _median_time(fn: Callable[[], Any], repeats: int, warmup: bool = True) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls (after one untimed call)."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``(fn(*args), wall seconds)``."""
    start = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - start


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


# --------------------------------------------------------------------------------------------
# The swing-up as a planning problem
# --------------------------------------------------------------------------------------------


class SwingUp(NamedTuple):
    """The lecture's pendulum swing-up as batched torch functions (float64)."""

    dynamics: Callable[[Tensor, Tensor], Tensor]
    """``(..., 2), (..., 1) -> (..., 2)``."""
    reward: Callable[[Tensor, Tensor], Tensor]
    """The env reward ``(..., 2), (..., 1) -> (...)``."""
    cost: Callable[[Tensor, Tensor], Tensor]
    """Per-step planning cost, ``-reward``."""
    final_cost: Callable[[Tensor], Tensor]
    """The state part of the cost at ``x_T`` (used where a solver's horizon convention needs it)."""
    state_diff: Callable[[Tensor, Tensor], Tensor]
    """``a - b`` with the angle difference wrapped."""
    hanging: Tensor
    """``(2,)`` the start state ``[pi, 0]``."""


def swing_up() -> SwingUp:
    """The swing-up's functions and start state."""
    import torch

    from envs.pendulum_swingup import ANGLE_WEIGHT, VELOCITY_WEIGHT, dynamics, reward, wrap_angle

    def cost(x: Tensor, u: Tensor) -> Tensor:
        return -reward(x, u)

    def final_cost(x: Tensor) -> Tensor:
        return ANGLE_WEIGHT * wrap_angle(x[..., 0]) ** 2 + VELOCITY_WEIGHT * x[..., 1] ** 2

    def state_diff(a: Tensor, b: Tensor) -> Tensor:
        d = a - b
        return torch.stack((wrap_angle(d[..., 0]), d[..., 1]), -1)

    hanging = torch.tensor([math.pi, 0.0], dtype=torch.float64)
    return SwingUp(dynamics, reward, cost, final_cost, state_diff, hanging)


def _closed_loop(act: Act, sw: SwingUp, steps: int) -> tuple[list[float], float, Tensor]:
    """Runs ``act`` from hanging on the torch model.

    Returns:
        ``(seconds per decision, return, final state)``.
    """
    x = sw.hanging
    times: list[float] = []
    ret = 0.0
    for _ in range(steps):
        start = time.perf_counter()
        u = act(x)
        times.append(time.perf_counter() - start)
        ret += float(sw.reward(x, u))
        x = sw.dynamics(x, u).detach()
    return times, ret, x


def _episodes(make_act: Callable[[], Act], sw: SwingUp, steps: int, episodes: int) -> Row:
    """Decision-time statistics and return of ``episodes`` identical closed-loop episodes.

    Args:
        make_act: builds a fresh controller (seeded, no warm start) and returns its ``act``.
        sw: the swing-up.
        steps: episode length.
        episodes: repeats; decision times are pooled over them.

    Returns:
        A row fragment: decision-time median, p90 and mean (ms), the return, whether every repeat
        gave the same return, and the final (wrapped) angle and velocity.
    """
    import numpy as np

    from envs.pendulum_swingup import wrap_angle

    make_act()(sw.hanging)  # one untimed decision: one-off costs (lazy init, allocator) stay out
    times: list[float] = []
    returns: list[float] = []
    x = sw.hanging
    for _ in range(episodes):
        t, ret, x = _closed_loop(make_act(), sw, steps)
        times += t
        returns.append(ret)
    ms = 1e3 * np.asarray(times)
    angle, velocity = float(wrap_angle(x[0])), float(x[1])
    return {
        "steps": steps,
        "episodes": episodes,
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "mean_ms": float(ms.mean()),
        "return": returns[0],
        "deterministic": max(returns) == min(returns),
        "final_angle": angle,
        "final_velocity": velocity,
        "upright_at_end": abs(angle) < 0.1 and abs(velocity) < 0.5,
    }


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


def bench_envs(opts: Opts) -> list[Row]:
    """Env steps per second of a single env with random actions (reset when an episode ends)."""
    import gymnasium as gym

    import envs  # noqa: F401

    rows = []
    for env_id, kwargs in (
        ("mbrl/PendulumSwingUp-v0", {}),
        ("mbrl/PendulumSwingUp-v0", {"obs": "angle"}),
        ("mbrl/LinearQuadratic-v0", {}),
        ("Pendulum-v1", {}),
    ):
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

            stats = _episodes(make_act, sw, steps, opts.episodes)
            rows.append({
                "planner": "ilqr", "horizon": HORIZON, "max_iterations": iterations,
                "final_gains": final_gains, **stats, "target_median_ms": TARGET_MS,
                "meets_target": stats["median_ms"] <= TARGET_MS,
            })
    return rows


def bench_ilqr_batch(opts: Opts) -> list[Row]:
    """256 independent pendulum iLQR problems: one batched call vs one call per problem.

    Random start states (``phi ~ U(-pi, pi)``, ``phi_dot ~ U(-2, 2)``, seed 0), horizon 30, zero
    initial actions, a fixed 10 iterations (tolerance 1e-300). Every problem of the batched call
    runs every iteration; ``sequential_iterations_*`` shows whether a single call stopped earlier
    (which would favour the sequential side). ``max_rel_cost_diff`` checks that both give the same
    plans.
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
    t_batch = _median_time(lambda: ilqr(sw.dynamics, sw.cost, x0, U0, config=cfg), opts.repeats, warmup=False)

    seq_repeats = opts.episodes  # at most 3: one sequential pass is N full solves
    singles: list[Any] = []

    def sequential() -> None:
        singles[:] = [ilqr(sw.dynamics, sw.cost, x0[i], U0[i], config=cfg) for i in range(N)]

    t_seq = _median_time(sequential, seq_repeats, warmup=False)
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


def bench_cem_mpc(opts: Opts) -> list[Row]:
    """Sampling-based MPC on the swing-up (true model, horizon 30, warm start by shifting).

    CEM with population 500 and 3 iterations (50 elites), iCEM with population 300 (its defaults
    otherwise: 3 iterations, 10 elites, coloured noise beta 2, 30 % kept elites) and MPPI with
    K=1000 samples (1 iteration, sigma 1, lambda 1), side by side: decision time and the return of
    one 200-step episode. One seeded generator per episode feeds all of a planner's noise.
    """
    import torch

    from mbrl_agents.control import CEMConfig, ICEMConfig, MPPIConfig, cem, icem, mppi
    from mbrl_agents.control.mpc import MPC, MPCConfig

    sw = swing_up()
    steps = opts.size(EPISODE_STEPS, 10)
    p_cem, p_icem, p_mppi = opts.size(500, 50), opts.size(300, 30), opts.size(1000, 100)
    bounds = {"u_min": -U_MAX, "u_max": U_MAX}
    planners: list[tuple[str, Callable[..., Any], Any, float | None]] = [
        ("cem", cem, CEMConfig(population=p_cem, num_elites=min(50, p_cem // 5), iterations=3, **bounds),
         TARGET_MS),
        ("icem", icem, ICEMConfig(population=p_icem, iterations=3, **bounds), None),
        ("mppi", mppi, MPPIConfig(population=p_mppi, iterations=1, **bounds), None),
    ]
    rows = []
    for name, fn, cfg, target in planners:

        def make_act(fn: Callable[..., Any] = fn, cfg: Any = cfg) -> Act:
            gen = torch.Generator().manual_seed(0)

            def planner(x: Tensor, U0: Tensor) -> Any:
                return fn(sw.dynamics, sw.cost, x, U0, cfg, generator=gen)

            return MPC(planner, 1, MPCConfig(horizon=HORIZON), -U_MAX, U_MAX, sw.state_diff).act

        stats = _episodes(make_act, sw, steps, opts.episodes)
        row: Row = {"planner": name, "population": cfg.population, "iterations": cfg.iterations,
                    "horizon": HORIZON, **stats}
        if target is not None:
            row.update(target_median_ms=target, meets_target=stats["median_ms"] <= target)
        rows.append(row)
    return rows


def _linear_fit(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float]:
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
    """Median wall time of one ``ilqr`` call divided by the iterations it ran (ms), and those."""
    from mbrl_agents.control import ilqr

    iterations = ilqr(dynamics, cost, x0, U0, config=cfg).iterations  # also the warm-up
    t = _median_time(lambda: ilqr(dynamics, cost, x0, U0, config=cfg), repeats, warmup=False)
    return 1e3 * t / iterations, iterations


def _plot(path: Path, x: list[float], y: list[float], xlabel: str, title: str, fit: str | None,
          loglog: bool) -> None:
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
    slope, intercept, r2 = _linear_fit(horizons, h_ms)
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
    exponent, _, r2_log = _linear_fit([math.log(dims[i]) for i in idx], [math.log(n_ms[i]) for i in idx])
    rows.append({"sweep": "state_dim_fit", "model": "log ms = c + exponent * log n",
                 "fit_n": ",".join(str(dims[i]) for i in idx), "exponent": exponent, "r2": r2_log})

    _plot(opts.out / "ilqr_vs_horizon.png", horizons, h_ms, "horizon T (steps)",
          f"iLQR on the pendulum swing-up (n=2, m=1), {iterations} iterations",
          f"fit {intercept:.2f} + {slope:.3f} T ms (R^2 = {r2:.3f})", loglog=False)
    _plot(opts.out / "ilqr_vs_state_dim.png", dims, n_ms, "state dimension n (m = max(1, n/4))",
          f"iLQR on random LQ systems, T={HORIZON}", None, loglog=True)
    return rows


def _peer_pytorch_mppi(opts: Opts, sw: SwingUp) -> list[Row]:
    """pytorch-mppi's ``MPPI`` vs our ``mppi`` in MPC on the swing-up, at equal samples."""
    import torch

    from mbrl_agents.control import MPPIConfig, mppi
    from mbrl_agents.control.mpc import MPC, MPCConfig

    try:
        from pytorch_mppi import MPPI
    except ImportError:
        return [{"peer": "pytorch-mppi", "status": INSTALL_HINT}]

    steps, K = opts.size(EPISODE_STEPS, 10), opts.size(1000, 100)
    version = _version("pytorch-mppi")
    rows: list[Row] = []
    seeds = range(opts.size(5, 2))
    for lam in (1.0, 0.1):

        def make_theirs(lam: float = lam, seed: int = 0) -> Act:
            torch.manual_seed(seed)  # pytorch-mppi draws its noise from torch's global generator
            ctrl = MPPI(
                sw.dynamics, sw.cost, 2, torch.tensor([[1.0]], dtype=torch.float64), num_samples=K,
                horizon=HORIZON, lambda_=lam, u_min=torch.tensor([-U_MAX], dtype=torch.float64),
                u_max=torch.tensor([U_MAX], dtype=torch.float64),
                U_init=torch.zeros(HORIZON, 1, dtype=torch.float64),
            )
            return ctrl.command

        def make_ours(lam: float = lam, seed: int = 0) -> Act:
            gen = torch.Generator().manual_seed(seed)
            cfg = MPPIConfig(
                population=K, iterations=1, noise_sigma=1.0, lambda_=lam, u_min=-U_MAX, u_max=U_MAX
            )

            def planner(x: Tensor, U0: Tensor) -> Any:
                return mppi(sw.dynamics, sw.cost, x, U0, cfg, generator=gen)

            return MPC(planner, 1, MPCConfig(horizon=HORIZON), -U_MAX, U_MAX, sw.state_diff).act

        common = {"K": K, "T": HORIZON, "noise_sigma": 1.0, "lambda": lam}
        for peer, name, make in (("pytorch-mppi", "pytorch_mppi.MPPI", make_theirs),
                                    ("mbrl_agents (ours)", "mbrl_agents.control.mppi", make_ours)):
            # one episode's return depends on the noise draws: the mean over seeded episodes too
            per_seed = [_closed_loop(make(seed=s), sw, steps)[1] for s in seeds]
            row: Row = {"peer": peer, "planner": name, **common,
                        **_episodes(make, sw, steps, opts.episodes), "seed_returns": per_seed,
                        "return_mean_seeds": statistics.mean(per_seed), "status": "ok"}
            if peer == "pytorch-mppi":
                row.update(version=version, note="cost on the state after each step, plus its lambda * "
                                                 "U^T Sigma^-1 eps control-cost term; plan shifted before "
                                                 "each decision")
            rows.append(row)
    return rows


def _peer_mpc_pytorch(opts: Opts, sw: SwingUp) -> list[Row]:
    """mpc.pytorch's box-DDP vs our iLQR on one open-loop swing-up: time to reach our cost.

    Both minimise ``sum_{t<T} c(x_t, u_t) + c_x(x_T)`` from hanging with zero initial actions:
    mpc.pytorch's horizon counts states, so it gets ``T + 1`` steps whose last action only adds
    ``0.2 u^2`` (optimal at 0), which is our problem with the state part of the cost at ``x_T``.
    Every plan is scored by rolling its first ``T`` actions out with our code. Target: our
    converged cost (tolerance 1e-9) plus 0.1 %; our time is that of a call with just enough
    iterations, theirs that of the smallest ``lqr_iter`` (from ours upwards, x1.5 per try) that
    gets there.
    """
    import torch

    from mbrl_agents.control import ILQRConfig, ilqr, linearize, rollout, trajectory_cost

    try:
        from mpc import mpc as mpc_lib
    except ImportError:
        return [{"peer": "mpc", "status": "not installed: pip install --no-deps mpc (see setup.cfg [bench])"}]

    T = opts.size(100, 20)
    x0 = sw.hanging
    U0 = torch.zeros(T, 1, dtype=torch.float64)
    repeats = opts.episodes  # at most 3: one mpc.pytorch solve takes seconds

    def score(U: Tensor) -> float:
        return float(trajectory_cost(sw.cost, rollout(sw.dynamics, x0, U), U, sw.final_cost))

    def ours(iterations: int, tol: float) -> Any:
        cfg = ILQRConfig(u_min=-U_MAX, u_max=U_MAX, max_iterations=iterations, tol=tol)
        return ilqr(sw.dynamics, sw.cost, x0, U0, config=cfg, final_cost=sw.final_cost)

    ref = ours(opts.size(300, 50), 1e-9)
    j_ref = float(ref.cost)
    target = j_ref + 1e-3 * abs(j_ref)
    history = [float(h) for h in ref.info["cost_history"]]
    k_ours = max(1, next(i for i, h in enumerate(history) if h <= target))
    t_ours = _median_time(lambda: ours(k_ours, 1e-9), opts.repeats)
    rows: list[Row] = [{
        "peer": "mbrl_agents (ours)", "planner": "mbrl_agents.control.ilqr", "T": T,
        "iterations": k_ours, "time_s": t_ours, "cost": score(ours(k_ours, 1e-9).U),
        "converged_cost": j_ref, "converged_iterations": ref.iterations, "target_cost": target,
        "status": "ok",
    }]

    class Dynamics(torch.nn.Module):
        """The pendulum in mpc.pytorch's form, with batched Jacobians for ``GradMethods.ANALYTIC``."""

        def forward(self, x: Tensor, u: Tensor) -> Tensor:
            return sw.dynamics(x, u)

        def grad_input(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
            lin = linearize(sw.dynamics, x.detach(), u.detach())
            return lin.A, lin.B

    class Cost(torch.nn.Module):
        """Our step cost of ``tau = [x, u]``."""

        def forward(self, tau: Tensor) -> Tensor:
            return sw.cost(tau[..., :2], tau[..., 2:])

    def theirs(lqr_iter: int, method: Any) -> float:
        ctrl = mpc_lib.MPC(
            2, 1, T + 1, u_lower=-U_MAX, u_upper=U_MAX, lqr_iter=lqr_iter, grad_method=method,
            exit_unconverged=False, detach_unconverged=False, backprop=False, verbose=-1, n_batch=1,
            u_init=torch.zeros(T + 1, 1, 1, dtype=torch.float64),
        )
        _, U, _ = ctrl(x0[None], Cost(), Dynamics())
        return score(U[:T, 0, :].detach())

    version = _version("mpc")
    for method_name, what in (("AUTO_DIFF", "autograd per time step (their default path)"),
                              ("ANALYTIC", "grad_input = our batched autograd Jacobians")):
        try:
            method = getattr(mpc_lib.GradMethods, method_name)
            lqr_iter, cap = k_ours, opts.size(3 * k_ours + 10, 2 * k_ours)
            while True:
                cost, first = _timed(theirs, lqr_iter, method)
                if cost <= target or lqr_iter >= cap:
                    break
                lqr_iter = min(cap, math.ceil(1.5 * lqr_iter))
            t = statistics.median([first] + [_timed(theirs, lqr_iter, method)[1] for _ in range(repeats - 1)])
            rows.append({
                "peer": "mpc", "version": version, "planner": "mpc.MPC (box-DDP)", "grad_method": method_name,
                "derivatives": what, "T": T + 1, "lqr_iter": lqr_iter, "time_s": t, "cost": cost,
                "target_cost": target, "reached_target": cost <= target, "time_vs_ours": t / t_ours,
                "status": "ok",
            })
        except Exception as exc:  # a peer that breaks on this torch is a result, not a crash
            rows.append({"peer": "mpc", "version": version, "grad_method": method_name,
                         "status": f"error: {type(exc).__name__}: {exc}"})
    return rows


def bench_peers(opts: Opts) -> list[Row]:
    """Optional peers next to our planners (each row says when a peer is not installed)."""
    sw = swing_up()
    return _peer_pytorch_mppi(opts, sw) + _peer_mpc_pytorch(opts, sw)


# --------------------------------------------------------------------------------------------
# Learned models
# --------------------------------------------------------------------------------------------


def _pendulum_transitions(steps: int, seed: int, episode_len: int = 100) -> Any:
    """Random torques in ``[-3, 3]`` on the swing-up's true dynamics, ``obs="angle"`` (wrapped angle).

    Like ``tests/test_models_ensemble.py``'s ``_collect``: every episode starts from a uniformly
    random state (angle in ``[-pi, pi)``, velocity in ``[-8, 8]``); all episodes step in one batch.
    """
    import torch

    from envs.pendulum_swingup import dynamics, wrap_angle
    from mbrl_agents.models import Transitions

    g = torch.Generator().manual_seed(seed)
    episodes = math.ceil(steps / episode_len)
    x = torch.stack((torch.rand(episodes, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi,
                     torch.rand(episodes, generator=g, dtype=torch.float64) * 16 - 8), -1)
    obs_l, act_l, nxt_l = [], [], []
    for _ in range(episode_len):
        u = (torch.rand(episodes, 1, generator=g, dtype=torch.float64) * 2 - 1) * U_MAX
        nxt = dynamics(x, u)
        obs_l.append(torch.stack((wrap_angle(x[:, 0]), x[:, 1]), -1))
        act_l.append(u)
        nxt_l.append(torch.stack((wrap_angle(nxt[:, 0]), nxt[:, 1]), -1))
        x = nxt
    obs, act, nxt = (torch.stack(t, 1).reshape(-1, t[0].shape[-1])[:steps] for t in (obs_l, act_l, nxt_l))
    N = obs.shape[0]
    return Transitions(obs, act, nxt, torch.zeros(N, dtype=torch.float64), torch.zeros(N, dtype=torch.bool))


def _step_floor_ms(members: int, widths: Sequence[int], batch: int, repeats: int) -> tuple[float, float]:
    """Median ms of one training step's matrix products and of its (fused) Adam update.

    The products are the ones of :meth:`GaussianEnsemble.fit` for ``members`` stacked MLPs of
    these layer widths on ``batch`` rows each: per layer the forward ``baddbmm``, and the backward
    products for the input (not for the first layer) and the weight gradients. Adam: one
    ``step`` over parameters of the ensemble's shapes, with weight decay on the weights as in the
    fit. Neither depends on the data.
    """
    import torch

    g = torch.Generator().manual_seed(0)
    layers = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=False)):
        h, w = torch.randn(members, batch, a, generator=g), torch.randn(members, a, b, generator=g)
        bias, grad = torch.randn(members, 1, b, generator=g), torch.randn(members, batch, b, generator=g)
        layers.append((i, h, w, bias, grad))

    def products() -> None:
        for i, h, w, b, grad in layers:
            torch.baddbmm(b, h, w)
            torch.bmm(h.transpose(1, 2), grad)  # dW
            if i > 0:
                torch.bmm(grad, w.transpose(1, 2))  # dh

    weights = [torch.nn.Parameter(w.clone()) for _, _, w, _, _ in layers]
    others = [torch.nn.Parameter(b.clone()) for _, _, _, b, _ in layers]
    others += [torch.nn.Parameter(torch.zeros(members, 1, widths[-1] // 2)) for _ in range(2)]
    for prm in weights + others:
        prm.grad = torch.randn_like(prm)
    groups = [{"params": weights, "weight_decay": 1e-5}, {"params": others, "weight_decay": 0.0}]
    opt = torch.optim.Adam(groups, lr=1e-3, fused=True)

    def per_call(fn: Callable[[], Any], calls: int = 20) -> float:
        def block() -> None:
            for _ in range(calls):
                fn()
        return 1e3 * _median_time(block, repeats) / calls

    return per_call(products), per_call(opt.step)


def bench_models_ensemble(opts: Opts) -> list[Row]:
    """The probabilistic ensemble: batched fit and prediction, accuracy on the pendulum.

    Fit: E=5 members of 4 x 200 SiLU on 10,000 pendulum transitions, 50 epochs (patience 10**6,
    so every epoch runs), in one batched ``fit``, vs the same 5 networks (seeds 0..4) fitted one
    after another as single-member ensembles; target speedup >= 3. Both at batch size 256 (our
    default) and 32 (PETS', 10 epochs); each row states the matmul GFLOP/s reached and the ceiling: the
    speed-up a batched fit running at the measured single-core matmul peak would have. A
    ``fit_step`` row per batch size bounds the speed-up from measurements (``_step_floor_ms``):
    one batched step costs at least its matrix products, its Adam update and the fixed per-step
    cost that a single member's step pays too (its time minus its own products and update), so
    the speed-up is at most ``E t_single / (products + adam + fixed)``. Predict:
    member-predictions per second of ``predict_members`` on a ``(500, 20)`` batch (E x 10,000
    per call). Accuracy (the tests' small config: E=3, 64 x 64, 2,000 transitions, 60 epochs):
    held-out one-step RMSE over each dim's std and z-score variance (from the fit metrics), and
    the 30-step open-loop error of the mean prediction from 50 fresh random start states under
    random torques, against the true dynamics (angle differences wrapped): per start, the RMSE
    over the 30 steps; then the mean over starts.
    """
    import torch

    from envs.pendulum_swingup import dynamics, wrap_angle
    from mbrl_agents.models import EnsembleConfig, GaussianEnsemble

    rows: list[Row] = []
    E, hidden = 5, opts.size((200, 200, 200, 200), (32, 32))
    N, epochs = opts.size(10_000, 1_000), opts.size(50, 2)
    data = _pendulum_transitions(N, seed=0)
    peak = _peak_gflops(opts.quick)
    model: Any = None
    # our default batch size, then PETS' (and the agents'), with a fifth of the epochs: its steps
    # are 8x as many and the time per epoch (so the speed-up) does not depend on the epoch count
    for batch_size, n_epochs in ((256, epochs), (32, max(1, epochs // 5))):
        cfg = EnsembleConfig(members=E, hidden=hidden, epochs=n_epochs, patience=10**6, angle_dims=(0,),
                             device="cpu", batch_size=batch_size)
        for warm in (cfg, dataclasses.replace(cfg, members=1)):  # untimed: first-call costs
            GaussianEnsemble(2, 1, dataclasses.replace(warm, epochs=1)).fit(data)
        fitted = GaussianEnsemble(2, 1, cfg)
        metrics, fit_s = _timed(fitted.fit, data)
        model = model or fitted
        seq_s = 0.0
        for seed in range(E):
            single = GaussianEnsemble(2, 1, dataclasses.replace(cfg, members=1, seed=seed))
            _, t = _timed(single.fit, data)
            seq_s += t
        # matmul work: forward + backward (~3 forwards) per training row and member, one forward
        # per held-out row and member after every epoch
        widths = [fitted.transform.input_dim, *hidden, 4]
        rows_per_epoch = 3 * metrics["n_train"] + metrics["n_holdout"]
        flops = metrics["epochs"] * E * rows_per_epoch * _mlp_flops(widths)
        speedup = seq_s / fit_s
        rows.append({"part": "fit", "members": E, "hidden": "x".join(map(str, hidden)), "transitions": N,
                     "batch_size": batch_size, "epochs": int(metrics["epochs"]), "fit_s": fit_s,
                     "sequential_s": seq_s, "speedup": speedup, "flops": flops,
                     "gflops_per_s": flops / fit_s / 1e9, "sequential_gflops_per_s": flops / seq_s / 1e9,
                     "peak_gflops": peak,
                     # the speed-up if the batched fit ran at the measured matmul peak
                     "ceiling_speedup": seq_s / (flops / (peak * 1e9)),
                     "target_speedup": 3.0, "meets_target": speedup >= 3.0})
        # A measured bound on the speed-up: a batched step costs at least its products and its
        # Adam update plus the fixed per-step cost (Python, autograd, small ops), which a single
        # member's step also pays: that is at least its time minus its own products and update.
        steps = metrics["epochs"] * math.ceil(metrics["n_train"] / batch_size)
        t_batched, t_single = 1e3 * fit_s / steps, 1e3 * seq_s / E / steps
        g_e, a_e = _step_floor_ms(E, widths, batch_size, max(opts.repeats, 5))
        g_1, a_1 = _step_floor_ms(1, widths, batch_size, max(opts.repeats, 5))
        fixed = max(t_single - g_1 - a_1, 0.0)
        rows.append({"part": "fit_step", "members": E, "batch_size": batch_size, "step_ms": t_batched,
                     "single_step_ms": t_single, "products_ms": g_e, "single_products_ms": g_1,
                     "adam_ms": a_e, "single_adam_ms": a_1, "single_fixed_ms": fixed,
                     "speedup_bound": E * t_single / (g_e + a_e + fixed)})

    g = torch.Generator().manual_seed(1)
    xb = torch.stack((torch.rand(500, 20, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi,
                      torch.rand(500, 20, generator=g, dtype=torch.float64) * 16 - 8), -1)
    ub = (torch.rand(500, 20, 1, generator=g, dtype=torch.float64) * 2 - 1) * U_MAX
    with torch.no_grad():
        t = _median_time(lambda: model.predict_members(xb, ub), max(opts.repeats, 3))
    rows.append({"part": "predict_members", "members": E, "batch": "500x20", "ms_per_call": 1e3 * t,
                 "member_predictions_per_s": E * 500 * 20 / t})

    acc_cfg = EnsembleConfig(members=3, hidden=(64, 64), epochs=opts.size(60, 5), batch_size=64,
                             patience=10, angle_dims=(0,), device="cpu")
    n_acc = opts.size(2_000, 500)
    acc = GaussianEnsemble(2, 1, acc_cfg)
    m = acc.fit(_pendulum_transitions(n_acc, seed=2))
    T, starts = 30, 50
    g = torch.Generator().manual_seed(3)
    x_true = torch.stack((torch.rand(starts, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi,
                          torch.rand(starts, generator=g, dtype=torch.float64) * 16 - 8), -1)
    U = (torch.rand(T, starts, 1, generator=g, dtype=torch.float64) * 2 - 1) * U_MAX
    x_pred = x_true.clone()
    sq = torch.zeros(starts, 2, dtype=torch.float64)
    with torch.no_grad():
        for t_ in range(T):
            x_true = dynamics(x_true, U[t_])
            x_pred, _ = acc.predict(x_pred, U[t_])
            d = x_pred - x_true
            sq += torch.stack((wrap_angle(d[:, 0]), d[:, 1]), -1) ** 2
    traj_rmse = (sq / T).sqrt().mean(0)  # mean over starts of each start's RMSE over the T steps
    rows.append({"part": "accuracy", "config": f"small (E=3, 64x64, {n_acc} transitions, "
                                               f"{acc_cfg.epochs} epochs)",
                 "epochs": int(m["epochs"]),
                 "holdout_rmse_frac_angle": m["holdout_rmse_frac_0"],
                 "holdout_rmse_frac_velocity": m["holdout_rmse_frac_1"],
                 "holdout_z_var_angle": m["holdout_z_var_0"], "holdout_z_var_velocity": m["holdout_z_var_1"],
                 "rollout_steps": T, "rollout_starts": starts,
                 "rollout_rmse_angle": float(traj_rmse[0]), "rollout_rmse_velocity": float(traj_rmse[1])})
    return rows


def _gp_data(N: int, D: int, E: int, seed: int) -> tuple[Tensor, Tensor]:
    """Seeded smooth regression data: ``X ~ U[-2, 2]^D``, ``Y = 0.1 sin(X A) + noise (std 0.01)``."""
    import torch

    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, D, generator=g, dtype=torch.float64) * 4 - 2
    A = torch.randn(D, E, generator=g, dtype=torch.float64) / math.sqrt(D)
    Y = 0.1 * torch.sin(X @ A) + 0.01 * torch.randn(N, E, generator=g, dtype=torch.float64)
    return X, Y


GP_EXACT_LIMIT_S = 10.0
"""Exact fit-vs-N: N=5000 is timed only if one iteration at N=2000 takes less than this."""


def _gp_iteration_s(X: Tensor, Y: Tensor, config: Any, repeats: int) -> float:
    """Median wall time (s) of one optimiser iteration's work at the initial hyper-parameters: the
    log marginal likelihood (VFE bound when sparse) and its gradient, as in ``GaussianProcess.fit``."""
    from mbrl_agents.models import GaussianProcess

    gp = GaussianProcess(config)
    gp.set_data(X, Y)
    params = [p.detach().clone().requires_grad_(True) for p in gp.parameters()]
    gp.log_lengthscales, gp.log_signal_var, gp.log_noise_var = params
    N = X.shape[0]

    def step() -> None:
        for p in params:
            p.grad = None
        (-gp.log_marginal_likelihood() / N).backward()

    return _median_time(step, repeats, warmup=False)


def _gpytorch_side_by_side(opts: Opts, X: Tensor, Y: Tensor, ours: Any, Xt: Tensor, iterations: int,
                           ours_fit_s: float, ours_predict_ms: float) -> Row:
    """GPyTorch on the same data with the same model and optimiser budget as our fit row.

    Model: a batch of ``E`` independent exact GPs (``batch_shape=[E]``), zero mean,
    ``ScaleKernel(RBFKernel(ard_num_dims=D))``, ``GaussianLikelihood`` with the noise floor of
    ours (``GreaterThan(1e-6)``; GPyTorch's default is ``1e-4``), float64, started from our initial
    hyper-parameters (data scale), fitted with ``torch.optim.LBFGS(lr=1, max_iter=iterations,
    line_search_fn="strong_wolfe")`` on the summed ``ExactMarginalLogLikelihood`` (per point, as
    ours). Reported: fit time (median over up to 3 fits, after an untimed warm-up fit), the final
    log marginal likelihood per point evaluated by our exact formula at GPyTorch's hyper-parameters
    (GPyTorch's own value alongside), predict time (mean and variance at ``Xt``, eval mode,
    median), and the max |mean difference| to ours, as fitted and at identical hyper-parameters.
    """
    import torch

    from mbrl_agents.models import GaussianProcess

    try:
        import gpytorch
    except ImportError:
        return {"part": "fit", "kind": "gpytorch", "status": "not installed: pip install gpytorch"}

    N, D = X.shape
    E = Y.shape[1]
    batch = torch.Size([E])
    init = GaussianProcess(ours.config)
    init.set_data(X, Y)  # our initial hyper-parameters

    class BatchGP(gpytorch.models.ExactGP):  # type: ignore[misc]
        def __init__(self, x: Tensor, y: Tensor, likelihood: Any) -> None:
            super().__init__(x, y, likelihood)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[-1], batch_shape=batch), batch_shape=batch)

        def forward(self, x: Tensor) -> Any:
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def fit(x: Tensor, y: Tensor, iters: int) -> tuple[Any, Any, int]:
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=batch, noise_constraint=gpytorch.constraints.GreaterThan(ours.config.noise_floor),
        ).double()
        model = BatchGP(x, y.T.contiguous(), likelihood).double()
        start = GaussianProcess(ours.config)
        start.set_data(x, y)
        model.covar_module.base_kernel.lengthscale = start.lengthscales.detach()[:, None, :]
        model.covar_module.outputscale = start.signal_var.detach()
        likelihood.noise = start.noise_var.detach()[:, None]
        model.train()
        likelihood.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")
        evals = [0]

        def closure() -> Tensor:
            evals[0] += 1
            opt.zero_grad()
            loss = -mll(model(x), y.T).sum()
            loss.backward()
            return loss

        opt.step(closure)  # type: ignore[arg-type]
        return model, likelihood, evals[0]

    fit(X[:20], Y[:20], 2)  # warm-up: GPyTorch's one-time lazy set-up, not timed
    fits = [_timed(fit, X, Y, iterations) for _ in range(max(1, min(opts.repeats, 3)))]
    fit_s = statistics.median(t for _, t in fits)
    model, likelihood, evals = fits[-1][0]
    with torch.no_grad():
        ls = model.covar_module.base_kernel.lengthscale[:, 0, :]
        same = GaussianProcess(ours.config)
        same.set_data(X, Y)
        same.set_hyperparameters(ls, model.covar_module.outputscale, likelihood.noise[:, 0])
        lml = float(same.log_marginal_likelihood()) / N
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        own_lml = float(mll(model(X), Y.T).sum())
        model.eval()
        likelihood.eval()

        def predict() -> tuple[Tensor, Tensor]:
            out = likelihood(model(Xt))
            return out.mean.T, out.variance.T

        predict_s = _median_time(predict, max(opts.repeats, 5))
        mean, _ = predict()
        diff_fitted = float((mean - ours.predict(Xt)[0]).abs().max())
        diff_same = float((mean - same.predict(Xt)[0]).abs().max())
    return {"part": "fit", "kind": "gpytorch", "N": N, "D": D, "E": E, "optimizer": "lbfgs",
            "iterations": iterations, "evaluations": evals, "fit_s": fit_s, "log_ml_per_point": lml,
            "gpytorch_mll_per_point": own_lml, "predict_points": Xt.shape[0], "predict_ms": 1e3 * predict_s,
            "max_abs_mean_diff": diff_fitted, "max_abs_mean_diff_same_hypers": diff_same,
            "fit_vs_ours": fit_s / ours_fit_s, "predict_vs_ours": 1e3 * predict_s / ours_predict_ms,
            "version": _version("gpytorch"), "status": "ok"}


def bench_models_gp(opts: Opts) -> list[Row]:
    """The GP: fit, moment matching, a propagated trajectory with its gradient, fit time vs N.

    Data: ``_gp_data`` with 5 inputs (4 "state" + 1 "action") and 4 outputs (deltas). Fit: N=300,
    L-BFGS (default 100 iterations), target <= 2 s: the median over repeated fits, after one
    untimed warm-up fit that pays the process's one-time costs (``torch.optim`` imports
    ``torch._dynamo`` on first use, ~1.7 s); the first, cold, fit is recorded as ``cold_fit_s``.
    GPyTorch side by side (same data, model and optimiser budget; see ``_gpytorch_side_by_side``),
    if installed. One moment-matching step on ``N(mu, Sigma)`` (D=5), target <= 2 ms.
    Trajectory: 40 steps of ``x_{t+1} = x_t + delta`` with ``delta`` moment matched from the joint
    Gaussian of ``(x, u = K x)``, fixed linear ``K (1, 4)``; the cost is the sum of ``E|x_t|^2``;
    timed forward plus ``backward`` w.r.t. ``K``, target <= 0.2 s. Fit vs N: Adam, 50 iterations,
    exact (N = 100, 300, 1000 fitted; 2000 and 5000 timed per iteration, their 50-iteration fit
    time projected; 5000 only if an iteration at 2000 takes < ``GP_EXACT_LIMIT_S``) and sparse VFE
    (N = 100 ... 5000, M = 200, fitted); plot ``gp_fit_vs_n.png``. The three target rows record
    the 1-minute load average when they were measured (``load_1min``): on a shared machine the
    timings move with it.
    """
    import torch

    from mbrl_agents.models import GaussianProcess, GPConfig, moment_match

    rows: list[Row] = []
    D, E, n_state = 5, 4, 4
    X, Y = _gp_data(opts.size(300, 100), D, E, seed=0)
    Xt, _ = _gp_data(opts.size(1000, 200), D, E, seed=7)
    config = GPConfig(iterations=opts.size(100, 20))
    gp = GaussianProcess(config)
    fit_info, cold_s = _timed(gp.fit, X, Y)
    fits = [_timed(GaussianProcess(config).fit, X, Y) for _ in range(opts.repeats)]
    fit_s = statistics.median(t for _, t in fits)
    with torch.no_grad():
        predict_s = _median_time(lambda: gp.predict(Xt), max(opts.repeats, 5))
    rows.append({"part": "fit", "kind": "ours", "N": X.shape[0], "D": D, "E": E, "optimizer": "lbfgs",
                 "iterations": config.iterations, "evaluations": int(fit_info["evaluations"]), "fit_s": fit_s,
                 "cold_fit_s": cold_s, "log_ml_after": fit_info["log_ml_after"],
                 "log_ml_per_point": fit_info["log_ml_after"] / X.shape[0], "predict_points": Xt.shape[0],
                 "predict_ms": 1e3 * predict_s, "load_1min": os.getloadavg()[0], "target_s": 2.0,
                 "meets_target": fit_s <= 2.0})
    rows.append(_gpytorch_side_by_side(opts, X, Y, gp, Xt, config.iterations, fit_s, 1e3 * predict_s))

    g = torch.Generator().manual_seed(1)
    mu = 0.5 * torch.randn(D, generator=g, dtype=torch.float64)
    Lm = 0.1 * torch.randn(D, D, generator=g, dtype=torch.float64)
    Sigma = Lm @ Lm.T + 1e-3 * torch.eye(D, dtype=torch.float64)
    gp.posterior()  # cached before timing
    with torch.no_grad():
        mm_s = _median_time(lambda: moment_match(gp, mu, Sigma), max(opts.repeats, 5) * 4)
    rows.append({"part": "moment_match", "N": X.shape[0], "D": D, "E": E, "ms": 1e3 * mm_s,
                 "load_1min": os.getloadavg()[0], "target_ms": 2.0, "meets_target": 1e3 * mm_s <= 2.0})

    steps = 40
    K0 = 0.1 * torch.randn(1, n_state, generator=g, dtype=torch.float64)
    x0 = 0.5 * torch.randn(n_state, generator=g, dtype=torch.float64)
    S0 = 1e-2 * torch.eye(n_state, dtype=torch.float64)

    def trajectory() -> tuple[float, float]:
        K = K0.clone().requires_grad_(True)
        m, S, cost = x0, S0, torch.zeros((), dtype=torch.float64)
        C = torch.cat((torch.eye(n_state, dtype=torch.float64), K), 0)  # (5, 4): (x, u) = C x
        for _ in range(steps):
            mj, Sj = C @ m, C @ S @ C.T
            dm, dS, io = moment_match(gp, mj, Sj)
            cxd = io[:n_state]  # Cov[x, delta]
            m = m + dm
            S = S + dS + cxd + cxd.T
            cost = cost + (m @ m) + torch.diagonal(S).sum()
        cost.backward()
        assert K.grad is not None
        return float(cost.detach()), float(K.grad.norm())

    cost, grad_norm = trajectory()
    traj_s = _median_time(trajectory, max(opts.repeats, 5), warmup=False)
    rows.append({"part": "trajectory_grad", "N": X.shape[0], "steps": steps, "seconds": traj_s,
                 "cost": cost, "grad_norm": grad_norm, "load_1min": os.getloadavg()[0], "target_s": 0.2,
                 "meets_target": traj_s <= 0.2})

    rows.extend(_gp_fit_vs_n(opts, D, E))
    return rows


def _gp_fit_vs_n(opts: Opts, D: int, E: int) -> list[Row]:
    """Fit time vs N, exact and sparse (Adam, fixed iteration count), with the plot; see
    :func:`bench_models_gp`."""
    from mbrl_agents.models import GaussianProcess, GPConfig

    iters = opts.size(50, 5)
    M = opts.size(200, 50)
    fitted = {"exact": opts.size([100, 300, 1000], [100, 300]),
              "sparse": opts.size([100, 300, 1000, 3000, 5000], [100, 300, 1000])}
    timed_only = opts.size([2000, 5000], [600, 1200])  # exact, per iteration; the last one gated
    rows: list[Row] = []
    curves: dict[str, dict[str, tuple[list[int], list[float]]]] = {}
    for kind, ns in fitted.items():
        xs, ys = [], []
        for n in ns:
            Xn, Yn = _gp_data(n, D, E, seed=n)
            cfg = GPConfig(optimizer="adam", iterations=iters, inducing_points=M,
                           max_points=10**9 if kind == "exact" else 1)
            info, t = _timed(GaussianProcess(cfg).fit, Xn, Yn)
            assert bool(info["sparse"]) == (kind == "sparse")
            xs.append(n)
            ys.append(t)
            rows.append({"part": "fit_vs_n", "kind": kind, "N": n, "M": M if kind == "sparse" else None,
                         "iterations": iters, "fit_s": t, "ms_per_iteration": 1e3 * t / iters,
                         "log_ml_per_point": info["log_ml_after"] / n, "status": "fitted"})
        curves[kind] = {"fitted": (xs, ys)}
    xs, ys = [], []
    cfg = GPConfig(optimizer="adam", iterations=iters, max_points=10**9)
    for i, n in enumerate(timed_only):
        last = rows[-1]  # the previous timed-only row when xs is not empty
        if xs and i == len(timed_only) - 1 and last["ms_per_iteration"] >= 1e3 * GP_EXACT_LIMIT_S:
            rows.append({"part": "fit_vs_n", "kind": "exact", "N": n, "iterations": iters,
                         "status": f"skipped: one iteration at N={last['N']} took "
                                   f"{last['ms_per_iteration'] / 1e3:.1f} s >= {GP_EXACT_LIMIT_S:g} s"})
            continue
        Xn, Yn = _gp_data(n, D, E, seed=n)
        per_iter = _gp_iteration_s(Xn, Yn, cfg, 1 if n >= 5000 else 2)
        xs.append(n)
        ys.append(per_iter * iters)
        rows.append({"part": "fit_vs_n", "kind": "exact", "N": n, "iterations": iters,
                     "ms_per_iteration": 1e3 * per_iter, "projected_fit_s": per_iter * iters,
                     "status": "timed per iteration (log ML + gradient); fit time projected"})
    curves["exact"]["projected"] = (xs, ys)
    _plot_fit_vs_n(opts.out / "gp_fit_vs_n.png", curves, iters, M)
    return rows


def _plot_fit_vs_n(path: Path, curves: dict[str, dict[str, tuple[list[int], list[float]]]], iters: int,
                   M: int) -> None:
    """Fit time vs N per kind: measured fits (filled, solid) and fit times projected from a
    measured iteration (open markers, dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for kind, parts in curves.items():
        label = kind if kind == "exact" else f"sparse VFE (M={M})"
        xs, ys = parts.get("fitted", ([], []))
        (line,) = ax.plot(xs, ys, "o-", label=f"{label}, fitted")
        px, py = parts.get("projected", ([], []))
        if px:
            ax.plot(xs[-1:] + px, ys[-1:] + py, "o--", mfc="none", color=line.get_color(),
                    label=f"{label}, {iters} x measured iteration")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training points N")
    ax.set_ylabel("fit time (s)")
    ax.set_title(f"GP fit (D=5, E=4), Adam {iters} iterations, 1 thread", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _peak_gflops(quick: bool) -> float:
    """Measured float32 matmul throughput of this core (GFLOP/s): the 'peak' for fractions."""
    import torch

    n = 256 if quick else 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = _median_time(lambda: a @ b, 3 if quick else 7)
    return 2 * n**3 / t / 1e9


def _mlp_flops(widths: Sequence[int]) -> int:
    """Multiply-adds x 2 of one row through an MLP with these layer widths (input ... output)."""
    return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=False))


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
    (warm-started); the median and 90th percentile are over those decisions. FLOPs per decision
    count the ensemble's matrix products (2 x multiply-adds) over every rollout row the planner
    evaluates (samples x particles x horizon, plus the returned plan's rollout); the fraction is
    of the measured single-core float32 matmul throughput. mbrl-lib's times are the ones measured
    on this machine and quoted in the issue (mbrl-lib is not installed here).
    """
    import gymnasium as gym

    import mbrl_agents  # noqa: F401
    from mbrl_agents.agents import ILQR, PETS

    peak = _peak_gflops(opts.quick)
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
                    "p90_ms": sorted(times)[int(0.9 * (len(times) - 1))]}
        if cfg["agent"] == "pets":
            # every model row (sample x particle x step) runs through one member's network
            flops = agent.policy.last_plan["model_rows"] * _mlp_flops(widths)
            row.update(planner=cfg["planner"], population=pop, particles=particles,
                       iterations=cfg["iterations"], flops_per_decision=float(flops),
                       gflops_per_s=flops / (row["median_ms"] / 1e3) / 1e9,
                       fraction_of_peak=flops / (row["median_ms"] / 1e3) / 1e9 / peak)
            if "mbrl_lib_s" in cfg:
                row["mbrl_lib_ms"] = 1e3 * cfg["mbrl_lib_s"][0]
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
            r["same_sizes_speedup_vs_mbrl_lib"] = r["mbrl_lib_ms"] / r["median_ms"]
    return rows


SECTIONS: dict[str, Callable[[Opts], list[Row]]] = {
    "envs": bench_envs,
    "ilqr_mpc": bench_ilqr_mpc,
    "ilqr_batch": bench_ilqr_batch,
    "cem_mpc": bench_cem_mpc,
    "ilqr_scaling": bench_ilqr_scaling,
    "peers": bench_peers,
    "models_ensemble": bench_models_ensemble,
    "models_gp": bench_models_gp,
    "agents": bench_agents,
}


def _cell(key: str, value: Any) -> str:
    if isinstance(value, float):
        return f"{key}={value:.4g}"
    return f"{key}={value}"


#: Per section, the row fields shown in the Markdown report (everything stays in the JSON).
REPORT_FIELDS: dict[str, tuple[str, ...]] = {
    "envs": ("env", "kwargs", "steps_per_s"),
    "ilqr_mpc": ("horizon", "max_iterations", "final_gains", "median_ms", "p90_ms", "return",
                 "target_median_ms", "meets_target"),
    "ilqr_batch": ("problems", "horizon", "iterations", "batched_s", "sequential_s", "speedup",
                   "target_speedup", "meets_target"),
    "cem_mpc": ("planner", "population", "iterations", "horizon", "median_ms", "p90_ms", "return",
                "target_median_ms", "meets_target"),
    "ilqr_scaling": ("sweep", "T", "n", "m", "ms_per_iteration", "slope_ms_per_step", "exponent", "r2"),
    "peers": ("peer", "planner", "K", "lambda", "T", "median_ms", "return", "return_mean_seeds", "time_s",
              "cost", "time_vs_ours", "status"),
    "models_ensemble": ("part", "config", "members", "hidden", "transitions", "batch_size", "epochs",
                        "fit_s", "sequential_s", "speedup", "gflops_per_s", "ceiling_speedup", "meets_target",
                        "member_predictions_per_s",
                        "holdout_rmse_frac_angle", "holdout_rmse_frac_velocity", "holdout_z_var_angle",
                        "holdout_z_var_velocity", "rollout_rmse_angle", "rollout_rmse_velocity"),
    "models_gp": ("part", "kind", "N", "M", "iterations", "evaluations", "fit_s", "cold_fit_s",
                  "projected_fit_s", "ms", "seconds", "ms_per_iteration", "log_ml_per_point", "predict_ms",
                  "max_abs_mean_diff", "max_abs_mean_diff_same_hypers", "fit_vs_ours", "load_1min",
                  "target_s", "target_ms", "meets_target", "status"),
    "agents": ("config", "agent", "planner", "population", "particles", "iterations", "horizon", "members",
               "hidden", "replan_every", "median_ms", "p90_ms", "replan_median_ms", "flops_per_decision",
               "gflops_per_s", "fraction_of_peak", "mbrl_lib_ms", "ours_default_speedup_vs_mbrl_lib",
               "same_sizes_speedup_vs_mbrl_lib", "target_median_ms", "meets_target"),
}


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:,.0f}"
    return str(value).replace("|", "/")


def report_markdown(out: Path) -> str:
    """A Markdown summary of every ``<section>.json`` in ``out`` (the README's benchmark table)."""
    parts = []
    for name, fields in REPORT_FIELDS.items():
        path = out / f"{name}.json"
        if not path.exists():
            continue
        record = json.loads(path.read_text())
        rows = record["rows"]
        cols = [f for f in fields if any(f in r for r in rows)]
        m = record["machine"]
        parts.append(f"**{name}** ({m['cpu_count']} cores, torch threads {m['torch_threads']}, "
                     f"{record['repeats']} repeats{', quick' if record.get('quick') else ''})\n")
        parts.append("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n")
        parts.extend("| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |\n" for r in rows)
        parts.append("\n")
    return "".join(parts)


def write_report(out: Path, readme: Path | None) -> str:
    """Writes ``out/README.md`` and, when given, the project README's ``results:bench`` block."""
    from mbrl_agents.results import replace_between_markers

    body = report_markdown(out)
    (out / "README.md").write_text(
        "# bench\n\nGenerated by `python scripts/bench.py` (medians; full rows in the JSON files, "
        "plots `ilqr_vs_horizon.png`, `ilqr_vs_state_dim.png`, `gp_fit_vs_n.png`).\n\n" + body
    )
    if readme is not None and readme.exists():
        try:
            readme.write_text(replace_between_markers(readme.read_text(), "results:bench", body))
        except ValueError:
            pass
    return body


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="*", choices=sorted(SECTIONS), default=None)
    p.add_argument("--repeats", type=int, default=None, help="timed repeats (default 5; 1 with --quick)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="shrink every size (smoke test, < 60 s)")
    p.add_argument("--out", default=str(ROOT / "results" / "bench"))
    p.add_argument("--report-only", action="store_true", help="only rebuild the Markdown report")
    p.add_argument("--readme", default=None,
                   help="README to update between results:bench markers (default: the project's, "
                        "unless --quick or a non-default --out)")
    args = p.parse_args(argv)
    out = Path(args.out)
    default_out = out.resolve() == (ROOT / "results" / "bench").resolve()
    readme = Path(args.readme) if args.readme else None
    if readme is None and default_out and not args.quick:
        readme = ROOT / "README.md"
    if args.report_only:
        print(write_report(out, readme))
        return 0
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    out.mkdir(parents=True, exist_ok=True)
    opts = Opts(repeats=max(1, repeats), quick=args.quick, out=out)
    for name in args.only or list(SECTIONS):
        start = time.perf_counter()
        rows = SECTIONS[name](opts)
        record = {"section": name, "machine": _machine(args.threads), "repeats": opts.repeats,
                  "quick": opts.quick, "seconds": time.perf_counter() - start, "rows": rows}
        (out / f"{name}.json").write_text(json.dumps(record, indent=2) + "\n")
        print(f"## {name}  (torch threads {torch.get_num_threads()}, {os.cpu_count()} cores, "
              f"{record['seconds']:.1f} s)")
        for row in rows:
            print("  " + "  ".join(_cell(k, v) for k, v in row.items()))
    write_report(out, readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
