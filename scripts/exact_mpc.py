"""Is it the model or the planner? iCEM (and iLQR) planning on MuJoCo itself.

The planner is the library's :func:`~mbrl_agents.control.icem`, at the automatic PETS settings and
variations of them, but its dynamics are MuJoCo's own: a batch of full physics states stepped with
``mujoco.rollout`` (``frame_skip`` substeps per action), so the model is exact. The cost is the
env's reward written on the state. Each setting plans episodes from ``reset(seed=s)``,
``s = seed .. seed + episodes - 1``.

- ``InvertedDoublePendulum-v5``: alive bonus 10 minus ``0.01 x_tip^2 + (y_tip - 2)^2`` minus
  ``1e-3 v1^2 + 5e-3 v2^2``, with a cost of 100 per step once the tip is at or below 1 m, the
  env's termination; one episode of up to ``--steps`` steps. For comparison,
  :func:`~mbrl_agents.control.ilqr` on the same exact dynamics (its derivatives by central finite
  differences of the batched MuJoCo step, its cost the smooth part of the one above: iLQR needs no
  termination penalty to keep the tip high), re-planned every step from the shifted previous plan.
- ``Reacher-v5``: the fingertip's distance to the target plus ``||a||^2`` (the env's weights, 1
  and 1); 50-step episodes (the env's own).
- ``mbrl/PendulumSwingUp-v0`` and ``mbrl/CartPoleSwingUp-v0`` (for comparison: not MuJoCo, their
  own batched dynamics and reward); 200- and 40-step episodes.

    OMP_NUM_THREADS=1 python scripts/exact_mpc.py --out results/mujoco/idp_exact_mpc.json
    OMP_NUM_THREADS=1 python scripts/exact_mpc.py --env Reacher-v5 --episodes 3 \
        --out results/mujoco/reacher_exact_mpc.json
    OMP_NUM_THREADS=1 python scripts/exact_mpc.py --env mbrl/PendulumSwingUp-v0 --episodes 3 \
        --out results/mujoco/swingup_exact_mpc.json
    OMP_NUM_THREADS=1 python scripts/exact_mpc.py --env mbrl/CartPoleSwingUp-v0 --episodes 3 \
        --out results/cartpole/cartpole_exact_mpc.json

Slow (0.1-5 s per decision): it is a diagnostic, not a benchmark.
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

import envs  # noqa: F401  (registers the mbrl/ envs)
from envs.gym_models import env_model
from mbrl_agents.control import ICEMConfig, ILQRConfig, icem, ilqr

#: (horizon, population, iterations, beta, init_std, return_best) per env, ``init_std`` as a
#: fraction of the action box's half-width: the automatic PETS settings first (init_std half the
#: half-width, iCEM returning its best sample), then one change at a time. IDP: horizon 15, white
#: noise; Reacher and the swing-up: horizon 40, red noise.
SETTINGS: dict[str, tuple[tuple[int, int, int, float, float, bool], ...]] = {
    "InvertedDoublePendulum-v5": (
        (15, 100, 3, 0.0, 0.5, True), (15, 100, 5, 0.0, 0.5, True), (15, 300, 3, 0.0, 0.5, True),
        (30, 100, 3, 0.0, 0.5, True), (8, 100, 3, 0.0, 0.5, True), (15, 100, 3, 2.0, 0.5, True),
        (15, 100, 3, 0.0, 0.2, True), (15, 100, 3, 0.0, 0.1, True), (15, 200, 5, 0.0, 0.1, True),
        (15, 100, 3, 0.0, 0.05, True),
    ),
    "Reacher-v5": (
        (40, 100, 3, 2.0, 0.5, True), (40, 100, 3, 2.0, 0.5, False), (40, 300, 5, 2.0, 0.5, False),
        (15, 100, 3, 2.0, 0.5, True), (15, 100, 3, 2.0, 0.5, False), (15, 100, 3, 2.0, 0.25, False),
        (15, 100, 3, 0.0, 0.25, False), (25, 100, 3, 2.0, 0.25, False), (40, 100, 3, 2.0, 0.25, False),
        (15, 100, 3, 2.0, 0.1, True), (15, 100, 3, 2.0, 0.1, False), (10, 100, 3, 2.0, 0.1, False),
        (40, 100, 3, 2.0, 0.1, False), (15, 100, 3, 2.0, 0.05, False), (15, 300, 5, 2.0, 0.1, False),
    ),
    "mbrl/PendulumSwingUp-v0": (  # the automatic settings (horizon 40, red noise), three stds
        (40, 100, 3, 2.0, 0.5, True), (40, 100, 3, 2.0, 0.25, True), (40, 100, 3, 2.0, 0.1, True),
    ),
    "mbrl/CartPoleSwingUp-v0": (  # the automatic settings (horizon 20 of its 40-step episode), then
        # longer horizons and the smaller spread
        (20, 100, 3, 2.0, 0.5, True), (30, 100, 3, 2.0, 0.5, True), (40, 100, 3, 2.0, 0.5, True),
        (20, 100, 3, 2.0, 0.25, True), (30, 100, 3, 2.0, 0.25, True),
    ),
}
#: (horizon, iterations per re-plan) of the iLQR rows (IDP only); the first plan of an episode,
#: from zeros, gets COLD_ITERATIONS (3 iterations from zeros returned zeros: every step was
#: rejected, while 16 of 20 found a plan that keeps the tip at 1.18-1.20 m).
ILQR_SETTINGS: tuple[tuple[int, int], ...] = ((15, 3), (30, 3))
COLD_ITERATIONS = 30
DEAD_COST = 100.0


class ExactMuJoCo:
    """Batched exact dynamics of a MuJoCo env on its full physics state ``[time, qpos, qvel]``
    (``(..., S)``); subclasses add the env's cost on that state."""

    def __init__(self, env: gym.Env) -> None:
        base: Any = env.unwrapped
        self.model, self.frame_skip = base.model, int(base.frame_skip)
        self.scratch = mujoco.MjData(self.model)
        self.kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.size = mujoco.mj_stateSize(self.model, self.kind)
        self.m = int(self.model.nu)

    def state(self, env: gym.Env) -> Tensor:
        """The env's current state ``(S,)``."""
        x = np.empty(self.size)
        mujoco.mj_getState(self.model, env.unwrapped.data, x, self.kind)  # type: ignore[attr-defined]
        return torch.from_numpy(x)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """``(..., S), (..., m) -> (..., S)``: one env step (``frame_skip`` MuJoCo steps)."""
        batch = x.shape[:-1]
        controls = np.repeat(u.reshape(-1, 1, self.m).double().numpy(), self.frame_skip, axis=1)
        states, _ = mj_rollout.rollout(self.model, self.scratch, x.reshape(-1, self.size).double().numpy(),
                                       controls)
        return torch.from_numpy(states[:, -1]).reshape(*batch, self.size)

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """The stage cost of ``(x_t, u_t)``, ``(...)``."""
        raise NotImplementedError


