"""Keep a ball bouncing on a paddle held by a 3-DOF SCARA arm, in MuJoCo (``mbrl/BallPaddle-v0``).

The lecture's example of a hard contact task: the state is 21-D, the action 3-D, and the action
can be motor torques, joint accelerations or accelerations of the paddle in operational space.

The module exports pure, batched functions of the *observation* -- :func:`reward_terms`,
:func:`reward`, :func:`terminated`, :func:`ball_height` -- that take torch tensors (batched,
differentiable, any device) or numpy arrays; the env's ``step`` evaluates its continuous reward
terms and its termination with the very same functions (on numpy), so that logic exists once.
What they do *not* cover are the two terms that depend on simulator events inside a step: the
bounce bonus (``bounce_weight`` per ball--paddle contact onset) and the termination penalty
(``-termination_weight`` when the observation *after* the step is terminal, i.e.
``terminated(next_obs)``). A planner reproduces the env's dense reward of a step as
``reward(obs, action) + bounce_weight * n_bounces - termination_weight * terminated(next_obs)``.

Notation: ``obs`` is ``(..., 21)`` (layout in :class:`BallPaddleEnv`'s docstring and the ``*_SLICE``
constants), ``action`` is ``(..., 3)`` in ``[-1, 1]`` (clipped); leading dimensions are batch
dimensions. Lengths in m, times in s, the world frame has z up.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from gymnasium import error, spaces

try:
    import mujoco
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
except (ImportError, error.DependencyNotInstalled) as _err:  # gymnasium raises the latter without mujoco
    raise ImportError(
        f'mbrl/BallPaddle-v0 (envs.ball_paddle) needs MuJoCo, which could not be imported ({_err}); '
        'install it with: pip install "mbrl_agents[mujoco]"'
    ) from _err

from envs._common import Array, check_params, validate_action

ActionMode = Literal["torque", "joint_acc", "opspace_acc"]
#: The valid ``action_mode`` values.
ACTION_MODES: tuple[str, ...] = ("torque", "joint_acc", "opspace_acc")
RewardType = Literal["dense", "sparse"]
#: The valid ``reward_type`` values.
REWARD_TYPES: tuple[str, ...] = ("dense", "sparse")

#: The MJCF model (arm first: qpos[0:3] / qvel[0:3] are the joints, then the ball's free joint).
ASSET_PATH = Path(__file__).resolve().parent / "assets" / "ball_paddle.xml"

OBS_DIM = 21
BALL_POS_SLICE = slice(0, 3)
"""Ball centre, world frame (m)."""
BALL_VEL_SLICE = slice(3, 6)
"""Ball linear velocity, world frame (m/s)."""
BALL_SPIN_SLICE = slice(6, 9)
"""Ball angular velocity, world frame (rad/s) -- the free joint reports it in the body frame."""
PADDLE_POS_SLICE = slice(9, 12)
"""Centre of the paddle's top face, world frame (m)."""
PADDLE_VEL_SLICE = slice(12, 15)
"""Linear velocity of that point, world frame (m/s)."""
JOINT_POS_SLICE = slice(15, 18)
"""Shoulder (rad), elbow (rad), lift (m)."""
JOINT_VEL_SLICE = slice(18, 21)
"""Their velocities."""

#: Geometry of the XML (checked against MuJoCo's forward kinematics in the tests).
UPPER_ARM_LENGTH = 0.35
FOREARM_LENGTH = 0.30
SHOULDER_HEIGHT = 0.40
PADDLE_TOP_OFFSET = 0.106
"""Height of the paddle's top face above the lift's zero (m)."""
BALL_RADIUS = 0.02
PADDLE_RADIUS = 0.075
"""Radius of the paddle's top face (m)."""
GRAVITY = 9.81
#: Home pose: shoulder, elbow (rad), lift (m); the elbow stays in [0.3, 2.6], away from the
#: straight-arm singularity.
HOME_QPOS: tuple[float, float, float] = (-0.75, 1.5, 0.0)
#: c: the paddle's top-face centre at the home pose (the region and termination centre).
HOME_PADDLE_TOP: tuple[float, float, float] = (
    UPPER_ARM_LENGTH * math.cos(HOME_QPOS[0]) + FOREARM_LENGTH * math.cos(HOME_QPOS[0] + HOME_QPOS[1]),
    UPPER_ARM_LENGTH * math.sin(HOME_QPOS[0]) + FOREARM_LENGTH * math.sin(HOME_QPOS[0] + HOME_QPOS[1]),
    SHOULDER_HEIGHT + HOME_QPOS[2] + PADDLE_TOP_OFFSET,
)

