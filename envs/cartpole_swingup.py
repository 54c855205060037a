"""PILCO's cart-pole swing-up (pilco-matlab ``scenarios/cartPole``), with theta = 0 upright.

The module exports pure, batched functions -- :func:`dynamics`, :func:`reward`,
:func:`reward_terms`, :func:`observation` and :func:`energy` -- that take torch tensors
(differentiable, any device) or numpy arrays, and the Gymnasium env steps with the very same
functions (on numpy, its fast path), so the physics and the reward exist once.

Notation: ``state`` is ``(..., 4)`` = ``[x, x_dot, theta, theta_dot]`` with ``theta = 0`` upright,
``theta = pi`` hanging and ``theta`` not wrapped; ``action`` is ``(..., 1)`` (force on the cart, N);
leading dimensions are batch dimensions.

Geometry: the cart's pivot is at ``(x, 0)``, the pole a uniform rod of length ``l`` whose tip is at
``(x - l sin theta, l cos theta)``. pilco-matlab's ``dynamics_cp.m`` measures its angle
``theta_pilco`` from hanging, tip at ``(x + l sin theta_pilco, -l cos theta_pilco)``, so
``theta = theta_pilco - pi`` (same direction of rotation), and orders its state
``[x, x_dot, theta_dot, theta]``.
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
from envs.pendulum_swingup import wrap_angle

ObsMode = Literal["state", "trig"]
OBS_MODES: tuple[str, ...] = ("state", "trig")

#: Butcher's explicit 7-stage Runge-Kutta method of order 6 (Butcher 1964, "On Runge-Kutta
#: processes of high order"): rows of ``a_ij`` and the weights ``b_j``. Order 6 is checked in the
#: tests (halving the sub-step shrinks the error about 2^6-fold). Chosen over RK4 because it reaches
#: the accuracy target (one step within 1e-7 of a tight ``solve_ivp``) with 12 sub-steps, 84
#: derivative evaluations, where RK4 needs about 50 sub-steps, 200 evaluations.
_RK6_A: tuple[tuple[float, ...], ...] = (
    (),
    (1 / 3,),
    (0.0, 2 / 3),
    (1 / 12, 1 / 3, -1 / 12),
    (-1 / 16, 9 / 8, -3 / 16, -3 / 8),
    (0.0, 9 / 8, -3 / 8, -3 / 4, 1 / 2),
    (9 / 44, -9 / 11, 63 / 44, 18 / 11, 0.0, -16 / 11),
)
_RK6_B: tuple[float, ...] = (11 / 120, 0.0, 27 / 40, 27 / 40, -4 / 15, -4 / 15, 11 / 120)


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants of the cart-pole; the defaults are pilco-matlab's ``dynamics_cp.m``."""

    cart_mass: float = 0.5
    """Mass of the cart, M (kg)."""
    pole_mass: float = 0.5
    """Mass of the pole, m (kg), a uniform rod."""
    pole_length: float = 0.5
    """Full length of the pole, l (m); its centre of mass is at l / 2."""
    friction: float = 0.1
    """Viscous friction between cart and ground, b (N s/m)."""
    g: float = 9.82
    """Gravitational acceleration (m/s^2)."""
    dt: float = 0.1
    """Time step (s); the force is held constant over it (zero-order hold)."""
    max_force: float = 10.0
    """Force limit (N)."""
    substeps: int = 12
    """Sub-steps of the sixth-order Runge-Kutta integration per time step."""
    reward_width: float = 0.25
    """Width of the saturating reward in the tip distance (m), PILCO's ``cost.width``."""

    def __post_init__(self) -> None:
        check_params(self, ("cart_mass", "pole_mass", "pole_length", "g", "dt", "max_force", "reward_width"),
                     ("friction",))
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"CartPoleParams.substeps must be an int >= 1, got {self.substeps!r}")