class ExactIDP(ExactMuJoCo):
    """``InvertedDoublePendulum-v5``: state ``[time, qpos (3), qvel (3)]`` (``(..., 7)``)."""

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


class ExactReacher(ExactMuJoCo):
    """``Reacher-v5``: state ``[time, qpos (4), qvel (4)]`` (``(..., 9)``); ``qpos = [q0, q1,
    target_x, target_y]``."""

    @staticmethod
    def distance(x: Tensor) -> Tensor:
        """The fingertip's distance to the target: links of 0.1 m and 0.11 m to the fingertip
        (reacher.xml), the target at ``qpos[2:4]``, both at one height."""
        q0, q1 = x[..., 1], x[..., 2]
        fx = 0.1 * torch.cos(q0) + 0.11 * torch.cos(q0 + q1)
        fy = 0.1 * torch.sin(q0) + 0.11 * torch.sin(q0 + q1)
        return torch.hypot(fx - x[..., 3], fy - x[..., 4])

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """Minus the env's reward (weights 1 and 1), but the distance taken at ``x_t`` where the
        env scores it after the step, at ``x_t+1``: over a plan this adds the first state's
        distance (a constant of the plan) and leaves out the last state's."""
        return self.distance(x) + (u * u).sum(-1)


class ExactEnvModel:
    """An env that exports its exact batched model (:func:`envs.gym_models.env_model`: our
    ``mbrl/`` envs, ``Pendulum-v1``) on its state ``env.unwrapped.state``; used for
    ``mbrl/PendulumSwingUp-v0`` and ``mbrl/CartPoleSwingUp-v0``, for comparison with the MuJoCo tasks."""

    def __init__(self, env: gym.Env) -> None:
        self.model = env_model(env)
        self.m = int(self.model.action_low.size)

    def state(self, env: gym.Env) -> Tensor:
        """The env's current state."""
        return torch.as_tensor(np.asarray(env.unwrapped.state), dtype=torch.float64)  # type: ignore[attr-defined]

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """The model's dynamics."""
        return self.model.dynamics(x, u)

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """Minus the model's reward."""
        return -self.model.reward(x, u)


EXACT: dict[str, Any] = {"InvertedDoublePendulum-v5": ExactIDP, "Reacher-v5": ExactReacher,
                         "mbrl/PendulumSwingUp-v0": ExactEnvModel, "mbrl/CartPoleSwingUp-v0": ExactEnvModel}


