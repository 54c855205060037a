"""Shared vocabulary of mbrl_agents: callables and result types, no logic (beyond ``x - X``).

Notation used across ``control/`` and ``models/``:
``x (..., n)`` state, ``u (..., m)`` action, ``X (..., T+1, n)`` state trajectory,
``U (..., T, m)`` action sequence, ``K (..., T, m, n)`` feedback gains, ``k (..., T, m)``
feed-forward terms, leading ``...`` batch dimensions (independent problems, population,
particles, ensemble members).

Solvers *minimise cost*. Agents turn an env's reward into a cost in exactly one place.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from torch import Tensor

#: ``dynamics(x (..., n), u (..., m)) -> x' (..., n)``, batched over leading dims.
Dynamics = Callable[[Tensor, Tensor], Tensor]
#: ``cost(x (..., n), u (..., m)) -> c (...)``, the per-step cost, batched over leading dims.
StepCost = Callable[[Tensor, Tensor], Tensor]
#: ``final_cost(x (..., n)) -> c (...)``, the cost of the last state.
FinalCost = Callable[[Tensor], Tensor]


class PlanResult(NamedTuple):
    """What every trajectory optimiser returns.

    ``K`` and ``k`` are the local feedback law ``u_t = U_t + K_t (x - X_t)`` (``k`` is the last
    accepted feed-forward step, for diagnostics); sampling planners, which have no local model,
    return ``K = k = None``.
    """

    X: Tensor
    """``(..., T+1, n)`` the planned state trajectory (``X[..., 0, :] == x0``)."""
    U: Tensor
    """``(..., T, m)`` the planned actions."""
    K: Tensor | None
    """``(..., T, m, n)`` feedback gains around ``(X, U)``, or None."""
    k: Tensor | None
    """``(..., T, m)`` feed-forward terms of the last backward pass, or None."""
    cost: Tensor
    """``(...)`` total cost of the plan: sum of step costs plus the final cost."""
    iterations: int
    """Iterations run."""
    converged: Tensor
    """``(...)`` bool, per problem: the convergence criterion was met."""
    info: dict[str, Any]
    """Solver-specific diagnostics (cost history, regularisation, ...)."""



#: ``state_diff(x (..., n), X (..., n)) -> (..., n)``: the difference x - X, e.g. with angles wrapped.
StateDiff = Callable[[Tensor, Tensor], Tensor]


def euclidean_diff(x: Tensor, X: Tensor) -> Tensor:
    """The plain difference ``x - X``: the default :data:`StateDiff`."""
    return x - X