def derivative(state: Array, force: Array, params: CartPoleParams = CartPoleParams()) -> Array:
    """The time derivative of the state under a force (the force is *not* clipped here).

    With ``s = sin theta``, ``c = cos theta``, M, m, l, b, g as in :class:`CartPoleParams`
    (Lagrange's equations of a cart with a uniform rod pendulum, pilco-matlab's ``dynamics_cp.m``
    with ``theta_pilco = theta + pi``):

        x_ddot     = (4 (u - b x_dot) + 3 m g s c - 2 m l theta_dot^2 s) / (4 (M + m) - 3 m c^2)
        theta_ddot = 3 / (2 l) (g s + c x_ddot)

    the second being the pole's equation ``l^2/3 theta_ddot - l/2 c x_ddot = g l/2 s`` solved for
    ``theta_ddot``; eliminating ``x_ddot`` gives pilco's form
    ``(6 (u - b x_dot) c - 3 m l theta_dot^2 s c + 6 (M + m) g s) / (l (4 (M + m) - 3 m c^2))``.

    Args:
        state: ``(..., 4)`` states ``[x, x_dot, theta, theta_dot]``.
        force: ``(...,)`` forces on the cart (N).
        params: physical constants.

    Returns:
        ``(..., 4)`` derivatives ``[x_dot, x_ddot, theta_dot, theta_ddot]``.
    """
    xp = ops(state)
    v, theta, w = state[..., 1], state[..., 2], state[..., 3]
    s, c = xp.sin(theta), xp.cos(theta)
    big_m, m, ell, g = params.cart_mass, params.pole_mass, params.pole_length, params.g
    numerator = 4.0 * (force - params.friction * v) + (3.0 * m * g) * (s * c) - (2.0 * m * ell) * (w * w * s)
    x_ddot = numerator / (4.0 * (big_m + m) - (3.0 * m) * (c * c))
    theta_ddot = (1.5 / ell) * (g * s + c * x_ddot)
    return xp.stack((v, x_ddot, w, theta_ddot))


def dynamics(state: Array, action: Array, params: CartPoleParams = CartPoleParams()) -> Array:
    """One time step: the force clipped and held, ``substeps`` steps of Butcher's RK6.

    Args:
        state: ``(..., 4)`` states ``[x, x_dot, theta, theta_dot]``.
        action: ``(..., 1)`` forces; clipped to ``[-max_force, max_force]``.
        params: physical constants.

    Returns:
        ``(..., 4)`` next states (``theta`` not wrapped).
    """
    u = ops(action).clip(action[..., 0], -params.max_force, params.max_force)
    h = params.dt / params.substeps
    y = state
    for _ in range(params.substeps):
        ks: list[Array] = []
        for row in _RK6_A:
            stage = y
            for a, k in zip(row, ks):
                if a != 0.0:
                    stage = stage + (h * a) * k
            ks.append(derivative(stage, u, params))
        for b, k in zip(_RK6_B, ks):
            if b != 0.0:
                y = y + (h * b) * k
    return y


def reward_terms(state: Array, action: Array, params: CartPoleParams = CartPoleParams()) -> dict[str, Array]:
    """PILCO's saturating reward of the tip distance: ``-(1 - exp(-d^2 / (2 w^2)))``.

    ``d^2 = (x - l sin theta)^2 + l^2 (1 - cos theta)^2`` is the squared distance of the tip
    ``(x - l sin theta, l cos theta)`` to the upright tip ``(0, l)``; ``w`` is ``reward_width``.

    Args:
        state: ``(..., 4)`` states before the step.
        action: ``(..., 1)`` forces applied in the step (the reward does not depend on them).
        params: physical constants.

    Returns:
        ``{"reward_tip"}``, ``(...,)``, in ``(-1, 0]``.
    """
    del action  # PILCO's cart-pole loss has no control term: the force limit bounds it
    xp = ops(state)
    ell, theta = params.pole_length, state[..., 2]
    d2 = (state[..., 0] - ell * xp.sin(theta)) ** 2 + (ell * ell) * (1.0 - xp.cos(theta)) ** 2
    scaled = d2 * (-0.5 / params.reward_width**2)
    return {"reward_tip": _expm1(scaled)}


