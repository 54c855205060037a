"""A hand-written juggler for ``mbrl/BallPaddle-v0`` in ``action_mode="opspace_acc"``.

It proves the task solvable and serves as a reference policy. Every control step it

1. predicts the ball's next impact on the paddle plane (the paddle top's home height) from the
   ballistic flight: time ``T``, position and incoming vertical speed ``v_in``;
2. chooses the paddle's vertical speed at impact from the restitution ``e`` so that the ball
   leaves at ``v_out = sqrt(2 g apex)`` (relative speeds: ``v_out - u = -e (v_in - u)``, so
   ``u = (v_out + e v_in) / (1 + e)``);
3. chooses the paddle's horizontal speed at impact so that friction sends the ball back over c:
   the outgoing horizontal velocity should be ``(c - p_impact) / T_flight``; a rolling-friction
   impact of a hollow sphere removes ``2/5`` of the contact point's slip
   (``v_ball + omega x (-R z) - u``), which is solved for ``u``;
4. re-plans a cubic from the paddle's current position and velocity to the impact position
   (under the ball) and velocity at ``T``, and commands its acceleration at the middle of the
   next control interval.

It only reads the observation; :class:`ScriptedJuggler` has SB3's ``predict`` signature, so
``stable_baselines3.common.evaluation.evaluate_policy`` can run it. Its actions are
``opspace_acc``'s; given an env, it acts in that env's ``action_mode`` instead (through
:meth:`envs.ball_paddle.BallPaddleEnv.paddle_acceleration_action`), which makes it the reference
of the normalised score in every mode (``--algo scripted-oracle``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from envs.ball_paddle import (
    BALL_RADIUS,
    FRAME_SKIP,
    GRAVITY,
    HOME_PADDLE_TOP,
    OPSPACE_ACC_SCALE,
)


@dataclass(frozen=True)
class JugglerParams:
    """Settings of :class:`ScriptedJuggler`; the defaults juggle the default env."""

    apex: float = 0.30
    """Wanted apex of the ball's underside above the paddle plane (m)."""
    restitution: float = 0.83
    """Ball--paddle restitution the controller assumes. On the held paddle e = 0.849 (rebound
    height ratio 0.72); while juggling the paddle gives way at impact (the operational-space law
    does not see the contact force), and 0.83 brings the measured apex to 0.298 m (0.285 m with
    0.85)."""
    slip_removed: float = 0.4
    """Share of the contact point's slip an impact removes: 1 / (1 + m R^2 / I) = 2/5 for a
    hollow sphere that ends rolling."""
    dt: float = FRAME_SKIP * 0.001
    """Control period (s)."""
    min_horizon: float = 0.02
    """Shortest planning horizon (s), used while the ball is on the paddle."""

    def __post_init__(self) -> None:
        for name in ("apex", "restitution", "slip_removed", "dt", "min_horizon"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"JugglerParams.{name} must be finite and > 0, got {value}")


class ScriptedJuggler:
    """Keeps the ball bouncing to a fixed apex over c, from observations only.

    Args:
        params: the controller's settings.
        env: a ``mbrl/BallPaddle-v0`` env (possibly wrapped) whose ``action_mode`` the actions are
            for; None: ``opspace_acc``.

    Raises:
        ValueError: if ``env`` is not a BallPaddle env.
    """

    def __init__(self, params: JugglerParams = JugglerParams(), env: Any = None) -> None:
        self.params = params
        self._center = np.array(HOME_PADDLE_TOP)
        self._scale = np.array(OPSPACE_ACC_SCALE)
        self._env = None if env is None else getattr(env, "unwrapped", env)
        if self._env is not None and not hasattr(self._env, "paddle_acceleration_action"):
            raise ValueError("ScriptedJuggler acts only in mbrl/BallPaddle-v0, "
                             f"not in {type(self._env).__name__}")

    def paddle_acceleration(self, obs: np.ndarray) -> np.ndarray:
        """The commanded paddle acceleration (m/s^2, world), before scaling and clipping.

        Args:
            obs: ``(..., 21)`` observations.

        Returns:
            ``(..., 3)`` accelerations.
        """
        p, g, R = self.params, GRAVITY, BALL_RADIUS
        o = np.asarray(obs, dtype=np.float64)
        pb, vb, wb = o[..., 0:3], o[..., 3:6], o[..., 6:9]
        pp, vp = o[..., 9:12], o[..., 12:15]
        plane = self._center[2]
        # 1. next crossing of the paddle plane by the ball's underside, on the way down
        zu = pb[..., 2] - R
        vz = vb[..., 2]
        disc = np.maximum(vz * vz + 2.0 * g * (zu - plane), 0.0)
        T = np.maximum((vz + np.sqrt(disc)) / g, p.min_horizon)
        v_in = vz - g * T
        hit_xy = pb[..., :2] + vb[..., :2] * T[..., None]
        # 2. vertical paddle speed at impact for the wanted apex
        e = p.restitution
        v_out = math.sqrt(2.0 * g * p.apex)
        u_z = (v_out + e * v_in) / (1.0 + e)
        # 3. horizontal paddle speed at impact: friction sends the ball back over c
        flight = 2.0 * v_out / g
        want_xy = (self._center[:2] - hit_xy) / flight
        spin_xy = np.stack((-R * wb[..., 1], R * wb[..., 0]), axis=-1)  # omega x (-R z)
        slip = (vb[..., :2] - want_xy) / p.slip_removed
        u_xy = vb[..., :2] + spin_xy - slip
        # 4. cubic from (pp, vp) to (target, u) in T; its acceleration in the middle of the next step
        target = np.concatenate((hit_xy, np.broadcast_to(plane, T.shape)[..., None]), axis=-1)
        u = np.concatenate((u_xy, u_z[..., None]), axis=-1)
        Tn = T[..., None]
        a2 = (3.0 * (target - pp) - (2.0 * vp + u) * Tn) / Tn**2
        a3 = (2.0 * (pp - target) + (vp + u) * Tn) / Tn**3
        t_mid = np.minimum(0.5 * p.dt, Tn)
        return 2.0 * a2 + 6.0 * a3 * t_mid

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``predict``: normalised actions (``opspace_acc``, or the env's mode) for one or a batch.

        Args:
            observation: ``(21,)`` or ``(n_envs, 21)`` observations.
            state: ignored (the controller is memoryless); returned unchanged.
            episode_start: ignored.
            deterministic: ignored (the controller is deterministic).

        Returns:
            ``(actions (3,) or (n_envs, 3) float32 in [-1, 1], state)``.
        """
        acc = self.paddle_acceleration(observation)
        if self._env is None:
            return np.clip(acc / self._scale, -1.0, 1.0).astype(np.float32), state
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim == 1:
            return self._env.paddle_acceleration_action(obs, acc), state
        act = self._env.paddle_acceleration_action
        return np.stack([act(o, a) for o, a in zip(obs, acc, strict=True)]), state


__all__ = ["JugglerParams", "ScriptedJuggler"]
