"""Learned forward models: one protocol (:class:`ForwardModel`), several implementations.

Linear least squares, the probabilistic ensemble, the GP (as a raw regressor with moment
matching, and as a forward model :class:`GPDynamics`).
"""

from __future__ import annotations

from mbrl_agents.models.base import ForwardModel, IOTransform
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.models.gp import GaussianProcess, GPConfig, GPDynamics, GPPosterior
from mbrl_agents.models.linear import LinearModel
from mbrl_agents.models.moment_matching import moment_match

__all__ = ["DataError", "EnsembleConfig", "ForwardModel", "GPConfig", "GPDynamics", "GPPosterior",
           "GaussianEnsemble", "GaussianProcess", "IOTransform", "LinearModel", "Transitions", "moment_match"]
