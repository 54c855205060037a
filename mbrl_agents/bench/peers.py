"""Section ``peers``: pytorch-mppi's MPPI and mpc.pytorch's box-DDP next to our planners.

Every peer figure in the rows is measured by this section, on this machine, in the same process
as ours; a peer that is not installed gives a row whose ``status`` says so (``pip install -e
.[bench]``; mpc with ``pip install --no-deps mpc``, see setup.cfg).
"""

from __future__ import annotations

import math
import statistics
from typing import TYPE_CHECKING, Any

from mbrl_agents.bench.harness import INSTALL_HINT, Opts, Row, median_time, timed, version
from mbrl_agents.bench.problems import (
    EPISODE_STEPS,
    HORIZON,
    U_MAX,
    Act,
    SwingUp,
    closed_loop,
    episodes,
    swing_up,
)

if TYPE_CHECKING:
    from torch import Tensor

REPORT_FIELDS = ("peer", "planner", "K", "lambda", "T", "median_ms", "return", "return_mean_seeds", "time_s",
                 "cost", "time_vs_ours", "status")
"""Columns of the section's Markdown table."""


def _peer_pytorch_mppi(opts: Opts, sw: SwingUp) -> list[Row]:
    """pytorch-mppi's ``MPPI`` vs our ``mppi`` in MPC on the swing-up, at equal samples (K, T)."""
    import torch

    from mbrl_agents.control import MPPIConfig, mppi
    from mbrl_agents.control.mpc import MPC, MPCConfig

    try:
        from pytorch_mppi import MPPI
    except ImportError:
        return [{"peer": "pytorch-mppi", "status": INSTALL_HINT}]

    steps, K = opts.size(EPISODE_STEPS, 10), opts.size(1000, 100)
    peer_version = version("pytorch-mppi")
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
            per_seed = [closed_loop(make(seed=s), sw, steps)[1] for s in seeds]
            row: Row = {"peer": peer, "planner": name, **common,
                        **episodes(make, sw, steps, opts.episodes), "seed_returns": per_seed,
                        "return_mean_seeds": statistics.mean(per_seed), "status": "ok"}
            if peer == "pytorch-mppi":
                row.update(version=peer_version, note="cost on the state after each step, plus its lambda * "
                                                      "U^T Sigma^-1 eps control-cost term; plan shifted "
                                                      "before each decision")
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
    gets there. ``time_vs_ours`` thus compares equal problems solved to an equal cost.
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
    t_ours = median_time(lambda: ours(k_ours, 1e-9), opts.repeats)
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

    peer_version = version("mpc")
    for method_name, what in (("AUTO_DIFF", "autograd per time step (their default path)"),
                              ("ANALYTIC", "grad_input = our batched autograd Jacobians")):
        try:
            method = getattr(mpc_lib.GradMethods, method_name)
            lqr_iter, cap = k_ours, opts.size(3 * k_ours + 10, 2 * k_ours)
            while True:
                cost, first = timed(theirs, lqr_iter, method)
                if cost <= target or lqr_iter >= cap:
                    break
                lqr_iter = min(cap, math.ceil(1.5 * lqr_iter))
            t = statistics.median([first] + [timed(theirs, lqr_iter, method)[1] for _ in range(repeats - 1)])
            rows.append({
                "peer": "mpc", "version": peer_version, "planner": "mpc.MPC (box-DDP)",
                "grad_method": method_name, "derivatives": what, "T": T + 1, "lqr_iter": lqr_iter,
                "time_s": t, "cost": cost, "target_cost": target, "reached_target": cost <= target,
                "time_vs_ours": t / t_ours, "status": "ok",
            })
        except Exception as exc:  # a peer that breaks on this torch is a result, not a crash
            rows.append({"peer": "mpc", "version": peer_version, "grad_method": method_name,
                         "status": f"error: {type(exc).__name__}: {exc}"})
    return rows


def bench_peers(opts: Opts) -> list[Row]:
    """Optional peers next to our planners (each row says when a peer is not installed)."""
    sw = swing_up()
    return _peer_pytorch_mppi(opts, sw) + _peer_mpc_pytorch(opts, sw)
