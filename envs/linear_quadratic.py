"""A linear-quadratic system on which LQR is provably optimal.

x' = A x + B u + c (+ optional Gaussian process noise), r = -x^T Q x - u^T R u.

The module exports pure, batched :func:`dynamics` and :func:`reward` for torch tensors
(differentiable, any device) or numpy arrays; the env steps with the same functions. Notation:
``state`` ``(..., n)``, ``action`` ``(..., m)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from numpy.typing import ArrayLike

from envs._common import Array, EnvModel, ops, plain_diff, validate_action

#: The default system: two coupled, open-loop unstable second-order systems (spectral radius
#: about 1.07), sampled at 0.1 s, with a constant drift c != 0.
DEFAULT_A = np.array(
    [
        [1.0, 0.1, 0.0, 0.0],
        [0.03, 1.0, 0.02, 0.0],
        [0.0, 0.0, 1.0, 0.1],
        [0.02, 0.0, 0.04, 1.0],
    ]
)
DEFAULT_B = np.array([[0.005, 0.0], [0.1, 0.0], [0.0, 0.005], [0.02, 0.1]])
DEFAULT_C = np.array([0.0, 0.05, 0.0, -0.03])
DEFAULT_Q = np.diag([1.0, 0.1, 1.0, 0.1])
DEFAULT_R = 0.1 * np.eye(2)
#: Bounds of the action box; far above the LQR optimum from the reset distribution (max |u|
#: about 6, checked in the tests), so the box never binds for the optimal policy.
DEFAULT_ACTION_BOUND = 10.0


def _matrix(value: ArrayLike, name: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class LQParams:
    """The matrices of x' = A x + B u + c, r = -x^T Q x - u^T R u (float64, read-only)."""

    A: np.ndarray = field(default_factory=lambda: DEFAULT_A.copy())
    """State matrix ``(n, n)``."""
    B: np.ndarray = field(default_factory=lambda: DEFAULT_B.copy())
    """Input matrix ``(n, m)``."""
    c: np.ndarray = field(default_factory=lambda: DEFAULT_C.copy())
    """Constant drift ``(n,)``."""
    Q: np.ndarray = field(default_factory=lambda: DEFAULT_Q.copy())
    """State cost ``(n, n)``, symmetric positive semi-definite."""
    R: np.ndarray = field(default_factory=lambda: DEFAULT_R.copy())
    """Action cost ``(m, m)``, symmetric positive definite."""

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (n, n), got shape {A.shape}")
        n = A.shape[0]
        B = np.asarray(self.B, dtype=np.float64)
        if B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"B must have shape ({n}, m), got {B.shape}")
        m = B.shape[1]
        object.__setattr__(self, "A", _matrix(A, "A", (n, n)))
        object.__setattr__(self, "B", _matrix(B, "B", (n, m)))
        object.__setattr__(self, "c", _matrix(self.c, "c", (n,)))
        object.__setattr__(self, "Q", _matrix(self.Q, "Q", (n, n)))
        object.__setattr__(self, "R", _matrix(self.R, "R", (m, m)))
        for name in ("Q", "R"):
            mat = getattr(self, name)
            if not np.allclose(mat, mat.T):
                raise ValueError(f"{name} must be symmetric")
        if np.linalg.eigvalsh(self.Q).min() < -1e-12:
            raise ValueError("Q must be positive semi-definite")
        if np.linalg.eigvalsh(self.R).min() <= 0:
            raise ValueError("R must be positive definite")

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Action dimension."""
        return self.B.shape[1]


def _as(like: Array, arr: np.ndarray) -> Array:
    if isinstance(like, torch.Tensor):
        # a copy: the params' arrays are read-only, which torch cannot wrap without a warning
        return torch.tensor(arr, dtype=like.dtype, device=like.device)
    return arr


def dynamics(state: Array, action: Array, params: LQParams = LQParams()) -> Array:
    """Noise-free transition x' = A x + B u + c.

    Args:
        state: ``(..., n)`` states.
        action: ``(..., m)`` actions (not clipped: the env clips before calling this).
        params: the system matrices.

    Returns:
        ``(..., n)`` next states.
    """
    A, B, c = _as(state, params.A), _as(state, params.B), _as(state, params.c)
    return state @ A.T + action @ B.T + c


def reward_terms(state: Array, action: Array, params: LQParams = LQParams()) -> dict[str, Array]:
    """The terms -x^T Q x and -u^T R u.

    Args:
        state: ``(..., n)`` states before the step.
        action: ``(..., m)`` actions applied.
        params: the system matrices.

    Returns:
        ``{"reward_state", "reward_control"}``, each ``(...,)``.
    """
    Q, R = _as(state, params.Q), _as(state, params.R)
    einsum = ops(state).einsum
    return {
        "reward_state": -einsum("...i,ij,...j->...", state, Q, state),
        "reward_control": -einsum("...i,ij,...j->...", action, R, action),
    }


def reward(state: Array, action: Array, params: LQParams = LQParams()) -> Array:
    """r = -x^T Q x - u^T R u, the sum of :func:`reward_terms`.

    Args:
        state: ``(..., n)`` states before the step.
        action: ``(..., m)`` actions applied.
        params: the system matrices.

    Returns:
        ``(...,)`` rewards.
    """
    terms = reward_terms(state, action, params)
    return terms["reward_state"] + terms["reward_control"]


class LinearQuadraticEnv(gym.Env[np.ndarray, np.ndarray]):
    r"""## Description

    A discrete-time linear system with quadratic reward, the lecture's LQ problem:
    $x_{k+1} = A x_k + B u_k + c + w_k$, $w_k \sim \mathcal N(0, \sigma^2 I)$,
    $r_k = -x_k^T Q x_k - u_k^T R u_k$. Without noise (the default), finite-horizon LQR is the
    exact optimum, which makes this env the yardstick for the solvers and learned linear models.

    The default system has 4 states and 2 inputs, is open-loop unstable (spectral radius 1.07),
    has a drift ``c != 0``, and its action bounds (+-10) are wide enough that the LQR optimum from
    the reset distribution never saturates.

    ## Action Space

    ``Box(-action_bound, action_bound, (m,), float64)``; actions outside are clipped, a wrong
    shape or a non-finite action raises ``ValueError``.

    ## Observation Space

    The state itself, ``Box(-inf, inf, (n,), float64)`` (float64 so that LQR is exact).

    ## Rewards

    $-x^T Q x - u^T R u$ of the state before the step and the (clipped) action; ``info`` carries
    ``reward_state`` and ``reward_control``, which sum exactly to the reward.

    ## Starting State

    $x_0 \sim U(-\text{reset\_scale}, \text{reset\_scale})^n$.

    ## Episode End

    No termination. Truncation after 100 steps through the registration's
    ``max_episode_steps``; when the env is built directly, ``max_episode_steps`` makes it truncate
    by itself.

    ## Arguments

    ``gym.make("mbrl/LinearQuadratic-v0", A=..., B=..., c=..., Q=..., R=..., noise_std=0.0,
    action_bound=10.0, reset_scale=1.0, render_mode=None)``; ``max_episode_steps`` for direct
    construction. ``render_mode="rgb_array"`` draws the state and the last action as bars.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        A: ArrayLike | None = None,
        B: ArrayLike | None = None,
        c: ArrayLike | None = None,
        Q: ArrayLike | None = None,
        R: ArrayLike | None = None,
        noise_std: float = 0.0,
        action_bound: float = DEFAULT_ACTION_BOUND,
        reset_scale: float = 1.0,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if A is None:
            if B is not None:
                raise ValueError("B needs A: give both, or neither for the default system")
            A_, B_ = DEFAULT_A, DEFAULT_B
            c_, Q_, R_ = DEFAULT_C, DEFAULT_Q, DEFAULT_R
        else:
            if B is None:
                raise ValueError("B must be given together with A")
            A_, B_ = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
            n = A_.shape[0] if A_.ndim >= 1 else 0
            m = B_.shape[1] if B_.ndim == 2 else 0
            c_, Q_, R_ = np.zeros(n), np.eye(n), 0.1 * np.eye(m)
        self.params = LQParams(
            A=A_,
            B=B_,
            c=c_ if c is None else np.asarray(c, dtype=np.float64),
            Q=Q_ if Q is None else np.asarray(Q, dtype=np.float64),
            R=R_ if R is None else np.asarray(R, dtype=np.float64),
        )
        for name, value in (("noise_std", noise_std), ("reset_scale", reset_scale)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(action_bound) and action_bound > 0):
            raise ValueError(f"action_bound must be finite and > 0, got {action_bound}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: {self.metadata['render_modes']}"
            )
        self.noise_std = float(noise_std)
        self.reset_scale = float(reset_scale)
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        n, m = self.params.n, self.params.m
        self.action_bound = float(action_bound)
        self.action_space = spaces.Box(-action_bound, action_bound, shape=(m,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.state = np.zeros(n)
        self._last_u = np.zeros(m)
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        s = self.reset_scale
        self.state = self.np_random.uniform(-s, s, size=self.params.n)
        self._last_u = np.zeros(self.params.m)
        self._steps = 0
        return self.state.copy(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        u = validate_action(action, self.action_space)
        u = np.clip(u, -self.action_bound, self.action_bound)
        x = self.state
        terms = {k: float(v) for k, v in reward_terms(x, u, self.params).items()}
        rew = terms["reward_state"] + terms["reward_control"]
        nxt = dynamics(x, u, self.params)
        if self.noise_std > 0:
            nxt = nxt + self.noise_std * self.np_random.standard_normal(self.params.n)
        self.state = nxt
        self._last_u = u
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        return self.state.copy(), rew, False, truncated, terms

    def render(self) -> np.ndarray | None:
        """``rgb_array``: one bar per state entry (blue) and per last action (green), +-3 full scale."""
        if self.render_mode != "rgb_array":
            return None
        return render_bars(self.state, self._last_u, scale=3.0)

    def env_model(self) -> EnvModel:
        """This env's exact (noise-free) model for planners; the observation is the state."""
        params, n, m = self.params, self.params.n, self.params.m
        return EnvModel(
            dynamics=lambda x, u: dynamics(x, u, params),
            reward=lambda x, u: reward(x, u, params),
            state_from_obs=lambda o: o,
            state_diff=plain_diff,
            state_dim=n,
            action_low=np.full(m, -self.action_bound),
            action_high=np.full(m, self.action_bound),
        )


def render_bars(x: np.ndarray, u: np.ndarray, scale: float, size: int = 256) -> np.ndarray:
    """Draws state entries (blue) and actions (green) as bars around a midline, numpy only.

    Args:
        x: ``(n,)`` state.
        u: ``(m,)`` action.
        scale: value drawn at full bar height.
        size: image side in pixels.

    Returns:
        ``(size, size, 3)`` uint8 image.
    """
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    values = list(np.clip(x / scale, -1, 1)) + list(np.clip(u / scale, -1, 1))
    colors = [(60, 90, 200)] * len(x) + [(60, 160, 60)] * len(u)
    width = size // (len(values) + 1)
    mid = size // 2
    img[mid, :] = (0, 0, 0)
    for i, (v, color) in enumerate(zip(values, colors)):
        x0 = (i + 1) * width - width // 3
        h = int(round(abs(v) * (mid - 8)))
        top, bottom = (mid - h, mid) if v > 0 else (mid, mid + h)
        img[top:bottom + 1, x0:x0 + 2 * width // 3] = color
    return img