#: Action scalings: ``torque`` goes straight to the motors (gears 40 N m, 20 N m, 60 N, in the XML).
TORQUE_GEAR: tuple[float, float, float] = (40.0, 20.0, 60.0)
JOINT_ACC_SCALE: tuple[float, float, float] = (60.0, 80.0, 40.0)
"""``joint_acc``: action 1 = 60 rad/s^2 (shoulder), 80 rad/s^2 (elbow), 40 m/s^2 (lift)."""
OPSPACE_ACC_SCALE: tuple[float, float, float] = (30.0, 30.0, 40.0)
"""``opspace_acc``: action 1 = 30, 30, 40 m/s^2 of the paddle's top centre along world x, y, z."""

#: Termination: ball centre more than this below the paddle top (m) ...
FALL_DEPTH = 0.02
#: ... or farther than this from c horizontally (m) ...
MAX_OFFSET = 0.20
#: ... or higher than this above the paddle top (m), or any observation entry non-finite.
MAX_HEIGHT = 1.5

FRAME_SKIP = 20
"""Physics steps (1 ms) per env step: 50 Hz control."""


@dataclass(frozen=True)
class BallPaddleReward:
    """Weights and shapes of the reward; the defaults are the prototyped design."""

    height_weight: float = 1.0
    """Weight of ``exp(-((dz - target_height) / height_width)^2) [dz > 0]``, dz = the ball's
    underside above the paddle top."""
    distance_weight: float = 0.5
    """Weight of ``exp(-|ball_xy - paddle_xy|^2 / distance_scale^2)``."""
    region_weight: float = 0.5
    """Penalty per step while ``|ball_xy - c_xy| > region_radius``."""
    action_weight: float = 0.01
    """Penalty ``action_weight |a|^2`` on the (clipped, normalised) action."""
    bounce_weight: float = 1.0
    """Bonus per ball--paddle contact onset (an event of the simulator, not in :func:`reward`)."""
    termination_weight: float = 10.0
    """Penalty on the step that ends in a terminal state (not in :func:`reward`)."""
    target_height: float = 0.30
    """Height of the ball's underside above the paddle at which the height term peaks (m)."""
    height_width: float = 0.15
    """Width of the height term (m)."""
    distance_scale: float = 0.05
    """Width of the distance term (m)."""
    region_radius: float = 0.10
    """Radius of the allowed region around c (m)."""
    sparse_min_height: float = 0.10
    """The sparse reward is 1 while alive and the ball's underside is above this (m)."""

    def __post_init__(self) -> None:
        widths = ("height_width", "distance_scale")
        check_params(self, widths, [f.name for f in fields(self) if f.name not in widths])


def _xp(x: Array) -> Any:
    """The array module (``torch`` or ``numpy``) of ``x``; both spell exp/where/clip/isfinite alike."""
    return torch if isinstance(x, torch.Tensor) else np


def ball_height(obs: Array) -> Array:
    """dz: height of the ball's underside above the paddle's top face.

    Args:
        obs: ``(..., 21)`` observations.

    Returns:
        ``(...,)`` heights (m); negative while the ball is pressed into the paddle.
    """
    return obs[..., 2] - BALL_RADIUS - obs[..., 11]


def _center_offset2(obs: Array) -> Array:
    """``|ball_xy - c_xy|^2``, ``(...,)``."""
    dx = obs[..., 0] - HOME_PADDLE_TOP[0]
    dy = obs[..., 1] - HOME_PADDLE_TOP[1]
    return dx * dx + dy * dy


def reward_terms(
    obs: Array,
    action: Array,
    params: BallPaddleReward = BallPaddleReward(),
    reward_type: RewardType = "dense",
) -> dict[str, Array]:
    """The continuous reward terms of a step, from the observation *before* it and its action.

    Dense: ``reward_height``, ``reward_distance``, ``reward_region``, ``reward_action`` (in this
    order). Sparse: ``reward_sparse`` = 1 while ``obs`` is not terminal and dz > 0.10, else 0.
    The env adds the event terms ``reward_bounce`` and ``reward_termination`` (dense only).

    Args:
        obs: ``(..., 21)`` observations before the step.
        action: ``(..., 3)`` normalised actions; clipped to ``[-1, 1]``.
        params: weights and shapes.
        reward_type: ``"dense"`` or ``"sparse"``.

    Returns:
        The terms, each ``(...,)`` and of ``obs``'s type and dtype.

    Raises:
        ValueError: on an unknown ``reward_type``.
    """
    xp = _xp(obs)
    dz = ball_height(obs)
    if reward_type == "sparse":
        high = (dz > params.sparse_min_height) & ~terminated(obs)
        zero = 0.0 * dz
        return {"reward_sparse": xp.where(high, 1.0 + zero, zero)}
    if reward_type != "dense":
        raise ValueError(f"unknown reward_type {reward_type!r}; valid: {', '.join(REWARD_TYPES)}")
    a = xp.clip(action, -1.0, 1.0)
    dx = obs[..., 0] - obs[..., 9]
    dy = obs[..., 1] - obs[..., 10]
    h = (dz - params.target_height) / params.height_width
    zero = 0.0 * dz
    return {
        "reward_height": xp.where(dz > 0, params.height_weight * xp.exp(-h * h), zero),
        "reward_distance": params.distance_weight * xp.exp(-(dx * dx + dy * dy) / params.distance_scale**2),
        "reward_region": xp.where(_center_offset2(obs) > params.region_radius**2,
                                  -params.region_weight, zero),
        "reward_action": -params.action_weight * (a * a).sum(-1),
    }


