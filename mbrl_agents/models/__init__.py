"""Learned forward models: one protocol (:class:`ForwardModel`), several implementations.

So far: :class:`LinearModel`; the probabilistic ensemble, the GP and moment matching follow.
"""

from __future__ import annotations

from mbrl_agents.models.base import ForwardModel, IOTransform
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.linear import LinearModel

__all__ = ["DataError", "ForwardModel", "IOTransform", "LinearModel", "Transitions"]
