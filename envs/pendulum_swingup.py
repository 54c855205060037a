"""The lecture's pendulum swing-up, exactly as on its slides.

The module exports pure, batched functions -- :func:`dynamics`, :func:`reward`,
:func:`reward_terms` and :func:`observation` -- that take torch tensors (differentiable, any
device) or numpy arrays, and the Gymnasium env steps with the very same functions (on numpy, its
fast path), so the physics and the reward exist once.

Notation: ``state`` is ``(..., 2)`` = ``[phi, phi_dot]`` with ``phi = 0`` upright and ``phi`` not
wrapped; ``action`` is ``(..., 1)`` (torque, N m); leading dimensions are batch dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from envs._common import Array, EnvModel, check_env_args, check_params, ops, validate_action

ObsMode = Literal["sincos", "angle"]
OBS_MODES: tuple[str, ...] = ("sincos", "angle")

#: Weights of the lecture's reward r = -x^T diag(1, 0.1) x - 0.2 u^2.
ANGLE_WEIGHT = 1.0
VELOCITY_WEIGHT = 0.1
CONTROL_WEIGHT = 0.2


@dataclass(frozen=True)
class PendulumParams:
    """Physical constants of the pendulum; the defaults are the lecture's example."""

    m: float = 1.0
    """Point mass at the tip (kg)."""
    l: float = 1.0
    """Rod length (m)."""
    g: float = 9.81
    """Gravitational acceleration (m/s^2)."""
    mu: float = 0.05
    """Viscous friction coefficient (N m s)."""
    dt: float = 0.05
    """Time step of the second-order Taylor integration (s)."""
    max_torque: float = 3.0
    """Torque limit (N m); below m g l, so the pendulum cannot be lifted straight up."""

    def __post_init__(self) -> None:
        check_params(self, ("m", "l", "g", "dt", "max_torque"), ("mu",))


def wrap_angle(phi: Array) -> Array:
    """Wraps angles into ``[-pi, pi)``.

    Args:
        phi: angles, any shape.

    Returns:
        Wrapped angles, same shape.
    """
    return ops(phi).remainder(phi + math.pi, 2 * math.pi) - math.pi


def angular_acceleration(state: Array, action: Array, params: PendulumParams = PendulumParams()) -> Array:
    """phi_ddot = (-mu phi_dot + m g l sin(phi) + u) / (m l^2), with u clipped to the torque limit.

    Args:
        state: ``(..., 2)`` states ``[phi, phi_dot]``.
        action: ``(..., 1)`` torques.
        params: physical constants.

    Returns:
        ``(...,)`` angular accelerations.
    """
    phi, phi_dot = state[..., 0], state[..., 1]
    xp = ops(state)
    u = xp.clip(action[..., 0], -params.max_torque, params.max_torque)
    m, l, g = params.m, params.l, params.g
    return (-params.mu * phi_dot + m * g * l * xp.sin(phi) + u) / (m * l * l)


def dynamics(state: Array, action: Array, params: PendulumParams = PendulumParams()) -> Array:
    """One step of the lecture's second-order Taylor integration.

    phi' = phi + dt phi_dot + dt^2/2 phi_ddot,  phi_dot' = phi_dot + dt phi_ddot.

    Args:
        state: ``(..., 2)`` states ``[phi, phi_dot]``.
        action: ``(..., 1)`` torques; clipped to ``[-max_torque, max_torque]``.
        params: physical constants.

    Returns:
        ``(..., 2)`` next states (``phi`` not wrapped).
    """
    if isinstance(state, torch.Tensor):
        # the same step regrouped as state @ M' + sin(phi) a + clip(u) b, the friction folded into
        # M': planners call this T times per rollout and, at this size, every tensor op is overhead
        M, a, b = _torch_step_constants(state, params)
        u = torch.clamp(action, -params.max_torque, params.max_torque)
        return torch.addcmul(torch.addcmul(state @ M, torch.sin(state[..., :1]), a), u, b)
    acc = angular_acceleration(state, action, params)
    dt = params.dt
    return state @ np.array([[1.0, 0.0], [dt, 1.0]]) + acc[..., None] * np.array([0.5 * dt * dt, dt])


