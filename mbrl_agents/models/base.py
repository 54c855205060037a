"""The one protocol every forward model follows, and the input/target handling they share.

Notation: ``x (..., n)`` states, ``u (..., m)`` actions, leading dims batch dims. A model predicts
the distribution of the next state, ``x' ~ N(mean, diag(var))``.

Normalisation and delta targets live here, once: models see inputs ``z = normalise(features(x),
u)`` and fit targets ``normalise(x' - x)``; :class:`IOTransform` converts both ways. Observation
dims that are angles enter the features as ``(sin, cos)`` and their deltas are wrapped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from mbrl_agents.models.data import Transitions


@runtime_checkable
class ForwardModel(Protocol):
    """A learned forward model: interchangeable under every solver."""

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits on transitions; returns metrics (never logs)."""
        ...

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Mean ``(..., n)`` and variance ``(..., n)`` of the next state; differentiable."""
        ...

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One draw ``(..., n)`` of the next state."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the fitted model (tensors and plain data)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        ...


def wrap(d: Tensor) -> Tensor:
    """Angles (differences) wrapped into ``[-pi, pi)``."""
    return torch.remainder(d + math.pi, 2 * math.pi) - math.pi


class IOTransform:
    """Features, normalisation and delta targets, fitted on data.

    Args:
        state_dim: n.
        action_dim: m.
        angle_dims: indices of observation dims that are angles (in radians).
        min_std: floor of every standard deviation (constant columns stay finite).
    """

    def __init__(self, state_dim: int, action_dim: int, angle_dims: Sequence[int] = (),
                 min_std: float = 1e-6) -> None:
        bad = [d for d in angle_dims if not 0 <= d < state_dim]
        if bad:
            raise ValueError(f"angle_dims {bad} outside the state's {state_dim} dims")
        self.n, self.m = int(state_dim), int(action_dim)
        self.angle_dims = tuple(sorted(set(int(d) for d in angle_dims)))
        self.plain_dims = tuple(d for d in range(self.n) if d not in self.angle_dims)
        self.min_std = float(min_std)
        d_in = len(self.plain_dims) + 2 * len(self.angle_dims) + self.m
        self.in_mean = torch.zeros(d_in, dtype=torch.float64)
        self.in_std = torch.ones(d_in, dtype=torch.float64)
        self.out_mean = torch.zeros(self.n, dtype=torch.float64)
        self.out_std = torch.ones(self.n, dtype=torch.float64)

    @property
    def input_dim(self) -> int:
        """Width of the model input: plain dims, (sin, cos) per angle, actions."""
        return int(self.in_mean.numel())

    def features(self, x: Tensor, u: Tensor) -> Tensor:
        """Unnormalised inputs ``(..., input_dim)``."""
        if not self.angle_dims:  # every dim plain: no gather
            parts = [x]
        elif self.plain_dims:
            parts = [x[..., list(self.plain_dims)]]
        else:
            parts = []
        if self.angle_dims:
            a = x[..., list(self.angle_dims)]
            parts += [torch.sin(a), torch.cos(a)]
        if x.shape[:-1] == u.shape[:-1]:  # the planners' case: skip the (slow) shape broadcasting
            return torch.cat([*parts, u], dim=-1)
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        parts = [p.expand(*batch, p.shape[-1]) for p in parts] + [u.expand(*batch, u.shape[-1])]
        return torch.cat(parts, dim=-1)

    def delta(self, x: Tensor, x_next: Tensor) -> Tensor:
        """Targets ``x' - x`` ``(..., n)`` with angle differences wrapped."""
        d = x_next - x
        if self.angle_dims:
            d = d.clone()
            idx = list(self.angle_dims)
            d[..., idx] = wrap(d[..., idx])
        return d

    def fit(self, data: Transitions) -> None:
        """Sets the normalisation from data (means and floored standard deviations)."""
        z = self.features(data.obs, data.act)
        y = self.delta(data.obs, data.next_obs)
        self.in_mean, self.in_std = z.mean(0), z.std(0).clamp_min(self.min_std)
        self.out_mean, self.out_std = y.mean(0), y.std(0).clamp_min(self.min_std)
        if len(data) < 2:
            self.in_std = torch.ones_like(self.in_std)
            self.out_std = torch.ones_like(self.out_std)

    def inputs(self, x: Tensor, u: Tensor) -> Tensor:
        """Normalised model inputs ``(..., input_dim)``."""
        z = self.features(x, u)
        return (z - self.in_mean.to(z)) / self.in_std.to(z)

    def targets(self, x: Tensor, x_next: Tensor) -> Tensor:
        """Normalised targets ``(..., n)``."""
        y = self.delta(x, x_next)
        return (y - self.out_mean.to(y)) / self.out_std.to(y)

    def next_state(self, x: Tensor, y_mean: Tensor, y_var: Tensor) -> tuple[Tensor, Tensor]:
        """From normalised target moments to next-state mean and variance ``(..., n)``."""
        std = self.out_std.to(y_mean)
        return x + y_mean * std + self.out_mean.to(y_mean), y_var * std * std

    def state_dict(self) -> dict[str, Any]:
        """Plain data and tensors."""
        return {"n": self.n, "m": self.m, "angle_dims": list(self.angle_dims), "min_std": self.min_std,
                "in_mean": self.in_mean, "in_std": self.in_std, "out_mean": self.out_mean,
                "out_std": self.out_std}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> IOTransform:
        """Rebuilds a fitted transform."""
        t = cls(state["n"], state["m"], state["angle_dims"], state["min_std"])
        t.in_mean, t.in_std = state["in_mean"], state["in_std"]
        t.out_mean, t.out_std = state["out_mean"], state["out_std"]
        return t
