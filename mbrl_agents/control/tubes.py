"""Policy tubes: local feedback laws around planned trajectories, and libraries of them.

Notation: a tube is ``X (T+1, n)``, ``U (T, m)``, ``K (T, m, n)``; its policy at step ``t`` is
``u = clip(U_t + K_t (x - X_t))``. A library stacks ``L`` tubes: ``X (L, T+1, n)`` etc. Queries
``x (..., n)`` are batched.

The lecture's closing thought on local solutions (after Atkeson 1994): one tube is a policy in a
neighbourhood of one trajectory; "many tubes in good regions are a policy". :class:`TubeLibrary`
acts from the nearest tube point in state space over all tubes and all times, so a set of iLQR
solutions from a few start states becomes a global feedback policy with no online planning.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from mbrl_agents.control.ilqr import ILQRConfig, ilqr
from mbrl_agents.types import Dynamics, FinalCost, PlanResult, StateDiff, StepCost, euclidean_diff

if TYPE_CHECKING:
    from mbrl_agents.control.mpc import MPC

# StateDiff and euclidean_diff are defined in mbrl_agents.types (mpc needs them too); importing them
# from here still works.


def _bound(b: object, m: int, like: Tensor) -> Tensor | None:
    """An action bound (None, scalar or per dim) as an ``(m,)`` tensor like ``like``, or None."""
    if b is None:
        return None
    return torch.as_tensor(b, dtype=like.dtype, device=like.device).reshape(-1).expand(m)


@dataclass
class _Tubes:
    """Planned states, actions and gains with the local law ``clip(U + K state_diff(x, X))``."""

    X: Tensor
    """``(..., T+1, n)`` planned states."""
    U: Tensor
    """``(..., T, m)`` planned actions."""
    K: Tensor
    """``(..., T, m, n)`` feedback gains."""
    u_min: Tensor | None = None
    """``(m,)`` lower action bound, or None."""
    u_max: Tensor | None = None
    """``(m,)`` upper action bound, or None."""
    state_diff: StateDiff = euclidean_diff
    """How to subtract states (wrap angles here)."""

    def _law(self, x: Tensor, X: Tensor, U: Tensor, K: Tensor) -> Tensor:
        u = U + (K @ self.state_diff(x, X)[..., None])[..., 0]
        if self.u_min is None and self.u_max is None:
            return u
        return torch.clamp(u, min=self.u_min, max=self.u_max)


@dataclass
class TubePolicy(_Tubes):
    """``u_t = clip(U_t + K_t (x - X_t))`` along one plan (``X (T+1, n)``, ``U (T, m)``,
    ``K (T, m, n)``); past its end it keeps the last law."""

    def __post_init__(self) -> None:
        T = self.U.shape[-2]
        if self.X.shape[-2] != T + 1 or self.K.shape[-3] != T:
            shapes = f"X {tuple(self.X.shape)}, U {tuple(self.U.shape)}, K {tuple(self.K.shape)}"
            raise ValueError(f"tube shapes disagree: {shapes}")

    @classmethod
    def from_plan(cls, plan: PlanResult, u_min: Tensor | None = None, u_max: Tensor | None = None,
                  state_diff: StateDiff = euclidean_diff) -> TubePolicy:
        """A tube from a solver's result (which must carry feedback gains ``K``)."""
        if plan.K is None:
            raise ValueError("this plan has no feedback gains (sampling planners return K=None)")
        return cls(plan.X, plan.U, plan.K, u_min, u_max, state_diff)

    @property
    def horizon(self) -> int:
        """Number of planned steps T."""
        return int(self.U.shape[-2])

    def __call__(self, x: Tensor, t: int) -> Tensor:
        """The action at step ``t`` (clamped to the last step beyond the horizon) for ``x (..., n)``."""
        t = min(max(t, 0), self.horizon - 1)
        return self._law(x, self.X[t], self.U[t], self.K[t])


