"""Learned forward models: one protocol (:class:`ForwardModel`), several implementations.

So far: :class:`LinearModel`; the probabilistic ensemble, the GP and moment matching follow.
"""

from __future__ import annotations

from mbrl_agents.models.base import ForwardModel, IOTransform
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.models.gp import GaussianProcess, GPConfig, GPPosterior
from mbrl_agents.models.linear import LinearModel
from mbrl_agents.models.moment_matching import moment_match

__all__ = ["DataError", "EnsembleConfig", "ForwardModel", "GPConfig", "GPPosterior", "GaussianEnsemble",
           "GaussianProcess", "IOTransform", "LinearModel", "Transitions", "moment_match"]
