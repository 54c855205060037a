"""Receding-horizon control (MPC) around any trajectory optimiser.

Notation: ``x (..., n)`` the current states of ``...`` independent systems (e.g. several envs),
``U (..., H, m)`` the plan over the horizon ``H``.

Every ``replan_every`` steps the planner is called from the current state, warm-started with the
previous plan shifted by the steps executed since (the tail repeats the last action). Between
re-plans the controller acts through the plan's tube ``u = clip(U_j + K_j (x - X_j))`` when the
planner returns gains (iLQR), else open loop ``U_j`` (sampling planners).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from mbrl_agents.control.tubes import StateDiff, euclidean_diff
from mbrl_agents.types import PlanResult

#: ``planner(x0 (..., n), U0 (..., H, m)) -> PlanResult``: a solver with its model, cost and
#: settings bound, e.g. ``functools.partial(ilqr, dynamics, cost, config=cfg)`` reordered. With
#: ``MPCConfig.warm_states`` it is also called as ``planner(x0, U0, X0=X0 (..., H+1, n))``.
Planner = Callable[..., PlanResult]


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`MPC`."""

    horizon: int = 30
    """Planning horizon H (steps)."""
    replan_every: int = 1
    """Call the planner every this many steps; act through the tube in between."""
    feedback: bool = True
    """Use the plan's feedback gains between re-plans (when it has them)."""
    warm_states: bool = False
    """Also hand the planner the previous plan's states, shifted like its actions, as ``X0=``:
    for solvers that can linearise around them instead of re-simulating the warm start
    (:func:`~mbrl_agents.control.ilqr`'s real-time iteration). Not after a :meth:`MPC.reset`."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.replan_every < 1:
            raise ValueError(
                f"need horizon >= 1 and replan_every >= 1, got {self.horizon}, {self.replan_every}"
            )
        if self.replan_every > self.horizon:
            raise ValueError(f"replan_every ({self.replan_every}) cannot exceed the horizon ({self.horizon})")


def shift(U: Tensor, steps: int) -> Tensor:
    """Drops the first ``steps`` rows of ``U (..., H, m)`` and repeats the last to keep length H.

    Also shifts state trajectories ``X (..., H+1, n)`` (along the same dim -2).
    """
    if steps <= 0:
        return U
    H = U.shape[-2]
    steps = min(steps, H)
    tail = U[..., -1:, :].expand(*U.shape[:-2], steps, U.shape[-1])
    return torch.cat((U[..., steps:, :], tail), dim=-2)


class MPC:
    """A stateful receding-horizon controller; one instance per (batch of) system(s).

    Args:
        planner: ``(x0, U0) -> PlanResult``.
        action_dim: m.
        config: horizon and re-planning settings.
        u_min: ``(m,)`` or scalar lower action bound for the tube feedback, or None.
        u_max: ``(m,)`` or scalar upper action bound, or None.
        state_diff: how to subtract states in the feedback (wrap angles here).
        initial_action: ``(m,)`` or scalar action that fills the first warm start (default 0).
    """

    def __init__(
        self,
        planner: Planner,
        action_dim: int,
        config: MPCConfig = MPCConfig(),
        u_min: float | Tensor | None = None,
        u_max: float | Tensor | None = None,
        state_diff: StateDiff = euclidean_diff,
        initial_action: float | Tensor = 0.0,
    ) -> None:
        self.planner = planner
        self.action_dim = int(action_dim)
        self.config = config
        self.u_min, self.u_max = u_min, u_max
        self.state_diff = state_diff
        self.initial_action = initial_action
        self.plan: PlanResult | None = None
        self._since = 0
        self._states_valid = False  # whether plan.X may seed the next plan (warm_states)

    @property
    def steps_since_plan(self) -> int:
        """Actions taken from the current plan (1 right after a re-plan and its first action)."""
        return self._since

    def reset(self, mask: Tensor | None = None) -> None:
        """Forgets the warm start (call at the start of every episode).

        Args:
            mask: bool ``(...)`` over the batch of systems: forget only the plans of these (their
                warm start becomes the initial action, and every system re-plans at the next
                step); None forgets all.
        """
        if mask is None or self.plan is None or bool(mask.all()) or mask.shape != self.plan.U.shape[:-2]:
            self.plan = None
            self._since = 0
            return
        if not bool(mask.any()):
            return
        self._states_valid = False  # the reset systems' states belong to their old episodes
        U = self.plan.U.clone()
        # a constant initial action is unchanged by the shift at the next (forced) re-plan
        U[mask.to(U.device)] = torch.as_tensor(self.initial_action, dtype=U.dtype, device=U.device)
        self.plan = self.plan._replace(U=U)
        self._since = max(self._since, self.config.replan_every)

    def restore(self, plan: PlanResult | None, steps_since_plan: int) -> None:
        """Sets the warm start and its age (e.g. from a saved agent)."""
        self.plan, self._since = plan, int(steps_since_plan)
        self._states_valid = plan is not None

    def _initial(self, x: Tensor) -> Tensor:
        u = torch.as_tensor(self.initial_action, dtype=x.dtype, device=x.device)
        return u.expand(*x.shape[:-1], self.config.horizon, self.action_dim).clone()

    def act(self, x: Tensor) -> Tensor:
        """The action ``(..., m)`` for the current state(s) ``x (..., n)``."""
        if not torch.isfinite(x).all():
            raise ValueError("MPC.act got a non-finite state")
        due = self.plan is None or self._since >= self.config.replan_every
        if due:
            U0 = self._initial(x) if self.plan is None else shift(self.plan.U, self._since)
            X0 = None
            if U0.shape[:-2] != x.shape[:-1]:  # the batch changed (e.g. another number of envs)
                U0 = self._initial(x)
            elif self.config.warm_states and self._states_valid and self.plan is not None:
                X0 = shift(self.plan.X, self._since)
            self.plan = self.planner(x, U0) if X0 is None else self.planner(x, U0, X0=X0)
            self._since = 0
            self._states_valid = True
        assert self.plan is not None
        j = self._since
        u = self.plan.U[..., j, :]
        if self.config.feedback and self.plan.K is not None and j > 0:
            dx = self.state_diff(x, self.plan.X[..., j, :])
            u = u + (self.plan.K[..., j, :, :] @ dx[..., None])[..., 0]
        if self.u_min is not None or self.u_max is not None:
            lo = None if self.u_min is None else torch.as_tensor(self.u_min, dtype=u.dtype, device=u.device)
            hi = None if self.u_max is None else torch.as_tensor(self.u_max, dtype=u.dtype, device=u.device)
            u = torch.clamp(u, min=lo, max=hi)
        self._since += 1
        return u
