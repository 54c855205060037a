"""Gymnasium envs of mbrl_agents, registered under the namespace ``mbrl/`` on import.

| id | module | what |
|---|---|---|
| ``mbrl/PendulumSwingUp-v0`` | :mod:`envs.pendulum_swingup` | the lecture's pendulum swing-up |
| ``mbrl/LinearQuadratic-v0`` | :mod:`envs.linear_quadratic` | x' = Ax + Bu + c, LQR-optimal |
| ``mbrl/BallPaddle-v0`` | :mod:`envs.ball_paddle` | MuJoCo: a SCARA arm keeps a ball bouncing on a paddle |
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from envs.ball_paddle import BallPaddleEnv
from envs.linear_quadratic import LinearQuadraticEnv
from envs.pendulum_swingup import PendulumSwingUpEnv

__all__ = ["ENV_IDS", "BallPaddleEnv", "LinearQuadraticEnv", "PendulumSwingUpEnv"]

_SPECS = {
    "mbrl/PendulumSwingUp-v0": ("envs.pendulum_swingup:PendulumSwingUpEnv", 200),
    "mbrl/LinearQuadratic-v0": ("envs.linear_quadratic:LinearQuadraticEnv", 100),
    "mbrl/BallPaddle-v0": ("envs.ball_paddle:BallPaddleEnv", 500),
}
#: The ids this package registers.
ENV_IDS: tuple[str, ...] = tuple(_SPECS)

for _env_id, (_entry_point, _steps) in _SPECS.items():
    if _env_id not in registry:  # importing twice (or reloading) must not warn
        register(id=_env_id, entry_point=_entry_point, max_episode_steps=_steps)
