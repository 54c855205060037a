"""Open-loop rollouts and trajectory costs, shared by every solver.

Notation: ``x0 (..., n)``, ``U (..., T, m)``, ``X (..., T+1, n)``; the batch dims of ``x0`` and
``U`` broadcast against each other (e.g. one ``x0 (n,)`` and a population ``U (P, T, m)``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mbrl_agents.types import Dynamics, FinalCost, StepCost


def rollout(dynamics: Dynamics, x0: Tensor, U: Tensor) -> Tensor:
    """Simulates ``x_{t+1} = dynamics(x_t, u_t)`` from ``x0`` under the action sequence ``U``.

    Args:
        dynamics: batched dynamics ``(..., n), (..., m) -> (..., n)``.
        x0: ``(..., n)`` initial states.
        U: ``(..., T, m)`` actions; batch dims broadcast with ``x0``'s.

    Returns:
        ``(..., T+1, n)`` states, ``X[..., 0, :]`` equal to (the broadcast) ``x0``.
    """
    batch = torch.broadcast_shapes(x0.shape[:-1], U.shape[:-2])
    x = x0.expand(*batch, x0.shape[-1])
    U = U.expand(*batch, *U.shape[-2:])
    states = [x]
    for t in range(U.shape[-2]):
        x = dynamics(x, U[..., t, :])
        states.append(x)
    return torch.stack(states, dim=-2)


def trajectory_cost(cost: StepCost, X: Tensor, U: Tensor, final_cost: FinalCost | None = None) -> Tensor:
    """Total cost ``sum_t cost(x_t, u_t) + final_cost(x_T)`` of trajectories, all steps at once.

    Args:
        cost: per-step cost ``(..., n), (..., m) -> (...)``.
        X: ``(..., T+1, n)`` states.
        U: ``(..., T, m)`` actions.
        final_cost: cost of ``x_T``, or None for none.

    Returns:
        ``(...)`` total costs.
    """
    total = cost(X[..., :-1, :], U).sum(dim=-1)
    if final_cost is not None:
        total = total + final_cost(X[..., -1, :])
    return total