_STEP_CACHE: dict[tuple[object, ...], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}


def _torch_step_constants(
    like: torch.Tensor, params: PendulumParams
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``M' (2, 2)``, ``a (2,)`` and ``b (2,)`` of :func:`dynamics`' torch path (cached per dtype/device).

    With ``v = [dt^2 / 2, dt]`` and ``phi_ddot = (-mu phi_dot + m g l sin(phi) + u) / (m l^2)``,
    the Taylor step ``[phi + dt phi_dot, phi_dot] + phi_ddot v`` equals
    ``state @ M' + sin(phi) a + u b`` for ``M' = [[1, 0], [dt, 1]] - mu / (m l^2) e_2 v^T``,
    ``a = g / l v`` and ``b = v / (m l^2)``.
    """
    key = (like.dtype, like.device, params)
    if key not in _STEP_CACHE:
        dt, inertia = params.dt, params.m * params.l * params.l
        v = np.array([0.5 * dt * dt, dt])
        M = np.array([[1.0, 0.0], [dt, 1.0]])
        M[1] -= params.mu / inertia * v
        mgl = params.m * params.g * params.l
        _STEP_CACHE[key] = tuple(  # type: ignore[assignment]
            torch.tensor(c, dtype=like.dtype, device=like.device) for c in (M, mgl / inertia * v, v / inertia)
        )
    return _STEP_CACHE[key]


def reward_terms(state: Array, action: Array, params: PendulumParams = PendulumParams()) -> dict[str, Array]:
    """The three terms of r = -wrap(phi)^2 - 0.1 phi_dot^2 - 0.2 u^2 (u clipped).

    Args:
        state: ``(..., 2)`` states before the step.
        action: ``(..., 1)`` torques applied in the step.
        params: physical constants (for the torque limit).

    Returns:
        ``{"reward_angle", "reward_velocity", "reward_control"}``, each ``(...,)``.
    """
    u = ops(action).clip(action[..., 0], -params.max_torque, params.max_torque)
    return {
        "reward_angle": -ANGLE_WEIGHT * wrap_angle(state[..., 0]) ** 2,
        "reward_velocity": -VELOCITY_WEIGHT * state[..., 1] ** 2,
        "reward_control": -CONTROL_WEIGHT * u**2,
    }


def reward(state: Array, action: Array, params: PendulumParams = PendulumParams()) -> Array:
    """The lecture's reward of the state before the step and the action applied.

    Args:
        state: ``(..., 2)`` states before the step.
        action: ``(..., 1)`` torques applied in the step.
        params: physical constants.

    Returns:
        ``(...,)`` rewards; the sum of :func:`reward_terms` in their listed order.
    """
    terms = reward_terms(state, action, params)
    return terms["reward_angle"] + terms["reward_velocity"] + terms["reward_control"]


def observation(state: Array, mode: ObsMode = "sincos") -> Array:
    """Maps states to observations.

    Args:
        state: ``(..., 2)`` states.
        mode: ``"sincos"`` for ``[cos phi, sin phi, phi_dot]`` (``(..., 3)``) or ``"angle"`` for the
            lecture's ``[wrap(phi), phi_dot]`` (``(..., 2)``).

    Returns:
        Observations, ``(..., 3)`` or ``(..., 2)``.
    """
    phi, phi_dot = state[..., 0], state[..., 1]
    xp = ops(state)
    if mode == "sincos":
        return xp.stack((xp.cos(phi), xp.sin(phi), phi_dot))
    if mode == "angle":
        return xp.stack((wrap_angle(phi), phi_dot))
    raise ValueError(f"unknown obs mode {mode!r}; valid: {', '.join(OBS_MODES)}")


def state_from_observation(obs: Array, mode: ObsMode = "sincos") -> Array:
    """Inverts :func:`observation`: ``[cos, sin, phi_dot] -> [phi, phi_dot]`` (phi in [-pi, pi]).

    Args:
        obs: ``(..., 3)`` or ``(..., 2)`` observations of the given mode.
        mode: the observation mode.

    Returns:
        ``(..., 2)`` states.
    """
    xp = ops(obs)
    if mode == "sincos":
        return xp.stack((xp.atan2(obs[..., 1], obs[..., 0]), obs[..., 2]))
    if mode == "angle":
        return xp.stack((obs[..., 0], obs[..., 1]))
    raise ValueError(f"unknown obs mode {mode!r}; valid: {', '.join(OBS_MODES)}")


def state_diff(a: Array, b: Array) -> Array:
    """``a - b`` for states ``(..., 2)``, with the angle difference wrapped into [-pi, pi)."""
    d = a - b
    return ops(d).stack((wrap_angle(d[..., 0]), d[..., 1]))


def energy(state: Array, params: PendulumParams = PendulumParams()) -> Array:
    """Mechanical energy 1/2 m l^2 phi_dot^2 + m g l cos(phi) (upright is the maximum).

    Args:
        state: ``(..., 2)`` states.
        params: physical constants.

    Returns:
        ``(...,)`` energies (J).
    """
    m, l, g = params.m, params.l, params.g
    return 0.5 * m * l * l * state[..., 1] ** 2 + m * g * l * ops(state).cos(state[..., 0])


class PendulumSwingUpEnv(gym.Env[np.ndarray, np.ndarray]):
    r"""## Description

    The pendulum swing-up of the lecture "Optimal Control with Learned Forward Models": a point
    mass on a rod, driven by a torque at the pivot, starts hanging down and has to be swung up and
    balanced. Its torque limit is below ``m g l``, so it cannot be lifted straight up: it must
    pump energy by swinging. The dynamics

    $$\ddot\varphi = (-\mu\dot\varphi + m g l \sin\varphi + u) / (m l^2)$$

    are integrated by the lecture's second-order Taylor step
    $\varphi_{k+1} = \varphi_k + \Delta t\,\dot\varphi_k + \tfrac12\Delta t^2\ddot\varphi_k$,
    $\dot\varphi_{k+1} = \dot\varphi_k + \Delta t\,\ddot\varphi_k$, with $\varphi = 0$ upright.

    ## Action Space

    | Num | Action | Min | Max |
    |-----|--------|-----|-----|
    | 0 | torque u (N m) | -max_torque | max_torque |

    Actions outside the bounds are clipped; a wrong shape or a non-finite action raises
    ``ValueError``.

    ## Observation Space

    ``obs="sincos"`` (default), shape ``(3,)``:

    | Num | Observation | Min | Max |
    |-----|-------------|-----|-----|
    | 0 | cos(phi) | -1 | 1 |
    | 1 | sin(phi) | -1 | 1 |
    | 2 | phi_dot (rad/s) | -inf | inf |

    ``obs="angle"``, shape ``(2,)``: ``[wrap(phi), phi_dot]`` with ``wrap(phi)`` in ``[-pi, pi)``.

    ## Rewards

    $r(x_k, u_k) = -\bar x_k^T \mathrm{diag}(1, 0.1)\,\bar x_k - 0.2 u_k^2$ with
    $\bar x_k = (\mathrm{wrap}(\varphi_k), \dot\varphi_k)$: the state *before* the step and the
    (clipped) action applied. The terms are in ``info`` as ``reward_angle``, ``reward_velocity``
    and ``reward_control`` and sum exactly to the reward. The best possible reward is 0.

    ## Starting State

    ``phi = pi + U(-reset_noise, reset_noise)``, ``phi_dot = U(-reset_noise, reset_noise)``.

    ## Episode End

    No termination; truncation after 200 steps (10 s) through ``max_episode_steps`` of the
    registration.

    ## Arguments

    ``gym.make("mbrl/PendulumSwingUp-v0", m=1.0, l=1.0, g=9.81, mu=0.05, dt=0.05,
    max_torque=3.0, obs="sincos", reset_noise=0.05, render_mode=None)``

    The unwrapped env's ``state`` is the numpy ``[phi, phi_dot]``; it may be set after ``reset``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        m: float = 1.0,
        l: float = 1.0,
        g: float = 9.81,
        mu: float = 0.05,
        dt: float = 0.05,
        max_torque: float = 3.0,
        obs: ObsMode = "sincos",
        reset_noise: float = 0.05,
        render_mode: str | None = None,
    ) -> None:
        check_env_args(obs, OBS_MODES, render_mode, self.metadata["render_modes"], reset_noise)
        self.params = PendulumParams(m=m, l=l, g=g, mu=mu, dt=dt, max_torque=max_torque)
        self.obs_mode: ObsMode = obs
        self.reset_noise = float(reset_noise)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / dt))}

        self.action_space = spaces.Box(-max_torque, max_torque, shape=(1,), dtype=np.float32)
        if obs == "sincos":
            high = np.array([1.0, 1.0, np.inf], dtype=np.float32)
        else:
            high = np.array([math.pi, np.inf], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.state = np.array([math.pi, 0.0])
        self._last_u = 0.0

    def _get_obs(self) -> np.ndarray:
        return observation(self.state, self.obs_mode).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        noise = self.np_random.uniform(-self.reset_noise, self.reset_noise, size=2)
        self.state = np.array([math.pi, 0.0]) + noise
        self._last_u = 0.0
        return self._get_obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        u = validate_action(action, self.action_space)
        state = np.asarray(self.state, dtype=np.float64)
        terms = {k: float(v) for k, v in reward_terms(state, u, self.params).items()}
        rew = terms["reward_angle"] + terms["reward_velocity"] + terms["reward_control"]
        self.state = dynamics(state, u, self.params)
        self._last_u = float(np.clip(u[0], -self.params.max_torque, self.params.max_torque))
        return self._get_obs(), rew, False, False, terms

    def env_model(self) -> EnvModel:
        """This env's exact model (dynamics, reward, state from observation) for planners."""
        params, mode = self.params, self.obs_mode
        return EnvModel(
            dynamics=lambda x, u: dynamics(x, u, params),
            reward=lambda x, u: reward(x, u, params),
            state_from_obs=lambda o: state_from_observation(o, mode),
            state_diff=state_diff,
            state_dim=2,
            action_low=np.array([-params.max_torque]),
            action_high=np.array([params.max_torque]),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return render_pendulum(float(self.state[0]), self._last_u / self.params.max_torque)


def render_pendulum(phi: float, torque_fraction: float, size: int = 256) -> np.ndarray:
    """Draws the pendulum into an RGB image with numpy only (headless, no display needed).

    Args:
        phi: angle, 0 upright.
        torque_fraction: applied torque over the limit, in ``[-1, 1]``; drawn as a bar.
        size: image side in pixels.

    Returns:
        ``(size, size, 3)`` uint8 image.
    """
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    cx = cy = size / 2.0
    length = 0.38 * size
    tip = np.array([cx + length * math.sin(phi), cy - length * math.cos(phi)])
    # distance of each pixel to the rod segment
    d = tip - np.array([cx, cy])
    t = np.clip(((xs - cx) * d[0] + (ys - cy) * d[1]) / (d @ d), 0.0, 1.0)
    dist = np.hypot(xs - (cx + t * d[0]), ys - (cy + t * d[1]))
    img[dist < 0.03 * size] = (204, 77, 77)
    img[np.hypot(xs - tip[0], ys - tip[1]) < 0.06 * size] = (77, 77, 204)
    img[np.hypot(xs - cx, ys - cy) < 0.02 * size] = (0, 0, 0)
    # torque bar along the bottom edge, from the centre
    frac = float(np.clip(torque_fraction, -1.0, 1.0))
    x0, x1 = sorted((cx, cx + frac * 0.45 * size))
    bar = (ys > 0.93 * size) & (ys < 0.97 * size) & (xs >= x0) & (xs <= x1)
    img[bar] = (60, 160, 60)
    return img
