"""Optimal control on batched torch tensors: pure functions that minimise cost.

They know nothing of envs, agents or logging; see :mod:`mbrl_agents.types` for the notation.
"""

from __future__ import annotations

from mbrl_agents.control.derivatives import linearize, quadratize, quadratize_final
from mbrl_agents.control.ilqr import ILQRConfig, box_qp, ilqr
from mbrl_agents.control.lqr import (
    InfiniteLQRResult,
    LQRResult,
    finite_horizon_lqr,
    infinite_horizon_lqr,
    lqr_rollout,
)
from mbrl_agents.control.rollout import rollout, trajectory_cost
from mbrl_agents.control.sampling import CEMConfig, ICEMConfig, MPPIConfig, cem, coloured_noise, icem, mppi

__all__ = [
    "CEMConfig",
    "ICEMConfig",
    "MPPIConfig",
    "cem",
    "coloured_noise",
    "icem",
    "mppi",
    "ILQRConfig",
    "InfiniteLQRResult",
    "LQRResult",
    "box_qp",
    "finite_horizon_lqr",
    "ilqr",
    "infinite_horizon_lqr",
    "linearize",
    "lqr_rollout",
    "quadratize",
    "quadratize_final",
    "rollout",
    "trajectory_cost",
]
