"""Agents with Stable-Baselines3's interface.

So far: planners on an env's exact model (the oracles that define the normalised score) and the
uniform-random policy (its zero point). The model-learning agents come next.
"""

from __future__ import annotations

from mbrl_agents.agents.oracle import CEMOracle, ILQROracle, RandomAgent

__all__ = ["CEMOracle", "ILQROracle", "RandomAgent"]