def _episode(env_id: str, plan: Any, horizon: int, steps: int, seed: int) -> tuple[int, float, float]:
    """One episode of MPC with ``plan(exact, x0, U0) -> U`` re-planned every step from
    ``reset(seed=seed)``; returns the steps alive, the return and the mean decision time in ms."""
    env = gym.make(env_id)
    exact = EXACT[env_id](env)
    env.reset(seed=seed)
    U = torch.zeros(horizon, exact.m, dtype=torch.float64)
    total, length, t0 = 0.0, 0, time.perf_counter()
    while length < steps:
        U = plan(exact, exact.state(env), U)
        _, reward, terminated, truncated, _ = env.step(U[0].numpy().astype(np.float32))
        total, length = total + float(reward), length + 1
        U = torch.cat((U[1:], torch.zeros(1, exact.m, dtype=torch.float64)))
        if terminated or truncated:
            break
    return length, total, 1e3 * (time.perf_counter() - t0) / length


def _episodes(env_id: str, make_plan: Any, horizon: int, steps: int, seed: int,
              episodes: int) -> dict[str, Any]:
    """:func:`_episode` from ``seed .. seed + episodes - 1`` (``make_plan(seed)`` a fresh planner
    for each); the mean steps alive and return, each episode's return when there are several, and
    the first episode's decision time."""
    out = [_episode(env_id, make_plan(s), horizon, steps, s) for s in range(seed, seed + episodes)]
    row: dict[str, Any] = {"steps_alive": round(sum(o[0] for o in out) / episodes, 1),
                           "return": round(sum(o[1] for o in out) / episodes, 2 if episodes > 1 else 1)}
    if episodes > 1:
        row["returns"] = [round(o[1], 2) for o in out]
    row["decision_ms"] = round(out[0][2], 1)
    return row


def run(env_id: str, setting: tuple[int, int, int, float, float, bool], steps: int, seed: int,
        episodes: int) -> dict[str, Any]:
    """iCEM-MPC on the exact model; returns the episodes' lengths, returns and decision time."""
    horizon, population, iterations, beta, init_std, return_best = setting
    space: Any = gym.make(env_id).action_space  # a symmetric box
    half = float(space.high[0])
    config = ICEMConfig(u_min=-half, u_max=half, population=population, iterations=iterations, num_elites=10,
                        init_std=init_std * half, beta=beta, return_best=return_best)

    def make_plan(s: int) -> Any:
        generator = torch.Generator().manual_seed(s)

        def plan(exact: ExactMuJoCo, x0: Tensor, U0: Tensor) -> Tensor:
            return icem(exact.step, exact.cost, x0, U0, config, generator).U

        return plan

    return {"planner": "icem", "horizon": horizon, "population": population, "iterations": iterations,
            "beta": beta, "init_std": init_std, "return_best": return_best,
            **_episodes(env_id, make_plan, horizon, steps, seed, episodes)}


def run_ilqr(setting: tuple[int, int], steps: int, seed: int) -> dict[str, Any]:
    """One IDP episode of iLQR-MPC on the exact model (finite-difference derivatives)."""
    horizon, iterations = setting
    config = ILQRConfig(u_min=-1.0, u_max=1.0, max_iterations=iterations, derivatives="fd")
    cold = ILQRConfig(u_min=-1.0, u_max=1.0, max_iterations=COLD_ITERATIONS, derivatives="fd")

    def make_plan(s: int) -> Any:
        decisions = [0]

        def plan(exact: ExactIDP, x0: Tensor, U0: Tensor) -> Tensor:
            decisions[0] += 1
            return ilqr(exact.step, exact.smooth_cost, x0, U0, cold if decisions[0] == 1 else config).U

        return plan

    return {"planner": "ilqr", "horizon": horizon, "iterations": iterations,
            "first_plan_iterations": COLD_ITERATIONS,
            **_episodes("InvertedDoublePendulum-v5", make_plan, horizon, steps, seed, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--env", choices=sorted(EXACT), default="InvertedDoublePendulum-v5")
    parser.add_argument("--steps", type=int, default=200, help="episode cap (IDP's own is 1,000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=1,
                        help="episodes per setting (from seeds seed, seed + 1 ...)")
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    parser.add_argument("--only-ilqr", action="store_true", help="IDP: the iLQR rows only (the iCEM rows "
                        "kept from --out's file)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    idp = args.env == "InvertedDoublePendulum-v5"
    rows: list[dict[str, Any]] = []
    if args.only_ilqr and args.out is not None and args.out.exists():
        rows = [r for r in json.loads(args.out.read_text())["rows"] if r.get("planner", "icem") == "icem"]
    for setting in () if args.only_ilqr else SETTINGS[args.env]:
        rows.append(run(args.env, setting, args.steps, args.seed, args.episodes))
        print(json.dumps(rows[-1]), flush=True)
    for ilqr_setting in ILQR_SETTINGS if idp else ():
        rows.append(run_ilqr(ilqr_setting, args.steps, args.seed))
        print(json.dumps(rows[-1]), flush=True)
    if args.out is not None:
        record = {"env": args.env, "steps_cap": args.steps, "seed": args.seed, "episodes": args.episodes,
                  "torch_threads": 1, "rows": rows}
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