def _expm1(a: Array) -> Array:
    """``exp(a) - 1``, which is ``-(1 - exp(a))`` without the cancellation near the target."""
    if isinstance(a, torch.Tensor):
        return torch.expm1(a)
    return np.expm1(a)


def reward(state: Array, action: Array, params: CartPoleParams = CartPoleParams()) -> Array:
    """The reward of the state before the step and the action applied.

    Args:
        state: ``(..., 4)`` states before the step.
        action: ``(..., 1)`` forces applied in the step.
        params: physical constants.

    Returns:
        ``(...,)`` rewards; the sum of :func:`reward_terms`.
    """
    return reward_terms(state, action, params)["reward_tip"]


def observation(state: Array, mode: ObsMode = "state") -> Array:
    """Maps states to observations.

    Args:
        state: ``(..., 4)`` states.
        mode: ``"state"`` for the state itself (``(..., 4)``, ``theta`` not wrapped) or ``"trig"``
            for ``[x, x_dot, cos theta, sin theta, theta_dot]`` (``(..., 5)``).

    Returns:
        Observations, ``(..., 4)`` or ``(..., 5)``.
    """
    xp = ops(state)
    if mode == "state":
        return state * 1.0  # a copy, never a view of the caller's state
    if mode == "trig":
        theta = state[..., 2]
        return xp.stack((state[..., 0], state[..., 1], xp.cos(theta), xp.sin(theta), state[..., 3]))
    raise ValueError(f"unknown obs mode {mode!r}; valid: {', '.join(OBS_MODES)}")


def state_from_observation(obs: Array, mode: ObsMode = "state") -> Array:
    """Inverts :func:`observation` (for ``"trig"``, ``theta`` comes back in ``[-pi, pi]``).

    Args:
        obs: ``(..., 4)`` or ``(..., 5)`` observations of the given mode.
        mode: the observation mode.

    Returns:
        ``(..., 4)`` states.
    """
    xp = ops(obs)
    if mode == "state":
        return obs * 1.0
    if mode == "trig":
        return xp.stack((obs[..., 0], obs[..., 1], xp.atan2(obs[..., 3], obs[..., 2]), obs[..., 4]))
    raise ValueError(f"unknown obs mode {mode!r}; valid: {', '.join(OBS_MODES)}")


def state_diff(a: Array, b: Array) -> Array:
    """``a - b`` for states ``(..., 4)``, with the angle difference wrapped into [-pi, pi)."""
    d = a - b
    return ops(d).stack((d[..., 0], d[..., 1], wrap_angle(d[..., 2]), d[..., 3]))


def energy(state: Array, params: CartPoleParams = CartPoleParams()) -> Array:
    """Mechanical energy (J), zero potential at the pivot's height (pilco's ``dynamics_cp(t, z)``).

    ``E = (M + m) x_dot^2 / 2 - m l x_dot theta_dot cos(theta) / 2 + m l^2 theta_dot^2 / 6
    + m g l cos(theta) / 2``.

    Args:
        state: ``(..., 4)`` states.
        params: physical constants.

    Returns:
        ``(...,)`` energies.
    """
    big_m, m, ell, g = params.cart_mass, params.pole_mass, params.pole_length, params.g
    v, c, w = state[..., 1], ops(state).cos(state[..., 2]), state[..., 3]
    kinetic = 0.5 * (big_m + m) * v * v - 0.5 * m * ell * v * w * c + m * ell * ell * w * w / 6.0
    return kinetic + 0.5 * m * g * ell * c


