"""Gymnasium envs of mbrl_agents, registered under the namespace ``mbrl/`` on import.

| id | module | what |
|---|---|---|
| ``mbrl/PendulumSwingUp-v0`` | :mod:`envs.pendulum_swingup` | the lecture's pendulum swing-up |
| ``mbrl/LinearQuadratic-v0`` | :mod:`envs.linear_quadratic` | x' = Ax + Bu + c, LQR-optimal |
| ``mbrl/CartPoleSwingUp-v0`` | :mod:`envs.cartpole_swingup` | PILCO's cart-pole swing-up |
| ``mbrl/BallPaddle-v0`` | :mod:`envs.ball_paddle` | MuJoCo: a SCARA arm keeps a ball bouncing on a paddle |

Registration is by string entry points, so importing this package loads no env module (and no
MuJoCo): ``gym.make`` imports the one it needs. The env classes are attributes of the package all
the same, imported on first access (``envs.BallPaddleEnv``). ``mbrl/BallPaddle-v0`` needs the
``mujoco`` extra: without it, making it raises one :class:`ImportError` that says what to install.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from gymnasium.envs.registration import register, registry

if TYPE_CHECKING:
    from envs.ball_paddle import BallPaddleEnv
    from envs.cartpole_swingup import CartPoleSwingUpEnv
    from envs.linear_quadratic import LinearQuadraticEnv
    from envs.pendulum_swingup import PendulumSwingUpEnv

__all__ = ["ENV_IDS", "BallPaddleEnv", "CartPoleSwingUpEnv", "LinearQuadraticEnv", "PendulumSwingUpEnv"]

_SPECS = {
    "mbrl/PendulumSwingUp-v0": ("envs.pendulum_swingup:PendulumSwingUpEnv", 200),
    "mbrl/LinearQuadratic-v0": ("envs.linear_quadratic:LinearQuadraticEnv", 100),
    "mbrl/CartPoleSwingUp-v0": ("envs.cartpole_swingup:CartPoleSwingUpEnv", 40),
    "mbrl/BallPaddle-v0": ("envs.ball_paddle:BallPaddleEnv", 500),
}
#: The ids this package registers.
ENV_IDS: tuple[str, ...] = tuple(_SPECS)

#: Lazily imported attributes: name -> module that defines it (the registry's entry points).
_LAZY: dict[str, str] = {entry.split(":")[1]: entry.split(":")[0] for entry, _ in _SPECS.values()}

for _env_id, (_entry_point, _steps) in _SPECS.items():
    if _env_id not in registry:  # importing twice (or reloading) must not warn
        register(id=_env_id, entry_point=_entry_point, max_episode_steps=_steps)


def __getattr__(name: str) -> Any:
    """The env classes, imported on first access (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
