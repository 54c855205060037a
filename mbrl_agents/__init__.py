"""mbrl_agents: model-based reinforcement learning with learned forward models and optimal control.

Importing the package registers the ``mbrl/`` Gymnasium envs (see :mod:`envs`).
"""

from __future__ import annotations

import envs as _envs  # noqa: F401  - registers the mbrl/ env ids with Gymnasium
from mbrl_agents.agents import ILQR, LQR, MBPO, PETS  # noqa: E402

__version__ = "0.1.0"

__all__ = ["ILQR", "LQR", "MBPO", "PETS", "__version__"]