def reward(
    obs: Array,
    action: Array,
    params: BallPaddleReward = BallPaddleReward(),
    reward_type: RewardType = "dense",
) -> Array:
    """The continuous part of the env's reward: the sum of :func:`reward_terms` in their order.

    Dense: the env's reward of the step minus the bounce bonus and the termination penalty (see
    the module docstring). Sparse: exactly the env's reward.

    Args:
        obs: ``(..., 21)`` observations before the step.
        action: ``(..., 3)`` normalised actions.
        params: weights and shapes.
        reward_type: ``"dense"`` or ``"sparse"``.

    Returns:
        ``(...,)`` rewards.
    """
    total: Any = 0.0
    for value in reward_terms(obs, action, params, reward_type).values():
        total = total + value
    return total  # type: ignore[no-any-return]


def terminated(obs: Array) -> Array:
    """Whether observations are terminal: the ball fell below the paddle, left the region around
    c by more than :data:`MAX_OFFSET`, flew higher than :data:`MAX_HEIGHT`, or anything is non-finite.

    Args:
        obs: ``(..., 21)`` observations.

    Returns:
        ``(...,)`` booleans.
    """
    xp = _xp(obs)
    rel = obs[..., 2] - obs[..., 11]  # ball centre above the paddle top
    bad = ~xp.isfinite(xp.amax(xp.abs(obs), -1))  # max propagates NaN: 2x faster than isfinite().all()
    return bad | (rel < -FALL_DEPTH) | (rel > MAX_HEIGHT) | (_center_offset2(obs) > MAX_OFFSET**2)


def _inv3(a: np.ndarray) -> np.ndarray:
    """Inverse of a ``(3, 3)`` matrix by cofactors (a few times faster than ``np.linalg.inv``)."""
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = a.tolist()
    c0, c1, c2 = a4 * a8 - a5 * a7, a5 * a6 - a3 * a8, a3 * a7 - a4 * a6
    det = a0 * c0 + a1 * c1 + a2 * c2
    return np.array([[c0, a2 * a7 - a1 * a8, a1 * a5 - a2 * a4],
                     [c1, a0 * a8 - a2 * a6, a2 * a3 - a0 * a5],
                     [c2, a1 * a6 - a0 * a7, a0 * a4 - a1 * a3]]) / det


