"""Terminations: the env's own batched function where it exports one (else they are learned, see
:class:`~mbrl_agents.models.reward.LearnedOutcome`).

Notation: ``x (..., n)`` observations (the state *after* a step), results bool ``(...)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from torch import Tensor

if TYPE_CHECKING:  # models load no Gymnasium: an env is only passed in
    import gymnasium as gym

TerminationFn = Callable[[Tensor], Tensor]


def known_termination(env: gym.Env) -> TerminationFn | None:
    """The env's batched ``terminated(obs) -> bool`` if it exports one (``termination_fn()``), else None."""
    base = env.unwrapped
    make = getattr(base, "termination_fn", None)
    return make() if callable(make) else None


__all__ = ["TerminationFn", "known_termination"]