class CartPoleSwingUpEnv(gym.Env[np.ndarray, np.ndarray]):
    r"""## Description

    PILCO's cart-pole swing-up (Deisenroth & Rasmussen 2011; pilco-matlab's
    ``scenarios/cartPole``): a uniform rod (mass m, length l) hinged on a cart (mass M) that a
    horizontal force pushes along an unbounded track with viscous friction b. The pole starts
    hanging down and has to be swung up and balanced with its tip above ``x = 0``. With
    $s = \sin\theta$, $c = \cos\theta$ and $\theta = 0$ upright,

    $$\ddot x = \frac{4(u - b\dot x) + 3 m g s c - 2 m l \dot\theta^2 s}{4(M + m) - 3 m c^2},
    \qquad \ddot\theta = \frac{3}{2l}\,(g s + c\,\ddot x),$$

    which is pilco-matlab's ``dynamics_cp.m`` with $\theta = \theta_\text{pilco} - \pi$. The force
    is held constant over each step of ``dt = 0.1`` s, integrated by ``substeps = 12`` steps of a
    sixth-order Runge-Kutta method (within 1e-7 of ``solve_ivp`` at tolerance 1e-12 for
    $|\dot\theta| \le 12$ rad/s).

    ## Action Space

    | Num | Action | Min | Max |
    |-----|--------|-----|-----|
    | 0 | force u on the cart (N) | -max_force | max_force |

    Actions outside the bounds are clipped; a wrong shape or a non-finite action raises
    ``ValueError``.

    ## Observation Space

    ``obs="state"`` (default), shape ``(4,)``: the state.

    | Num | Observation | Min | Max |
    |-----|-------------|-----|-----|
    | 0 | cart position x (m) | -inf | inf |
    | 1 | cart velocity x_dot (m/s) | -inf | inf |
    | 2 | pole angle theta (rad), 0 upright, not wrapped | -inf | inf |
    | 3 | pole angular velocity theta_dot (rad/s) | -inf | inf |

    ``theta`` is not wrapped: the start, hanging, sits at the wrap point, where a wrapped angle
    would jump between ``-pi`` and ``pi``.

    ``obs="trig"``, shape ``(5,)``: ``[x, x_dot, cos theta, sin theta, theta_dot]``.

    ## Rewards

    $r(x_k, u_k) = -(1 - \exp(-d_k^2 / (2 \cdot 0.25^2)))$ with
    $d_k^2 = (x_k - l\sin\theta_k)^2 + l^2 (1 - \cos\theta_k)^2$ the squared distance of the tip
    $(x - l\sin\theta,\ l\cos\theta)$ to the upright tip $(0, l)$, for the state *before* the step
    (PILCO's loss ``loss_cp.m`` with ``cost.width = 0.25``; PILCO sums it over the states after
    each step). The term is in ``info`` as ``reward_tip``. The reward is in ``(-1, 0]``: 0
    upright at ``x = 0``, about ``-1`` hanging.

    ## Starting State

    ``[x, x_dot, theta, theta_dot] ~ N([0, 0, pi, 0], reset_noise^2 I)``, ``reset_noise = 0.1``
    (PILCO's ``mu0``, ``S0``).

    ## Episode End

    No termination (the track has no ends); truncation after 40 steps (PILCO's 4 s) through
    ``max_episode_steps`` of the registration.

    ## Arguments

    ``gym.make("mbrl/CartPoleSwingUp-v0", cart_mass=0.5, pole_mass=0.5, pole_length=0.5,
    friction=0.1, g=9.82, dt=0.1, max_force=10.0, substeps=12, reward_width=0.25, obs="state",
    reset_noise=0.1, render_mode=None)``

    The unwrapped env's ``state`` is the numpy ``[x, x_dot, theta, theta_dot]``; it may be set
    after ``reset``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        cart_mass: float = 0.5,
        pole_mass: float = 0.5,
        pole_length: float = 0.5,
        friction: float = 0.1,
        g: float = 9.82,
        dt: float = 0.1,
        max_force: float = 10.0,
        substeps: int = 12,
        reward_width: float = 0.25,
        obs: ObsMode = "state",
        reset_noise: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        check_env_args(obs, OBS_MODES, render_mode, self.metadata["render_modes"], reset_noise)
        self.params = CartPoleParams(
            cart_mass=cart_mass, pole_mass=pole_mass, pole_length=pole_length, friction=friction, g=g,
            dt=dt, max_force=max_force, substeps=substeps, reward_width=reward_width,
        )
        self.obs_mode: ObsMode = obs
        self.reset_noise = float(reset_noise)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": max(1, int(round(1.0 / dt)))}

        self.action_space = spaces.Box(-max_force, max_force, shape=(1,), dtype=np.float32)
        if obs == "state":
            high = np.full(4, np.inf, dtype=np.float32)
        else:
            high = np.array([np.inf, np.inf, 1.0, 1.0, np.inf], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.state = np.array([0.0, 0.0, math.pi, 0.0])
        self._last_u = 0.0

    def _get_obs(self) -> np.ndarray:
        return observation(self.state, self.obs_mode).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        noise = self.np_random.normal(0.0, self.reset_noise, size=4)
        self.state = np.array([0.0, 0.0, math.pi, 0.0]) + noise
        self._last_u = 0.0
        return self._get_obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        u = validate_action(action, self.action_space)
        state = np.asarray(self.state, dtype=np.float64)
        terms = {k: float(v) for k, v in reward_terms(state, u, self.params).items()}
        rew = terms["reward_tip"]
        self.state = dynamics(state, u, self.params)
        self._last_u = float(np.clip(u[0], -self.params.max_force, self.params.max_force))
        return self._get_obs(), rew, False, False, terms

    def env_model(self) -> EnvModel:
        """This env's exact model (dynamics, reward, state from observation) for planners."""
        params, mode = self.params, self.obs_mode
        return EnvModel(
            dynamics=lambda x, u: dynamics(x, u, params),
            reward=lambda x, u: reward(x, u, params),
            state_from_obs=lambda o: state_from_observation(o, mode),
            state_diff=state_diff,
            state_dim=4,
            action_low=np.array([-params.max_force]),
            action_high=np.array([params.max_force]),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return render_cartpole(
            float(self.state[0]), float(self.state[2]), self._last_u / self.params.max_force,
            self.params.pole_length,
        )


def render_cartpole(
    x: float, theta: float, force_fraction: float, pole_length: float = 0.5, size: int = 256
) -> np.ndarray:
    """Draws the cart-pole into an RGB image with numpy only (headless, no display needed).

    The view is 2.5 m wide, centred on ``x = 0``; a cart outside it is not drawn.

    Args:
        x: cart position (m).
        theta: pole angle, 0 upright.
        force_fraction: applied force over the limit, in ``[-1, 1]``; drawn as a bar.
        pole_length: pole length (m).
        size: image side in pixels.

    Returns:
        ``(size, size, 3)`` uint8 image.
    """
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    scale = size / 2.5  # pixels per metre
    cx, cy = size / 2.0 + scale * x, 0.55 * size
    img[np.abs(ys - cy - 0.04 * size) < 0.004 * size] = (0, 0, 0)  # track
    tip = np.array([cx - scale * pole_length * math.sin(theta), cy - scale * pole_length * math.cos(theta)])
    img[(np.abs(xs - cx) < 0.08 * size) & (np.abs(ys - cy) < 0.035 * size)] = (60, 60, 60)  # cart
    d = tip - np.array([cx, cy])
    t = np.clip(((xs - cx) * d[0] + (ys - cy) * d[1]) / max(float(d @ d), 1e-12), 0.0, 1.0)
    dist = np.hypot(xs - (cx + t * d[0]), ys - (cy + t * d[1]))
    img[dist < 0.015 * size] = (204, 77, 77)
    img[np.hypot(xs - tip[0], ys - tip[1]) < 0.03 * size] = (77, 77, 204)
    # target: the upright tip above x = 0
    target = (size / 2.0, cy - scale * pole_length)
    img[(np.abs(xs - target[0]) < 0.004 * size) & (np.abs(ys - target[1]) < 0.03 * size)] = (0, 160, 0)
    img[(np.abs(ys - target[1]) < 0.004 * size) & (np.abs(xs - target[0]) < 0.03 * size)] = (0, 160, 0)
    # force bar along the bottom edge, from the centre
    frac = float(np.clip(force_fraction, -1.0, 1.0))
    x0, x1 = sorted((size / 2.0, size / 2.0 + frac * 0.45 * size))
    img[(ys > 0.93 * size) & (ys < 0.97 * size) & (xs >= x0) & (xs <= x1)] = (60, 160, 60)
    return img
