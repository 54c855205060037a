"""Exact torch models of Gymnasium's own envs, for planners (oracles) on envs we do not ship.

Each function reproduces the env's ``step`` in batched torch (checked against Gymnasium in the
tests). :func:`env_model` finds the model of any env: its own ``env_model()`` method (our
``mbrl/`` envs) or an entry here, keyed by the Gymnasium id.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from envs._common import EnvModel
from envs.pendulum_swingup import state_diff as angle_state_diff
from envs.pendulum_swingup import wrap_angle


def pendulum_v1_model(env: gym.Env) -> EnvModel:
    """Gymnasium's ``Pendulum-v1`` (theta = 0 upright, observation [cos, sin, theta_dot]).

    theta_dot' = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt, -8, 8),
    theta' = theta + theta_dot' dt, reward -(wrap(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2).
    """
    base = env.unwrapped
    g, m, length, dt = float(base.g), float(base.m), float(base.l), float(base.dt)  # type: ignore[attr-defined]
    max_torque, max_speed = float(base.max_torque), float(base.max_speed)  # type: ignore[attr-defined]

    def dynamics(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th, thdot = x[..., 0], x[..., 1]
        uu = torch.clamp(u[..., 0], -max_torque, max_torque)
        acc = 3 * g / (2 * length) * torch.sin(th) + 3.0 / (m * length**2) * uu
        new_thdot = torch.clamp(thdot + acc * dt, -max_speed, max_speed)
        return torch.stack((th + new_thdot * dt, new_thdot), dim=-1)

    def reward(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        uu = torch.clamp(u[..., 0], -max_torque, max_torque)
        return -(wrap_angle(x[..., 0]) ** 2 + 0.1 * x[..., 1] ** 2 + 0.001 * uu**2)

    def state_from_obs(o: torch.Tensor) -> torch.Tensor:
        return torch.stack((torch.atan2(o[..., 1], o[..., 0]), o[..., 2]), dim=-1)

    return EnvModel(dynamics, reward, state_from_obs, angle_state_diff, 2,
                    np.array([-max_torque]), np.array([max_torque]))


KNOWN_MODELS: dict[str, Callable[[gym.Env], EnvModel]] = {"Pendulum-v1": pendulum_v1_model}


def env_model(env: gym.Env) -> EnvModel:
    """The exact model of ``env``: its own ``env_model()``, else a known Gymnasium one.

    Raises:
        ValueError: if the env exports none (name the env and what is supported).
    """
    base = env.unwrapped
    if hasattr(base, "env_model"):
        return base.env_model()  # type: ignore[no-any-return]
    env_id = env.spec.id if env.spec is not None else type(base).__name__
    if env_id in KNOWN_MODELS:
        return KNOWN_MODELS[env_id](env)
    raise ValueError(
        f"{env_id} exports no model for planning; supported: the mbrl/ envs and {', '.join(KNOWN_MODELS)}"
    )


__all__ = ["KNOWN_MODELS", "env_model", "pendulum_v1_model"]