class BallPaddleEnv(MujocoEnv):
    r"""## Description

    A 3-DOF SCARA arm -- shoulder and elbow hinges about the vertical axis and a vertical lift --
    carries a horizontal paddle (radius 7.5 cm) and has to keep a free ball (radius 2 cm, 2.7 g,
    hollow: a table-tennis ball) bouncing on it, ideally to an apex 0.30 m above the paddle and
    over the paddle's home position c. Links 0.35 m / 2 kg and 0.30 m / 1.2 kg, quill and paddle
    0.42 kg. All rotary axes are vertical, so the paddle stays horizontal and gravity loads only
    the lift; the x-y dynamics are coupled, so the three action modes genuinely differ.

    MuJoCo has no restitution coefficient: the bounce comes from the ball--paddle contact pair's
    spring-damper, ``solref="-250000 -51.7"`` (direct format ``(-omega^2, -2 zeta omega)``,
    omega = 500 rad/s, zeta for e = 0.85), ``solimp="0.99 0.99 0.001"``, which spans 6-7
    physics steps; friction 0.6 with ``solreffriction="0 -400"`` on the pair re-centres a ball
    the paddle slides under. Physics: 1 ms steps, ``implicitfast``, elliptic cones; control at
    50 Hz (``frame_skip=20``); episodes of 500 steps (10 s) through the registration.

    ## Action Space

    ``Box(-1, 1, (3,), float32)`` in every mode, scaled inside (actions outside are clipped; a
    wrong shape or a non-finite entry raises ``ValueError``):

    | action_mode | action 1 means |
    |---|---|
    | ``torque`` (default) | 40 N m shoulder, 20 N m elbow, 60 N lift: straight to the motors |
    | ``joint_acc`` | 60 rad/s^2 shoulder, 80 rad/s^2 elbow, 40 m/s^2 lift |
    | ``opspace_acc`` | 30, 30, 40 m/s^2 of the paddle's top centre along world x, y, z |

    ``joint_acc`` computes the torque with ``mj_inverse`` on a robot-only copy of the model
    (no ball, constraints off, ``mjENBL_INVDISCRETE``: exact for the discrete-time step).
    ``opspace_acc`` uses the operational-space law
    ``tau = J^T Lambda (a_des - Jdot qdot) + bias - passive`` with
    ``Lambda = (J M^-1 J^T + eps I)^-1``, J from ``mj_jacSite``, Jdot from ``mj_jacDot``, M from
    ``mj_fullM`` (plus the implicit integrator's ``h D``).

    In the acceleration modes the torque is recomputed at every physics step; the motors' limits
    (``ctrlrange`` +-1) still apply, so a command beyond them saturates (``info["saturated"]``).
    These modes are double integrators: action 0 keeps the current velocity, and random
    exploration drifts into the joint limits; ``acc_damping`` (1/s, default 0) adds
    ``-acc_damping * velocity`` to the commanded acceleration.

    ## Observation Space

    ``Box(-inf, inf, (21,), float64)``, all in the world frame, kinematics refreshed
    (``mj_kinematics``, ``mj_comPos``, ``mj_comVel``) so that it is a function of the state:

    | Num | Observation | Unit |
    |-----|-------------|------|
    | 0-2 | ball centre position | m |
    | 3-5 | ball linear velocity | m/s |
    | 6-8 | ball angular velocity (spin) | rad/s |
    | 9-11 | paddle top-face centre position | m |
    | 12-14 | its linear velocity | m/s |
    | 15-17 | joint positions: shoulder, elbow (rad), lift (m) | |
    | 18-20 | joint velocities | rad/s, m/s |

    ## Rewards

    With dz the height of the ball's underside above the paddle top and c the paddle top at
    home, from the observation *before* the step and the clipped action (:func:`reward_terms`):

    | info key | term | default weight |
    |---|---|---|
    | ``reward_height`` | ``w exp(-((dz - 0.30) / 0.15)^2) [dz > 0]`` | ``height_weight=1.0`` |
    | ``reward_distance`` | ``w exp(-\|ball_xy - paddle_xy\|^2 / 0.05^2)`` | ``distance_weight=0.5`` |
    | ``reward_region`` | ``-w [\|ball_xy - c_xy\| > 0.10]`` | ``region_weight=0.5`` |
    | ``reward_action`` | ``-w \|a\|^2`` | ``action_weight=0.01`` |
    | ``reward_bounce`` | ``+w`` per ball--paddle contact onset in the step | ``bounce_weight=1.0`` |
    | ``reward_termination`` | ``-w`` if the step ends terminal | ``termination_weight=10.0`` |

    The terms are in ``info`` and sum exactly (in this order) to the reward. ``reward_type=
    "sparse"`` gives ``reward_sparse`` in {0, 1} instead: 1 while the ball is alive and dz > 0.10
    (a ball resting on the paddle scores 0). Bounces are counted from the simulator's contacts: a
    contact onset between the ball and paddle geoms after at least ``min_flight_time`` (default
    0.1 s, an apex of about 12 mm) without contact, so that the hops of a ball settling on the
    paddle do not pay; the running count is ``info["bounces"]``, the step's in
    ``info["bounces_step"]``.

    ## Starting State

    Arm at home ``(-0.75, 1.5, 0)`` + U(-``arm_noise``, ``arm_noise``) per joint (0.02), at rest;
    ball at rest vertically, within U(-0.03, 0.03) m of the paddle centre horizontally, its
    underside U(0.25, 0.40) m above the paddle, horizontal velocity N(0, 0.05^2) m/s, no spin.

    ## Episode End

    Terminated when the ball centre is more than 2 cm below the paddle top, more than 0.20 m from
    c horizontally, more than 1.5 m above the paddle, or anything is non-finite
    (:func:`terminated` of the new observation); truncated after 500 steps by the registration.

    ## Arguments

    ``gym.make("mbrl/BallPaddle-v0", action_mode="torque", reward_type="dense",
    height_weight=1.0, distance_weight=0.5, region_weight=0.5, action_weight=0.01,
    bounce_weight=1.0, termination_weight=10.0, acc_damping=0.0, arm_noise=0.02,
    min_flight_time=0.1, opspace_eps=1e-6, render_mode=None, width=480, height=480)``

    For planning on the simulator, :meth:`get_state` / :meth:`set_state_vector` save and restore
    everything a step depends on (MuJoCo's integration state including time, act and warmstart,
    plus the bounce counter and contact flags), so that a restored env replays bit for bit.
    """

    #: ``episode_metrics``: the info counts an evaluation reports per episode (``mbrl_agents.training``);
    #: ``episode_success``: the minimum of each per-episode quantity (``length`` or a metric) for an
    #: episode to count as juggling (issue 15's target; ``mbrl_agents.results.first_success``).
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50, "episode_metrics": ("bounces",),
                "episode_success": {"length": 500, "bounces": 10}}

    def __init__(
        self,
        action_mode: ActionMode = "torque",
        reward_type: RewardType = "dense",
        height_weight: float = 1.0,
        distance_weight: float = 0.5,
        region_weight: float = 0.5,
        action_weight: float = 0.01,
        bounce_weight: float = 1.0,
        termination_weight: float = 10.0,
        acc_damping: float = 0.0,
        arm_noise: float = 0.02,
        min_flight_time: float = 0.1,
        opspace_eps: float = 1e-6,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {action_mode!r}; valid: {', '.join(ACTION_MODES)}")
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"unknown reward_type {reward_type!r}; valid: {', '.join(REWARD_TYPES)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: {self.metadata['render_modes']}")
        for name, value in (("acc_damping", acc_damping), ("arm_noise", arm_noise),
                            ("min_flight_time", min_flight_time), ("opspace_eps", opspace_eps)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        self.action_mode: ActionMode = action_mode
        self.reward_type: RewardType = reward_type
        self.reward_params = BallPaddleReward(
            height_weight=height_weight, distance_weight=distance_weight, region_weight=region_weight,
            action_weight=action_weight, bounce_weight=bounce_weight, termination_weight=termination_weight,
        )
        self.acc_damping = float(acc_damping)
        self.arm_noise = float(arm_noise)
        self.opspace_eps = float(opspace_eps)
        if render_mode is not None and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
            # headless: Gymnasium's renderer would try GLFW first, which fails without a display
            os.environ["MUJOCO_GL"] = "egl"
        obs_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64)
        MujocoEnv.__init__(
            self, str(ASSET_PATH), FRAME_SKIP, observation_space=obs_space, render_mode=render_mode,
            width=width, height=height,
            default_camera_config={"distance": 0.95, "azimuth": 200.0, "elevation": -15.0,
                                   "lookat": np.array([0.46, -0.03, 0.64])},  # type: ignore[dict-item]
        )
        m = self.model
        assert m.nq == 10 and m.nv == 9 and m.nu == 3, "unexpected ball_paddle.xml layout"
        self._paddle_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "paddle")
        self._ball_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball")
        self._ball_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ball")
        self._paddle_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "quill")
        self._site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "paddle_top")
        self._pair_geoms = {(self._paddle_geom, self._ball_geom), (self._ball_geom, self._paddle_geom)}
        self._gear = m.actuator_gear[:, 0].copy()
        self._h = float(m.opt.timestep)
        self.min_flight_steps = int(round(min_flight_time / self._h))
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._state_size = mujoco.mj_stateSize(m, self._state_spec)
        # robot-only copy for the inverse dynamics: no ball, constraints off, discrete-time inverse
        spec = mujoco.MjSpec.from_file(str(ASSET_PATH))
        spec.delete(spec.body("ball"))
        self._robot_model = spec.compile()
        self._robot_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        self._robot_model.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_INVDISCRETE)
        self._robot_data = mujoco.MjData(self._robot_model)
        rm = self._robot_model
        #: the robot-only model's paddle site and body, and work buffers for :meth:`_jacobians`
        self._robot_kin = (mujoco.mj_name2id(rm, mujoco.mjtObj.mjOBJ_SITE, "paddle_top"),
                           mujoco.mj_name2id(rm, mujoco.mjtObj.mjOBJ_BODY, "quill"),
                           np.zeros((3, rm.nv)), np.zeros((3, rm.nv)), np.zeros((rm.nv, rm.nv)))
        # implicit damping h D for the discrete-time correction of the operational-space law
        self._hdamping = np.diag(self._h * m.dof_damping[:3])
        self._eps_eye = self.opspace_eps * np.eye(3)
        self._scale = {"torque": np.ones(3), "joint_acc": np.array(JOINT_ACC_SCALE),
                       "opspace_acc": np.array(OPSPACE_ACC_SCALE)}[action_mode]
        # work buffers
        self._jacp = np.zeros((3, m.nv))
        self._jdot = np.zeros((3, m.nv))
        self._mfull = np.zeros((m.nv, m.nv))
        self._vel6 = np.zeros(6)
        # event state (part of get_state)
        self._bounces = 0
        self._in_contact = False
        self._flight_steps = self.min_flight_steps
        self._saturated_steps = 0
        self._step_bounces = 0

    # ----------------------------------------------------------------------------------------
    # observation and state

    def _get_obs(self) -> np.ndarray:
        """The 21-D observation of the current state, kinematics refreshed first."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        obs = np.empty(OBS_DIM)
        obs[0:3] = d.qpos[3:6]
        obs[3:6] = d.qvel[3:6]
        obs[6:9] = d.xmat[self._ball_body].reshape(3, 3) @ d.qvel[6:9]
        obs[9:12] = d.site_xpos[self._site]
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self._site, self._vel6, 0)
        obs[12:15] = self._vel6[3:]
        obs[15:18] = d.qpos[0:3]
        obs[18:21] = d.qvel[0:3]
        return obs

    def reward_fn(self) -> Any:
        """This env's reward for planners: ``(obs (..., 21), action (..., 3)) -> (...)``, batched
        torch or numpy, with the env's weights and reward type (the continuous part: without the
        bounce bonus and the termination penalty, which depend on simulator events)."""
        params, kind = self.reward_params, self.reward_type

        def fn(obs: Any, action: Any) -> Any:
            return reward(obs, action, params, kind)

        return fn

    def termination_fn(self) -> Any:
        """This env's termination test for planners: ``obs (..., 21) -> bool (...)``."""
        return terminated

    def get_state(self) -> np.ndarray:
        """Everything the next steps depend on, as a flat float64 vector.

        Layout: MuJoCo's ``mjSTATE_INTEGRATION`` (time, qpos, qvel, act, warmstart, ctrl,
        applied forces, ...; see ``mj_getState``), then the bounce count, the contact flag and
        the physics steps since the last ball--paddle contact.

        Returns:
            ``(state_size,)`` state; restore it with :meth:`set_state_vector`.
        """
        sim = np.empty(self._state_size)
        mujoco.mj_getState(self.model, self.data, sim, self._state_spec)
        events = [float(self._bounces), float(self._in_contact), float(self._flight_steps)]
        return np.concatenate([sim, events])

    @property
    def state_size(self) -> int:
        """Length of :meth:`get_state`'s vector."""
        return self._state_size + 3

    def set_state_vector(self, state: np.ndarray) -> np.ndarray:
        """Restores a state saved by :meth:`get_state` (of this or another instance of this env).

        Stepping afterwards reproduces the original continuation bit for bit. Unlike
        ``MujocoEnv.set_state(qpos, qvel)`` this restores the full state and does not call
        ``mj_forward`` (which would overwrite the solver's warmstart).

        Args:
            state: ``(state_size,)`` vector from :meth:`get_state`.

        Returns:
            ``(21,)`` observation of the restored state.

        Raises:
            ValueError: if the vector has the wrong shape.
        """
        vec = np.asarray(state, dtype=np.float64)
        if vec.shape != (self.state_size,):
            raise ValueError(f"state must have shape ({self.state_size},), got {vec.shape}")
        mujoco.mj_setState(self.model, self.data, vec[: self._state_size], self._state_spec)
        bounces, in_contact, flight = vec[self._state_size:]
        self._bounces, self._in_contact, self._flight_steps = int(bounces), bool(in_contact), int(flight)
        return self._get_obs()

    def place_ball(
        self,
        position: np.ndarray,
        velocity: np.ndarray | None = None,
        spin: np.ndarray | None = None,
    ) -> np.ndarray:
        """Puts the ball somewhere (for tests and demos), the arm untouched; clears contact flags.

        Args:
            position: ``(3,)`` ball centre (m, world).
            velocity: ``(3,)`` linear velocity (m/s, world); zero if None.
            spin: ``(3,)`` angular velocity (rad/s, world); zero if None.

        Returns:
            ``(21,)`` observation.
        """
        d = self.data
        d.qpos[3:6] = np.asarray(position, dtype=np.float64)
        d.qpos[6:10] = (1.0, 0.0, 0.0, 0.0)
        d.qvel[3:6] = 0.0 if velocity is None else np.asarray(velocity, dtype=np.float64)
        d.qvel[6:9] = 0.0 if spin is None else np.asarray(spin, dtype=np.float64)  # body = world
        self._in_contact = False
        self._flight_steps = self.min_flight_steps
        return self._get_obs()

    def reset_model(self) -> np.ndarray:
        rng = self.np_random
        qpos = self.init_qpos.copy()
        qvel = np.zeros(self.model.nv)
        qpos[0:3] = np.array(HOME_QPOS) + rng.uniform(-self.arm_noise, self.arm_noise, size=3)
        # paddle top of that pose, then the ball relative to it
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        paddle = self.data.site_xpos[self._site].copy()
        qpos[3:5] = paddle[:2] + rng.uniform(-0.03, 0.03, size=2)
        qpos[5] = paddle[2] + BALL_RADIUS + rng.uniform(0.25, 0.40)
        qpos[6:10] = (1.0, 0.0, 0.0, 0.0)
        qvel[3:5] = rng.normal(0.0, 0.05, size=2)
        self.set_state(qpos, qvel)
        self._bounces = 0
        self._in_contact = False
        self._flight_steps = self.min_flight_steps
        return self._get_obs()

    def _get_reset_info(self) -> dict[str, Any]:
        return {"bounces": 0}

    # ----------------------------------------------------------------------------------------
    # control

    def _joint_acc_torque(self, qacc: np.ndarray) -> np.ndarray:
        """Torques that give joint accelerations ``qacc (3,)`` now (robot-only inverse dynamics)."""
        rd = self._robot_data
        rd.qpos[:] = self.data.qpos[0:3]
        rd.qvel[:] = self.data.qvel[0:3]
        rd.qacc[:] = qacc
        mujoco.mj_inverse(self._robot_model, rd)
        return rd.qfrc_inverse.copy()

    def _opspace_torque(self, xacc: np.ndarray, robot: bool = False) -> np.ndarray:
        """Torques that give the paddle point the acceleration ``xacc (3,)``: operational space.

        ``tau = J^T Lambda (xacc - Jdot qdot) + bias - passive`` with
        ``Lambda = (J M^-1 J^T + eps I)^-1``. Needs the position- and velocity-dependent
        quantities of the current state (``mj_step1``). ``M`` includes the implicit integrator's
        damping term ``h D``, so that the discrete step realises the commanded acceleration rather
        than the continuous-time one (without it the error is ~0.1 % in z as well).

        Args:
            xacc: ``(3,)`` wanted acceleration of the paddle top (m/s^2, world).
            robot: evaluate on the robot-only model's data (the arm's dofs are its only dofs;
                see :meth:`paddle_acceleration_action`) instead of the simulation's.
        """
        d = self._robot_data if robot else self.data
        jacp, jdot, mfull = self._jacobians(robot)
        J = jacp[:, :3]
        qd = d.qvel[0:3]
        m_inv = _inv3(mfull[:3, :3] + self._hdamping)
        lam = _inv3(J @ m_inv @ J.T + self._eps_eye)
        f = lam @ (xacc - jdot[:, :3] @ qd)
        return J.T @ f + d.qfrc_bias[0:3] - d.qfrc_passive[0:3]

    def _jacobians(self, robot: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The paddle top's Jacobian, its time derivative and the mass matrix at the current state of
        the simulation's data, or of the robot-only model's (``robot``), in that model's dofs."""
        if robot:
            m, d = self._robot_model, self._robot_data
            site, body, jacp, jdot, mfull = self._robot_kin
        else:
            m, d = self.model, self.data
            site, body, jacp, jdot, mfull = self._site, self._paddle_body, self._jacp, self._jdot, self._mfull
        mujoco.mj_jacSite(m, d, jacp, None, site)
        mujoco.mj_jacDot(m, d, jdot, None, d.site_xpos[site], body)
        mujoco.mj_fullM(m, d, mfull)
        return jacp, jdot, mfull

    def paddle_acceleration_action(self, obs: np.ndarray, xacc: np.ndarray) -> np.ndarray:
        """The action of this env's ``action_mode`` that commands the paddle top's acceleration.

        A controller written in operational space
        (:class:`envs.ball_paddle_scripted.ScriptedJuggler`) acts in every mode through this:
        ``opspace_acc`` scales ``xacc``; ``joint_acc`` solves ``J qacc = xacc - Jdot qdot`` (J is the
        arm's square 3 x 3 Jacobian); ``torque`` takes the operational-space torque of the step's
        first state and holds it over the control step (the acceleration modes recompute theirs at
        every physics step). ``acc_damping`` is undone over the control step (the velocity it ends
        with is that of ``xacc``). Computed on the robot-only model from the joints in ``obs``
        (15-20), so any observation of this env's layout works, not only the current one.

        Args:
            obs: ``(21,)`` observation (only the joint positions and velocities are read).
            xacc: ``(3,)`` wanted paddle-top acceleration (m/s^2, world).

        Returns:
            ``(3,)`` float32 action, clipped to ``[-1, 1]``.

        Raises:
            ValueError: on wrong shapes or non-finite input.
        """
        o, acc = np.asarray(obs, dtype=np.float64), np.asarray(xacc, dtype=np.float64)
        if o.shape != (OBS_DIM,) or acc.shape != (3,):
            raise ValueError(f"need obs ({OBS_DIM},) and xacc (3,), got {o.shape} and {acc.shape}")
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(acc))):
            raise ValueError("paddle_acceleration_action got a non-finite observation or acceleration")
        m, d = self._robot_model, self._robot_data
        d.qpos[:], d.qvel[:], d.qacc[:] = o[15:18], o[18:21], 0.0
        mujoco.mj_forward(m, d)
        qd = d.qvel[0:3]
        if self.action_mode == "torque":
            return np.clip(self._opspace_torque(acc, robot=True) / self._gear, -1.0, 1.0).astype(np.float32)
        jacp, jdot, _ = self._jacobians(robot=True)
        if self.action_mode == "joint_acc":
            want, vel = np.linalg.solve(jacp[:, :3], acc - jdot[:, :3] @ qd), qd
        else:
            want, vel = acc, jacp[:, :3] @ qd
        cmd = want
        if self.acc_damping > 0:
            # the env subtracts k v at every physics step: v_N = v_0 r + (cmd / k)(1 - r), r = (1 - k h)^N;
            # the command whose step ends at v_0 + want N h, i.e. realises ``want`` on average
            k, h, n = self.acc_damping, self._h, self.frame_skip
            r = (1.0 - k * h) ** n
            cmd = k * (vel + want * n * h - vel * r) / (1.0 - r)
        return np.clip(cmd / self._scale, -1.0, 1.0).astype(np.float32)

    def _command(self, action: np.ndarray) -> np.ndarray:
        """The commanded acceleration of the acceleration modes, ``(3,)``."""
        acc = self._scale * action
        if self.acc_damping > 0:
            d = self.data
            if self.action_mode == "joint_acc":
                vel = d.qvel[0:3]
            else:
                mujoco.mj_jacSite(self.model, d, self._jacp, None, self._site)
                vel = self._jacp[:, :3] @ d.qvel[0:3]
            acc = acc - self.acc_damping * vel
        return acc

    def _update_contact(self) -> int:
        """Bookkeeping after a physics step; returns 1 on a counted contact onset, else 0."""
        d = self.data
        touching = False
        if d.ncon:
            pair = self._pair_geoms
            touching = any(tuple(g) in pair for g in d.contact.geom.tolist())
        onset = 0
        if touching:
            if not self._in_contact and self._flight_steps >= self.min_flight_steps:
                onset = 1
            self._flight_steps = 0
        else:
            self._flight_steps += 1
        self._in_contact = touching
        return onset

    def do_simulation(self, ctrl: np.ndarray, n_frames: int) -> None:  # type: ignore[override]
        """Steps the physics ``n_frames`` times under the normalised action ``ctrl (3,)``.

        In the acceleration modes the torque is recomputed before each physics step, from the
        state after ``mj_step1``; contacts are checked after each step.
        """
        a = np.asarray(ctrl, dtype=np.float64)
        if a.shape != (self.model.nu,):
            raise ValueError(f"action must have shape ({self.model.nu},), got shape {a.shape}")
        m, d = self.model, self.data
        self._step_bounces = 0
        self._saturated_steps = 0
        if self.action_mode == "torque":
            d.ctrl[:] = a
            for _ in range(n_frames):
                mujoco.mj_step(m, d)
                self._step_bounces += self._update_contact()
            return
        for _ in range(n_frames):
            mujoco.mj_step1(m, d)
            acc = self._command(a)
            if self.action_mode == "joint_acc":
                tau = self._joint_acc_torque(acc)
            else:
                tau = self._opspace_torque(acc)
            u = tau / self._gear
            if np.any(np.abs(u) > 1.0):
                self._saturated_steps += 1
            d.ctrl[:] = u
            mujoco.mj_step2(m, d)
            self._step_bounces += self._update_contact()

    def step(  # type: ignore[override]
        self, action: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(validate_action(action, self.action_space), -1.0, 1.0)
        obs_before = self._get_obs()
        terms: dict[str, float] = {
            k: float(v) for k, v in reward_terms(obs_before, a, self.reward_params, self.reward_type).items()
        }
        self.do_simulation(a, self.frame_skip)
        self._bounces += self._step_bounces
        obs = self._get_obs()
        done = bool(terminated(obs))
        if self.reward_type == "dense":
            p = self.reward_params
            terms["reward_bounce"] = p.bounce_weight * self._step_bounces
            terms["reward_termination"] = -p.termination_weight if done else 0.0
        rew = 0.0
        for value in terms.values():
            rew += value
        info: dict[str, Any] = {
            **terms,
            "bounces": self._bounces,
            "bounces_step": self._step_bounces,
            "ball_height": float(ball_height(obs)),
            "saturated": self._saturated_steps,
        }
        return obs, rew, done, False, info
