"""Can PETS' planner balance ``InvertedDoublePendulum-v5`` at all? iCEM (and iLQR) planning on MuJoCo itself.

The planner is the library's :func:`~mbrl_agents.control.icem`, at the automatic PETS settings and
variations of them, but its dynamics are MuJoCo's own: a batch of full physics states stepped with
``mujoco.rollout`` (``frame_skip`` substeps per action), so the model is exact. The cost is the
env's reward written on the state (alive bonus 10 minus ``0.01 x_tip^2 + (y_tip - 2)^2`` minus
``1e-3 v1^2 + 5e-3 v2^2``), with a cost of 100 per step once the tip is at or below 1 m, the env's
termination. Each setting plans one episode of up to ``--steps`` steps from ``reset(seed=0)``.
For comparison, :func:`~mbrl_agents.control.ilqr` on the same exact dynamics (``--ilqr``; its
derivatives by central finite differences of the batched MuJoCo step, its cost the smooth part of
the one above: iLQR needs no termination penalty to keep the tip high), re-planned every step
from the shifted previous plan.

    OMP_NUM_THREADS=1 python scripts/idp_exact_mpc.py --out results/mujoco/idp_exact_mpc.json

Slow (0.3-2 s per decision): it is a diagnostic, not a benchmark.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout
from torch import Tensor

from mbrl_agents.control import ICEMConfig, ILQRConfig, icem, ilqr

#: (horizon, population, iterations, beta, init_std): the automatic PETS settings for IDP first
#: (horizon 15, population 100, 3 iterations, white noise, init_std half the half-width), then
#: one change at a time.
SETTINGS: tuple[tuple[int, int, int, float, float], ...] = (
    (15, 100, 3, 0.0, 0.5), (15, 100, 5, 0.0, 0.5), (15, 300, 3, 0.0, 0.5), (30, 100, 3, 0.0, 0.5),
    (8, 100, 3, 0.0, 0.5), (15, 100, 3, 2.0, 0.5), (15, 100, 3, 0.0, 0.2), (15, 100, 3, 0.0, 0.1),
    (15, 200, 5, 0.0, 0.1), (15, 100, 3, 0.0, 0.05),
)
#: (horizon, iterations per re-plan) of the iLQR rows; the first plan of an episode, from zeros,
#: gets COLD_ITERATIONS (3 iterations from zeros returned zeros: every step was rejected, while
#: 16 of 20 found a plan that keeps the tip at 1.18-1.20 m).
ILQR_SETTINGS: tuple[tuple[int, int], ...] = ((15, 3), (30, 3))
COLD_ITERATIONS = 30
DEAD_COST = 100.0


class ExactIDP:
    """Batched exact dynamics and cost of ``InvertedDoublePendulum-v5`` on MuJoCo's full state
    ``[time, qpos (3), qvel (3)]`` (``(..., 7)``)."""

    def __init__(self, env: gym.Env) -> None:
        base: Any = env.unwrapped
        self.model, self.frame_skip = base.model, int(base.frame_skip)
        self.scratch = mujoco.MjData(self.model)
        self.kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.size = mujoco.mj_stateSize(self.model, self.kind)

    def state(self, data: Any) -> Tensor:
        """The env's current state ``(7,)``."""
        x = np.empty(self.size)
        mujoco.mj_getState(self.model, data, x, self.kind)
        return torch.from_numpy(x)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """``(..., 7), (..., 1) -> (..., 7)``: one env step (``frame_skip`` MuJoCo steps)."""
        batch = x.shape[:-1]
        controls = np.repeat(u.reshape(-1, 1, 1).double().numpy(), self.frame_skip, axis=1)
        states, _ = mj_rollout.rollout(self.model, self.scratch, x.reshape(-1, self.size).double().numpy(),
                                       controls)
        return torch.from_numpy(states[:, -1]).reshape(*batch, self.size)

    @staticmethod
    def tip(x: Tensor) -> tuple[Tensor, Tensor]:
        """The tip's ``(x, y)`` from the cart position and the two hinge angles (links of 0.6 m)."""
        q1, q2 = x[..., 2], x[..., 3]
        return (x[..., 1] + 0.6 * torch.sin(q1) + 0.6 * torch.sin(q1 + q2),
                0.6 * torch.cos(q1) + 0.6 * torch.cos(q1 + q2))

    def smooth_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """Minus the env's reward of being in ``x`` (alive), ``(...)``.

        The terms of ``envs.gym_tasks.inverted_double_pendulum`` (tested against ``env.step``), on
        the state rather than the observation, and without its alive indicator, whose jump at
        ``y_tip = 1`` would break iLQR's finite differences.
        """
        xt, yt = self.tip(x)
        return -(10.0 - 0.01 * xt**2 - (yt - 2.0) ** 2 - (1e-3 * x[..., 5] ** 2 + 5e-3 * x[..., 6] ** 2))

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """:meth:`smooth_cost`, and :data:`DEAD_COST` where the env has terminated."""
        c = self.smooth_cost(x, u)
        return torch.where(self.tip(x)[1] <= 1.0, torch.full_like(c, DEAD_COST), c)