@dataclass
class TubeLibrary(_Tubes):
    """Many tubes acting as one global policy: the nearest tube point decides the law.

    ``X (L, T+1, n)``, ``U (L, T, m)``, ``K (L, T, m, n)`` stack ``L`` tubes. Distance:
    ``|| W^(1/2) state_diff(x, X_{l,t}) ||`` over every tube ``l`` and every step ``t < T`` (the
    last planned state has no action of its own).
    """

    weights: Tensor | None = None
    """``(n,)`` metric weights of the nearest-point search (None: ones)."""

    def __post_init__(self) -> None:
        if self.weights is None:
            self.weights = torch.ones(self.X.shape[-1], dtype=self.X.dtype, device=self.X.device)
        L, T = self.U.shape[0], self.U.shape[1]
        if self.X.shape[:2] != (L, T + 1) or self.K.shape[:2] != (L, T):
            shapes = f"X {tuple(self.X.shape)}, U {tuple(self.U.shape)}, K {tuple(self.K.shape)}"
            raise ValueError(f"library shapes disagree: {shapes}")

    @classmethod
    def build(
        cls,
        dynamics: Dynamics,
        cost: StepCost,
        starts: Tensor,
        U0: Tensor,
        config: ILQRConfig,
        final_cost: FinalCost | None = None,
        weights: Tensor | None = None,
        state_diff: StateDiff = euclidean_diff,
    ) -> tuple[TubeLibrary, PlanResult]:
        """Solves one iLQR problem per start state -- all in one batched call -- and stacks the tubes.

        Args:
            dynamics: batched dynamics.
            cost: per-step cost.
            starts: ``(L, n)`` start states.
            U0: ``(L, T, m)`` or ``(T, m)`` initial action sequences.
            config: iLQR settings (bounds are copied into the library).
            final_cost: cost of the last state, or None.
            weights: ``(n,)`` metric weights (default ones).
            state_diff: state difference for the nearest-point search and the feedback.

        Returns:
            ``(library, plans)``: the library and the batched iLQR result behind it.
        """
        if starts.dim() != 2:
            raise ValueError(f"starts must be (L, n), got {tuple(starts.shape)}")
        if U0.dim() == 2:
            U0 = U0.expand(starts.shape[0], *U0.shape)
        plans = ilqr(dynamics, cost, starts, U0, config, final_cost=final_cost)
        assert plans.K is not None
        m = plans.U.shape[-1]
        library = cls(plans.X, plans.U, plans.K, _bound(config.u_min, m, plans.U),
                      _bound(config.u_max, m, plans.U), state_diff, weights)
        return library, plans

    @classmethod
    def from_mpc(
        cls,
        mpc: MPC,
        dynamics: Dynamics,
        starts: Tensor,
        steps: int,
        weights: Tensor | None = None,
    ) -> TubeLibrary:
        """Tubes recorded from closed-loop receding-horizon iLQR, one per start, all run at once.

        Each tube point is the state reached, the action of the iLQR plan made there and that
        plan's first feedback gain (the local LQR law around the iLQR solution). Open-loop tubes
        from long horizons fall into poor local optima from many starts (e.g. spinning through
        the top); re-planning along the way gives tubes that end stabilised.

        Args:
            mpc: an MPC around an iLQR planner (its plans must carry gains); it is reset first.
            dynamics: the dynamics to simulate the closed loop with.
            starts: ``(L, n)`` start states.
            steps: tube length T.
            weights: ``(n,)`` metric weights (default ones).

        Returns:
            The library, with ``mpc``'s bounds and state difference.
        """
        mpc.reset()
        x = starts
        xs, us, ks = [x], [], []
        with torch.no_grad():
            for _ in range(steps):
                u = mpc.act(x)
                if mpc.plan is None or mpc.plan.K is None:
                    raise ValueError("from_mpc needs a planner that returns feedback gains (iLQR)")
                ks.append(mpc.plan.K[..., mpc.steps_since_plan - 1, :, :])
                us.append(u)
                x = dynamics(x, u)
                xs.append(x)
        m = mpc.action_dim
        return cls(torch.stack(xs, 1), torch.stack(us, 1), torch.stack(ks, 1), _bound(mpc.u_min, m, starts),
                   _bound(mpc.u_max, m, starts), mpc.state_diff, weights)

    def nearest(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Indices ``(tube (...), step (...))`` of the nearest tube point to each ``x (..., n)``."""
        pts = self.X[:, :-1, :]  # (L, T, n)
        d = self.state_diff(x[..., None, None, :], pts)  # (..., L, T, n)
        assert self.weights is not None
        dist = (d * d * self.weights.to(d)).sum(-1).flatten(-2)  # (..., L*T)
        idx = torch.argmin(dist, dim=-1)
        T = pts.shape[1]
        return idx // T, idx % T

    def __call__(self, x: Tensor) -> Tensor:
        """The library's action ``(..., m)`` for states ``x (..., n)``."""
        tube, t = self.nearest(x)
        return self._law(x, self.X[tube, t], self.U[tube, t], self.K[tube, t])
