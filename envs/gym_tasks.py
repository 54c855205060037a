"""Exact rewards and terminations of Gymnasium's MuJoCo tasks, as batched torch functions.

For planners on learned dynamics: a model predicts the next observation, these functions score the
transition exactly as ``env.step`` does (each checked against Gymnasium on random rollouts to 1e-6
in ``tests/test_gym_tasks.py``). Signatures:

- reward ``r(obs (..., d), action (..., m), next_obs (..., d)) -> (...)``;
- termination ``terminated(next_obs (..., d)) -> bool (...)``.

- ``InvertedDoublePendulum-v5``: alive bonus − tip distance − joint speeds, of ``next_obs``;
  terminated when the tip is at most 1 m high. Agrees to ~1e-4 (below), for hinge speeds within
  the observation's clip of ±10 rad/s.
- ``Reacher-v5``: −‖fingertip − target‖ − ‖a‖² (weights 1 and 1), of ``next_obs``; never terminates. Exact
  (target and fingertip share a height, so the observed xy difference is the distance).
- ``Pusher-v5``: −‖object − goal‖ − 0.5‖object − tips‖ − 0.1‖a‖², of ``next_obs``; never
  terminates. Exact.
- ``HalfCheetah-v5``: forward speed − 0.1‖a‖²; never terminates. Exact only with
  ``exclude_current_positions_from_observation=False``.

InvertedDoublePendulum's env scores MuJoCo's tip *site*, which ``mj_step`` leaves where the last
RK4 stage put it, not at the final ``qpos`` the observation reports: the two tips are up to 6e-5 m
apart (measured over random rollouts), so the reward of the observation matches ``env.step`` to
~1e-4 rather than 1e-6, and a tip within ~1e-4 of the height 1 may be judged the other way.

With HalfCheetah's default observation the forward term ``(x' − x) / dt`` cannot be computed (the
observation has no x and ``qvel[0]`` at the end of the step is not the step's mean speed):
:func:`task_functions` then gives no reward (the agents learn one) but still the termination
(never). The weights (``forward_reward_weight``, ``ctrl_cost_weight``, ``healthy_reward`` ...) are
read from the env, so an env made with other values gets its own reward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import torch
from torch import Tensor

#: ``r(obs (..., d), action (..., m), next_obs (..., d)) -> (...)``.
TransitionReward = Callable[[Tensor, Tensor, Tensor], Tensor]
#: ``terminated(next_obs (..., d)) -> bool (...)``.
Termination = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class TaskFunctions:
    """What is known exactly of a task beside its dynamics."""

    reward: TransitionReward | None
    """The exact reward of a transition, or None where the observation does not determine it."""
    termination: Termination | None
    """The exact termination of the next observation (None: not known)."""
    note: str = ""
    """Why a part is missing, for the log."""

    @property
    def terminates(self) -> bool:
        """Whether the task can terminate at all (False: nothing to learn, no alive flag to carry)."""
        return self.termination is not None and self.termination is not never_terminates


def never_terminates(next_obs: Tensor) -> Tensor:
    """All False ``(...)``: a task without terminations."""
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)


def _control_cost(action: Tensor, weight: float) -> Tensor:
    return weight * action.pow(2).sum(-1)


def inverted_double_pendulum(env: gym.Env) -> TaskFunctions:
    """``InvertedDoublePendulum-v5``: obs ``[x, sin q1, sin q2, cos q1, cos q2, v_x, v1, v2, f]``.

    The tip is 0.6 m up each pole from the cart (hinges at the cart's height 0): ``x_tip = x +
    0.6 (sin q1 + sin(q1 + q2))``, ``y_tip = 0.6 (cos q1 + cos(q1 + q2))``; reward ``10 [not
    terminated] − 0.01 x_tip² − (y_tip − 2)² − 1e-3 v1² − 5e-3 v2²``; terminated when ``y_tip ≤ 1``.
    """
    healthy = float(env.unwrapped._healthy_reward)  # type: ignore[attr-defined]

    def tip(o: Tensor) -> tuple[Tensor, Tensor]:
        s1, s2, c1, c2 = o[..., 1], o[..., 2], o[..., 3], o[..., 4]
        s12, c12 = s1 * c2 + c1 * s2, c1 * c2 - s1 * s2
        return o[..., 0] + 0.6 * (s1 + s12), 0.6 * (c1 + c12)

    def termination(next_obs: Tensor) -> Tensor:
        return tip(next_obs)[1] <= 1.0

    def reward(obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        x, y = tip(next_obs)
        alive = healthy * (y > 1.0).to(next_obs.dtype)
        v1, v2 = next_obs[..., 6], next_obs[..., 7]
        return alive - (0.01 * x**2 + (y - 2.0) ** 2) - (1e-3 * v1**2 + 5e-3 * v2**2)

    return TaskFunctions(reward, termination)


def reacher(env: gym.Env) -> TaskFunctions:
    """``Reacher-v5``: obs ``[cos q (2), sin q (2), target (2), q̇ (2), fingertip − target (2)]``."""
    base = env.unwrapped
    w_dist, w_ctrl = float(base._reward_dist_weight), float(base._reward_control_weight)  # type: ignore[attr-defined]

    def reward(obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        return -w_dist * next_obs[..., 8:10].norm(dim=-1) - _control_cost(action, w_ctrl)

    return TaskFunctions(reward, never_terminates)


def pusher(env: gym.Env) -> TaskFunctions:
    """``Pusher-v5``: obs ``[q (7), q̇ (7), tips_arm (3), object (3), goal (3)]``."""
    base = env.unwrapped
    w_near = float(base._reward_near_weight)  # type: ignore[attr-defined]
    w_dist, w_ctrl = float(base._reward_dist_weight), float(base._reward_control_weight)  # type: ignore[attr-defined]

    def reward(obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        tips, obj, goal = next_obs[..., 14:17], next_obs[..., 17:20], next_obs[..., 20:23]
        return (-w_dist * (obj - goal).norm(dim=-1) - w_near * (obj - tips).norm(dim=-1)
                - _control_cost(action, w_ctrl))

    return TaskFunctions(reward, never_terminates)


def half_cheetah(env: gym.Env) -> TaskFunctions:
    """``HalfCheetah-v5``: ``w_f (x' − x) / dt − w_c ‖a‖²`` where the observation holds x (obs[0])."""
    base = env.unwrapped
    if base._exclude_current_positions_from_observation:  # type: ignore[attr-defined]
        return TaskFunctions(None, never_terminates,
                             "HalfCheetah-v5's observation has no x position, so the forward reward "
                             "(x' - x) / dt is not a function of it; make the env with "
                             "exclude_current_positions_from_observation=False for the exact reward")
    w_fwd, w_ctrl, dt = (float(base._forward_reward_weight), float(base._ctrl_cost_weight),  # type: ignore[attr-defined]
                         float(base.dt))  # type: ignore[attr-defined]

    def reward(obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        return w_fwd * (next_obs[..., 0] - obs[..., 0]) / dt - _control_cost(action, w_ctrl)

    return TaskFunctions(reward, never_terminates)


#: Gymnasium id -> the task's exact functions, from the made env (its weights).
TASKS: dict[str, Callable[[gym.Env], TaskFunctions]] = {
    "InvertedDoublePendulum-v5": inverted_double_pendulum,
    "Reacher-v5": reacher,
    "Pusher-v5": pusher,
    "HalfCheetah-v5": half_cheetah,
}


def task_functions(env: gym.Env) -> TaskFunctions | None:
    """The exact functions of ``env`` (by its Gymnasium id), or None for a task not in :data:`TASKS`."""
    spec = env.unwrapped.spec if env.unwrapped.spec is not None else env.spec
    if spec is None or spec.id not in TASKS:
        return None
    return TASKS[spec.id](env)


__all__ = ["TASKS", "TaskFunctions", "Termination", "TransitionReward", "never_terminates", "task_functions"]