def _episode(plan: Any, horizon: int, steps: int, seed: int) -> tuple[int, float, float]:
    """One episode of MPC with ``plan(exact, x0, U0) -> U`` re-planned every step; returns the
    steps alive, the return and the mean decision time in ms."""
    env = gym.make("InvertedDoublePendulum-v5")
    exact = ExactIDP(env)
    env.reset(seed=seed)
    data: Any = env.unwrapped.data  # type: ignore[attr-defined]
    U = torch.zeros(horizon, 1, dtype=torch.float64)
    total, length, t0 = 0.0, 0, time.perf_counter()
    while length < steps:
        U = plan(exact, exact.state(data), U)
        _, reward, terminated, truncated, _ = env.step(U[0].numpy().astype(np.float32))
        total, length = total + float(reward), length + 1
        U = torch.cat((U[1:], torch.zeros(1, 1, dtype=torch.float64)))
        if terminated or truncated:
            break
    return length, total, 1e3 * (time.perf_counter() - t0) / length


def run(setting: tuple[int, int, int, float, float], steps: int, seed: int) -> dict[str, Any]:
    """One episode of iCEM-MPC on the exact model; returns its length, return and decision time."""
    horizon, population, iterations, beta, init_std = setting
    config = ICEMConfig(u_min=-1.0, u_max=1.0, population=population, iterations=iterations, num_elites=10,
                        init_std=init_std, beta=beta)
    generator = torch.Generator().manual_seed(seed)

    def plan(exact: ExactIDP, x0: Tensor, U0: Tensor) -> Tensor:
        return icem(exact.step, exact.cost, x0, U0, config, generator).U

    length, total, ms = _episode(plan, horizon, steps, seed)
    return {"planner": "icem", "horizon": horizon, "population": population, "iterations": iterations,
            "beta": beta, "init_std": init_std, "steps_alive": length, "return": round(total, 1),
            "decision_ms": round(ms, 1)}


def run_ilqr(setting: tuple[int, int], steps: int, seed: int) -> dict[str, Any]:
    """One episode of iLQR-MPC on the exact model (finite-difference derivatives)."""
    horizon, iterations = setting
    config = ILQRConfig(u_min=-1.0, u_max=1.0, max_iterations=iterations, derivatives="fd")
    cold = ILQRConfig(u_min=-1.0, u_max=1.0, max_iterations=COLD_ITERATIONS, derivatives="fd")
    decisions = [0]

    def plan(exact: ExactIDP, x0: Tensor, U0: Tensor) -> Tensor:
        decisions[0] += 1
        return ilqr(exact.step, exact.smooth_cost, x0, U0, cold if decisions[0] == 1 else config).U

    length, total, ms = _episode(plan, horizon, steps, seed)
    return {"planner": "ilqr", "horizon": horizon, "iterations": iterations,
            "first_plan_iterations": COLD_ITERATIONS, "steps_alive": length,
            "return": round(total, 1), "decision_ms": round(ms, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--steps", type=int, default=200, help="episode cap (the env's own is 1,000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    parser.add_argument("--only-ilqr", action="store_true", help="the iLQR rows only (the iCEM rows kept "
                        "from --out's file)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows: list[dict[str, Any]] = []
    if args.only_ilqr and args.out is not None and args.out.exists():
        rows = [r for r in json.loads(args.out.read_text())["rows"] if r.get("planner", "icem") == "icem"]
    for setting in () if args.only_ilqr else SETTINGS:
        rows.append(run(setting, args.steps, args.seed))
        print(json.dumps(rows[-1]), flush=True)
    for ilqr_setting in ILQR_SETTINGS:
        rows.append(run_ilqr(ilqr_setting, args.steps, args.seed))
        print(json.dumps(rows[-1]), flush=True)
    if args.out is not None:
        record = {"env": "InvertedDoublePendulum-v5", "steps_cap": args.steps, "seed": args.seed,
                  "torch_threads": 1, "rows": rows}
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
