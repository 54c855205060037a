"""Agents with Stable-Baselines3's interface.

| agent | ``--algo`` | model | planner |
|---|---|---|---|
| :class:`LQR` | ``lqr`` | least-squares linear | affine LQR (finite or infinite horizon) |
| :class:`ILQR` | ``ilqr`` | probabilistic ensemble (mean) | iLQR-MPC with tube feedback |
| :class:`PETS` | ``pets`` | probabilistic ensemble (TS-infinity) | iCEM / CEM / MPPI MPC |
| :class:`MBPO` | ``mbpo`` | probabilistic ensemble (TS-1 branched rollouts) | SAC on real + model data |
| :class:`PILCO` | ``pilco`` | SE-ARD GP per state dim (moment matching) | RBF policy, analytic gradient |

Plus the planners on an env's exact model (the oracles that define the normalised score) and
the uniform-random policy (its zero point).
"""

from __future__ import annotations

from mbrl_agents.agents.base import ModelBasedAlgorithm, PlannerPolicy, PlanningError
from mbrl_agents.agents.ilqr_mpc import ILQR
from mbrl_agents.agents.lqr import LQR
from mbrl_agents.agents.mbpo import MBPO
from mbrl_agents.agents.oracle import CEMOracle, ILQROracle, RandomAgent, ScriptedOracle
from mbrl_agents.agents.pets import PETS
from mbrl_agents.agents.pilco import PILCO

__all__ = ["ILQR", "LQR", "MBPO", "PETS", "PILCO",
           "CEMOracle", "ILQROracle", "ModelBasedAlgorithm", "PlannerPolicy",
           "PlanningError", "RandomAgent", "ScriptedOracle"]
