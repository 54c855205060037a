"""Problems the sections share: the swing-up as a planning problem, its closed loop, transitions.

Notation: ``x (2,)`` the pendulum state ``[phi, phi_dot]`` (``phi = 0`` upright), ``u (1,)`` the
torque, ``...`` batch dims. All planning runs in float64 on the CPU.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

from mbrl_agents.bench.harness import Row

if TYPE_CHECKING:
    from torch import Tensor

HORIZON = 30
"""Planning horizon of the MPC sections (steps of 0.05 s)."""
EPISODE_STEPS = 200
"""Length of the swing-up episode (the env's truncation)."""
U_MAX = 3.0
"""The swing-up's torque limit."""
TARGET_MS = 10.0
"""Target median decision time of iLQR-MPC and CEM-MPC."""

Act = Callable[["Tensor"], "Tensor"]
"""A controller: ``x (n,) -> u (m,)``."""


class SwingUp(NamedTuple):
    """The lecture's pendulum swing-up as batched torch functions (float64)."""

    dynamics: Callable[[Tensor, Tensor], Tensor]
    """``(..., 2), (..., 1) -> (..., 2)``."""
    reward: Callable[[Tensor, Tensor], Tensor]
    """The env reward ``(..., 2), (..., 1) -> (...)``."""
    cost: Callable[[Tensor, Tensor], Tensor]
    """Per-step planning cost, ``-reward``."""
    final_cost: Callable[[Tensor], Tensor]
    """The state part of the cost at ``x_T`` (used where a solver's horizon convention needs it)."""
    state_diff: Callable[[Tensor, Tensor], Tensor]
    """``a - b`` with the angle difference wrapped."""
    hanging: Tensor
    """``(2,)`` the start state ``[pi, 0]``."""


def swing_up() -> SwingUp:
    """The swing-up's functions and start state."""
    import torch

    from envs.pendulum_swingup import ANGLE_WEIGHT, VELOCITY_WEIGHT, dynamics, reward, wrap_angle

    def cost(x: Tensor, u: Tensor) -> Tensor:
        return -reward(x, u)

    def final_cost(x: Tensor) -> Tensor:
        return ANGLE_WEIGHT * wrap_angle(x[..., 0]) ** 2 + VELOCITY_WEIGHT * x[..., 1] ** 2

    def state_diff(a: Tensor, b: Tensor) -> Tensor:
        d = a - b
        return torch.stack((wrap_angle(d[..., 0]), d[..., 1]), -1)

    hanging = torch.tensor([math.pi, 0.0], dtype=torch.float64)
    return SwingUp(dynamics, reward, cost, final_cost, state_diff, hanging)


def closed_loop(act: Act, sw: SwingUp, steps: int) -> tuple[list[float], float, Tensor]:
    """Runs ``act`` from hanging on the torch model.

    Args:
        act: the controller.
        sw: the swing-up.
        steps: episode length.

    Returns:
        ``(seconds per decision, return, final state (2,))``.
    """
    x = sw.hanging
    times: list[float] = []
    ret = 0.0
    for _ in range(steps):
        start = time.perf_counter()
        u = act(x)
        times.append(time.perf_counter() - start)
        ret += float(sw.reward(x, u))
        x = sw.dynamics(x, u).detach()
    return times, ret, x


def episodes(make_act: Callable[[], Act], sw: SwingUp, steps: int, episodes: int) -> Row:
    """Decision-time statistics and return of ``episodes`` identical closed-loop episodes.

    Args:
        make_act: builds a fresh controller (seeded, no warm start) and returns its ``act``.
        sw: the swing-up.
        steps: episode length.
        episodes: repeats; decision times are pooled over them.

    Returns:
        A row fragment: decision-time median, p90 and mean (ms), the return, whether every repeat
        gave the same return, and the final (wrapped) angle and velocity.
    """
    import numpy as np

    from envs.pendulum_swingup import wrap_angle

    make_act()(sw.hanging)  # one untimed decision: one-off costs (lazy init, allocator) stay out
    times: list[float] = []
    returns: list[float] = []
    x = sw.hanging
    for _ in range(episodes):
        t, ret, x = closed_loop(make_act(), sw, steps)
        times += t
        returns.append(ret)
    ms = 1e3 * np.asarray(times)
    angle, velocity = float(wrap_angle(x[0])), float(x[1])
    return {
        "steps": steps,
        "episodes": episodes,
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "mean_ms": float(ms.mean()),
        "return": returns[0],
        "deterministic": max(returns) == min(returns),
        "final_angle": angle,
        "final_velocity": velocity,
        "upright_at_end": abs(angle) < 0.1 and abs(velocity) < 0.5,
    }


def pendulum_transitions(steps: int, seed: int, episode_len: int = 100) -> Any:
    """Random torques in ``[-3, 3]`` on the swing-up's true dynamics, ``obs="angle"`` (wrapped angle).

    Like ``tests/test_models_ensemble.py``'s ``_collect``: every episode starts from a uniformly
    random state (angle in ``[-pi, pi)``, velocity in ``[-8, 8]``); all episodes step in one batch.

    Args:
        steps: number of transitions.
        seed: of the one generator that draws starts and torques.
        episode_len: steps per episode.

    Returns:
        :class:`~mbrl_agents.models.Transitions` with ``steps`` rows (float64, zero rewards).
    """
    import torch

    from envs.pendulum_swingup import dynamics, wrap_angle
    from mbrl_agents.models import Transitions

    g = torch.Generator().manual_seed(seed)
    n_episodes = math.ceil(steps / episode_len)
    x = torch.stack((torch.rand(n_episodes, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi,
                     torch.rand(n_episodes, generator=g, dtype=torch.float64) * 16 - 8), -1)
    obs_l, act_l, nxt_l = [], [], []
    for _ in range(episode_len):
        u = (torch.rand(n_episodes, 1, generator=g, dtype=torch.float64) * 2 - 1) * U_MAX
        nxt = dynamics(x, u)
        obs_l.append(torch.stack((wrap_angle(x[:, 0]), x[:, 1]), -1))
        act_l.append(u)
        nxt_l.append(torch.stack((wrap_angle(nxt[:, 0]), nxt[:, 1]), -1))
        x = nxt
    obs, act, nxt = (torch.stack(t, 1).reshape(-1, t[0].shape[-1])[:steps] for t in (obs_l, act_l, nxt_l))
    N = obs.shape[0]
    return Transitions(obs, act, nxt, torch.zeros(N, dtype=torch.float64), torch.zeros(N, dtype=torch.bool))
