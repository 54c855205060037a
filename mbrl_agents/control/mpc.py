"""Receding-horizon control (MPC) around any trajectory optimiser.

Notation: ``x (..., n)`` the current states of ``...`` independent systems (e.g. several envs),
``U (..., H, m)`` the plan over the horizon ``H``.

Every ``replan_every`` steps the planner is called from the current state, warm-started with the
previous plan shifted by the steps executed since (the tail repeats the last action). Between
re-plans the controller acts through the plan's tube ``u = clip(U_j + K_j (x - X_j))`` when the
planner returns gains (iLQR), else open loop ``U_j`` (sampling planners).

This is the only place that shifts, warm-starts and resets plans. What differs between agents
are options of it: ``MPCConfig.carry`` shifts solver state beside the actions (iCEM's elites),
``MPCConfig.warm_states`` hands the shifted states to solvers that linearise around them, and a
``cold_planner`` plans when no trusted warm start exists (iLQR's multi-start solves at episode
starts and after a refit, see :meth:`MPC.invalidate`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from mbrl_agents.types import PlanResult, StateDiff, euclidean_diff

#: ``planner(x0 (..., n), U0 (..., H, m)) -> PlanResult``: a solver with its model, cost and
#: settings bound, e.g. ``functools.partial(ilqr, dynamics, cost, config=cfg)`` reordered. With
#: ``MPCConfig.warm_states`` it is also called as ``planner(x0, U0, X0=X0 (..., H+1, n))``.
Planner = Callable[..., PlanResult]


#: ``cold_planner(x0 (..., n), warm (..., H, m) | None) -> PlanResult``: how :class:`MPC` plans when
#: it has no trusted warm start (first step, episode starts, a stale plan), e.g. a multi-start
#: solve; ``warm`` is the old plan, shifted, where one exists (rows of reset systems hold the
#: initial action), else None.
ColdPlanner = Callable[[Tensor, "Tensor | None"], PlanResult]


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
    (:func:`~mbrl_agents.control.ilqr`'s real-time iteration). Not after a reset or invalidation."""
    carry: tuple[str, ...] = ()
    """Entries of the plan's ``info`` that warm-start the next re-plan too: shifted like the actions
    (along dim -2) and passed to the planner as keyword arguments of the same name, e.g. iCEM's
    ``elites (..., E, H, m)``. Dropped by every reset, invalidation and change of batch."""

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
    """A stateful receding-horizon controller over a batch of systems: the one place that shifts,
    warm-starts and resets plans.

    Each :meth:`act` either re-plans (when due: every ``replan_every`` steps, after a reset, an
    invalidation or a change of batch) or follows the current plan's tube. A re-plan is *warm*
    (``planner(x, shift(U), [X0=...], [carried info])``) or, when there is no trusted warm start and
    a ``cold_planner`` is given, *cold* (``cold_planner(x, warm or None)``, e.g. a multi-start
    solve). :attr:`last_event` tells which happened.

    Args:
        planner: ``(x0, U0, **warm) -> PlanResult``.
        action_dim: m.
        config: horizon and re-planning settings.
        u_min: ``(m,)`` or scalar lower action bound for the tube feedback, or None.
        u_max: ``(m,)`` or scalar upper action bound, or None.
        state_diff: how to subtract states in the feedback (wrap angles here).
        initial_action: ``(m,)`` or scalar action that fills warm starts that have no plan yet.
        cold_planner: how to plan without a trusted warm start; None: ``planner`` from the initial
            action (or from the old plan after an invalidation or a partial reset).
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
        cold_planner: ColdPlanner | None = None,
    ) -> None:
        self.planner = planner
        self.action_dim = int(action_dim)
        self.config = config
        self.u_min, self.u_max = u_min, u_max
        self.state_diff = state_diff
        self.initial_action = initial_action
        self.cold_planner = cold_planner
        self.plan: PlanResult | None = None
        #: what the last :meth:`act` did: ``"cold"``, ``"warm"`` (a re-plan) or ``"tube"``
        self.last_event = ""
        self._since = 0
        self._states_valid = False  # whether plan.X may seed the next plan (warm_states)
        self._cold = False  # the plan is no trusted warm start (partial reset, invalidation)
        self._carried: dict[str, Tensor] | None = None

    @property
    def steps_since_plan(self) -> int:
        """Actions taken from the current plan (1 right after a re-plan and its first action)."""
        return self._since

    @property
    def stale(self) -> bool:
        """Whether the next action re-plans without trusting the current plan (see :meth:`invalidate`)."""
        return self._cold

    def reset(self, mask: Tensor | None = None) -> None:
        """Forgets the warm start (call at the start of every episode).

        Args:
            mask: bool ``(...)`` over the batch of systems: forget only the plans of these (their
                warm start becomes the initial action, and every system re-plans at the next
                step); None forgets all.
        """
        if mask is None or self.plan is None or bool(mask.all()) or mask.shape != self.plan.U.shape[:-2]:
            self.plan, self._since, self._cold, self._carried = None, 0, False, None
            return
        if not bool(mask.any()):
            return
        self._states_valid = False  # the reset systems' states belong to their old episodes
        self._carried = None
        U = self.plan.U.clone()
        # a constant initial action is unchanged by the shift at the next (forced) re-plan
        U[mask.to(U.device)] = torch.as_tensor(self.initial_action, dtype=U.dtype, device=U.device)
        self.plan = self.plan._replace(U=U)
        self._cold = True

    def invalidate(self) -> None:
        """Marks the plan stale (e.g. it was made on a model that has since been refitted).

        The next :meth:`act` re-plans: cold with the old plan as the warm candidate when a
        ``cold_planner`` is given, else warm from its actions (never from its states or carried info).
        """
        if self.plan is not None:
            self._states_valid, self._carried, self._cold = False, None, True

    def restore(self, plan: PlanResult | None, steps_since_plan: int) -> None:
        """Sets the warm start and its age."""
        self.plan, self._since = plan, int(steps_since_plan)
        self._states_valid, self._cold, self._carried = plan is not None, False, None

    def state_dict(self) -> dict[str, object]:
        """The plan (states, actions, gains, cost), its age and flags: tensors and plain data only."""
        p = self.plan
        return {"plan": None if p is None else {"X": p.X, "U": p.U, "K": p.K, "cost": p.cost},
                "since": self._since, "states_valid": self._states_valid, "cold": self._cold,
                "carried": self._carried}

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restores :meth:`state_dict` (the plan's solver diagnostics are not kept)."""
        p = state["plan"]
        if p is None:
            self.plan = None
        else:
            assert isinstance(p, dict)
            self.plan = PlanResult(p["X"], p["U"], p["K"], None, p["cost"], 0,
                                   torch.zeros(p["cost"].shape, dtype=torch.bool), {})
        self._since = int(state["since"])  # type: ignore[call-overload]
        self._states_valid, self._cold = bool(state["states_valid"]), bool(state["cold"])
        self._carried = state["carried"]  # type: ignore[assignment]

    def _initial(self, x: Tensor) -> Tensor:
        u = torch.as_tensor(self.initial_action, dtype=x.dtype, device=x.device)
        return u.expand(*x.shape[:-1], self.config.horizon, self.action_dim).clone()

    def _replan(self, x: Tensor) -> None:
        plan = self.plan
        fits = plan is not None and plan.U.shape[:-2] == x.shape[:-1]  # else the batch changed
        warm = shift(plan.U, self._since) if fits and plan is not None else None
        if self.cold_planner is not None and (warm is None or self._cold):
            self.plan, self.last_event = self.cold_planner(x, warm), "cold"
        else:
            kwargs: dict[str, Tensor] = {}
            if warm is not None and plan is not None:
                if self.config.warm_states and self._states_valid:
                    kwargs["X0"] = shift(plan.X, self._since)
                if self._carried is not None:
                    kwargs.update({k: shift(v, self._since) for k, v in self._carried.items()})
            self.plan = self.planner(x, self._initial(x) if warm is None else warm, **kwargs)
            self.last_event = "warm"
        self._carried = {k: self.plan.info[k] for k in self.config.carry} if self.config.carry else None
        self._since, self._states_valid, self._cold = 0, True, False

    def act(self, x: Tensor) -> Tensor:
        """The action ``(..., m)`` for the current state(s) ``x (..., n)``."""
        if not torch.isfinite(x).all():
            raise ValueError("MPC.act got a non-finite state")
        self.last_event = "tube"
        if self.plan is None or self._cold or self._since >= self.config.replan_every \
                or self.plan.U.shape[:-2] != x.shape[:-1]:
            self._replan(x)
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
