"""Helpers shared by the envs in this package: input validation and array conversion.

Kept tiny on purpose: ``envs`` depends on nothing of ours, so what several envs need lives here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, TypeVar

import numpy as np
import torch
from gymnasium import spaces

#: An array the envs' pure functions accept: numpy (the env's own fast path) or torch (batched,
#: differentiable, on any device, for planners and learned models). The result has the input's type.
Array = TypeVar("Array", np.ndarray, torch.Tensor)

_NUMPY_OPS = SimpleNamespace(
    sin=np.sin, cos=np.cos, atan2=np.arctan2, clip=np.clip, remainder=np.remainder, einsum=np.einsum,
    stack=lambda xs: np.stack(xs, axis=-1),
)
_TORCH_OPS = SimpleNamespace(
    sin=torch.sin, cos=torch.cos, atan2=torch.atan2, clip=torch.clamp, remainder=torch.remainder,
    einsum=torch.einsum,
    stack=lambda xs: torch.stack(xs, dim=-1),
)


def ops(x: np.ndarray | torch.Tensor) -> Any:
    """The handful of array functions the envs' physics needs, for numpy or torch inputs.

    One definition of each env's dynamics and reward serves both the env's ``step`` (numpy,
    fast for a single state) and planners (torch, batched and differentiable).
    """
    return _TORCH_OPS if isinstance(x, torch.Tensor) else _NUMPY_OPS


def check_params(params: object, positive: Sequence[str] = (), nonnegative: Sequence[str] = ()) -> None:
    """Checks the named float fields of a parameter dataclass: finite and ``> 0`` / ``>= 0``.

    Raises:
        ValueError: naming the class, the field and its value.
    """
    who = type(params).__name__
    for names, ok, bound in ((positive, lambda v: v > 0, "> 0"), (nonnegative, lambda v: v >= 0, ">= 0")):
        for name in names:
            value = getattr(params, name)
            if not (math.isfinite(value) and ok(value)):
                raise ValueError(f"{who}.{name} must be finite and {bound}, got {value}")


def validate_action(action: object, space: spaces.Space[Any]) -> np.ndarray:
    """Checks an action against a Box action space and returns it as a float64 array.

    A scalar is accepted for a one-dimensional action space. Values outside the bounds are *not*
    an error (they are clipped by the env, as Gymnasium's classic-control envs do), but a wrong
    shape or a non-finite entry is: either would otherwise turn silently into NaN states.

    Args:
        action: the action as given to ``step``, shape ``space.shape`` (or ``()`` when that is
            ``(1,)``).
        space: the env's action space.

    Returns:
        The action as a float64 array of shape ``space.shape``.

    Raises:
        ValueError: if the shape is wrong or an entry is NaN or infinite.
    """
    assert isinstance(space, spaces.Box), "validate_action is for Box action spaces"
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action must be numeric with shape {space.shape}, got {action!r}") from err
    if arr.shape == () and space.shape == (1,):
        arr = arr.reshape(1)
    if arr.shape != space.shape:
        raise ValueError(f"action must have shape {space.shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class EnvModel:
    """An env's own model for planners: batched torch functions on its internal state.

    The internal state may differ from the observation (the pendulum observes ``[cos, sin,
    phi_dot]`` of the state ``[phi, phi_dot]``); ``state_from_obs`` recovers it, so that a
    controller that only sees observations (like an SB3 policy) can plan on the true model.
    """

    dynamics: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    """``(state (..., n), action (..., m)) -> next state (..., n)``."""
    reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    """``(state (..., n), action (..., m)) -> reward (...)``, the env's reward of that step."""
    state_from_obs: Callable[[torch.Tensor], torch.Tensor]
    """``observation (..., d) -> state (..., n)``."""
    state_diff: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    """``(a (..., n), b (..., n)) -> a - b (..., n)`` with angles wrapped."""
    state_dim: int
    """n."""
    action_low: np.ndarray
    """``(m,)`` lower action bound."""
    action_high: np.ndarray
    """``(m,)`` upper action bound."""


def plain_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a - b``, for states without angles."""
    return a - b


def check_env_args(obs: str, obs_modes: Sequence[str], render_mode: str | None,
                   render_modes: Sequence[str], reset_noise: float) -> None:
    """The constructor checks every env of this package shares.

    Raises:
        ValueError: for an unknown observation or render mode, or a negative or non-finite
            ``reset_noise``.
    """
    if obs not in obs_modes:
        raise ValueError(f"unknown obs mode {obs!r}; valid: {', '.join(obs_modes)}")
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"unknown render_mode {render_mode!r}; valid: {list(render_modes)}")
    if not (math.isfinite(reset_noise) and reset_noise >= 0):
        raise ValueError(f"reset_noise must be finite and >= 0, got {reset_noise}")
