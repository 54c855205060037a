"""mbrl_agents: model-based reinforcement learning with learned forward models and optimal control.

Importing the package registers the ``mbrl/`` Gymnasium envs (see :mod:`envs`).
"""

from __future__ import annotations

import envs as _envs  # noqa: F401  - registers the mbrl/ env ids with Gymnasium

__version__ = "0.1.0"

__all__ = ["__version__"]
