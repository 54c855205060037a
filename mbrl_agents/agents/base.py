"""Model-based agents on Stable-Baselines3's own machinery: collect -> fit a model -> plan -> act.

:class:`ModelBasedAlgorithm` subclasses SB3's ``OffPolicyAlgorithm``, so ``learn`` (callbacks,
progress bar, TensorBoard logger, ``reset_num_timesteps``), ``predict``, the replay buffer and its
``save_replay_buffer``, VecEnvs and the zip format are SB3's. What differs is the policy and
``train``:

- the policy (:class:`PlannerPolicy`) owns a :class:`~mbrl_agents.models.world_model.WorldModel`
  (forward model, the env's exact reward and termination where it exports them, else learned
  ones) and a planner; its action is a plan. :class:`MPCPolicy` plans through the one
  receding-horizon layer, :class:`~mbrl_agents.control.mpc.MPC`;
- ``train`` refits the model on everything in the replay buffer (every ``refit_every`` env
  steps, after ``learning_starts`` uniform-random steps) and logs ``model/...``. SB3 collects
  one env step per rollout and calls ``train`` after each; the refit schedule lives in ``train``,
  so that a rollout starts at every episode boundary (where checkpoints are taken) and
  ``learn(n)`` stops at ``n``;
- every planned action logs ``plan/decision_ms``, ``plan/iterations``, ``plan/predicted_return``.

Reward becomes cost in exactly one place, :meth:`WorldModel.cost
<mbrl_agents.models.world_model.WorldModel.cost>`. Terminations, where the
env has them (a known function or a learned classifier), enter the plan through an "alive" flag
appended to the state: after a predicted termination a rollout earns nothing.

Loading never unpickles: every item of the zip that SB3 would ``cloudpickle.loads`` (spaces,
schedules, buffers of the last observation ...) is rebuilt from plain data or dropped, and the
weights are read with ``torch.load(weights_only=True)``.

Notation: ``B`` parallel envs (observations ``(B, d)``), ``m`` action dims, ``H`` horizon.
"""

from __future__ import annotations

import io
import json
import logging
import math
import pathlib
import time
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import VecEnv
from torch import Tensor, nn

import envs  # noqa: F401  - registers the mbrl/ env ids, whose exact functions the agents read
from mbrl_agents.configs import build_config, plain
from mbrl_agents.control.mpc import MPC
from mbrl_agents.models.base import ForwardModel
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.reward import (
    LearnedOutcome,
    RewardConfig,
    RewardFn,
    TransitionRewardFn,
    known_reward,
    known_transition_reward,
)
from mbrl_agents.models.termination import TerminationFn, known_termination
from mbrl_agents.models.world_model import WorldModel
from mbrl_agents.threads import ThreadScope, resolve_threads, torch_threads

SelfLoad = TypeVar("SelfLoad", bound="SafeLoad")
LOG = logging.getLogger(__name__)
M = TypeVar("M")


class PlanningError(RuntimeError):
    """The planner or the model produced something unusable (NaN actions, a diverged model)."""


# --------------------------------------------------------------------------------------------
# the env's functions, the world model and the data
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EnvFunctions:
    """What is known exactly of an env's reward and termination (None where nothing is)."""

    reward: RewardFn | None = None
    """``r(obs, action)``."""
    transition_reward: TransitionRewardFn | None = None
    """``r(obs, action, next_obs)`` (Gymnasium's MuJoCo tasks, :mod:`envs.gym_tasks`)."""
    termination: TerminationFn | None = None
    """``terminated(next_obs)``."""
    never_terminates: bool = False
    """The env is known never to terminate (nothing to learn, no alive flag to carry)."""
    note: str = ""
    """Why an exact reward is missing (for the log)."""


def env_functions(env_id: str | None, env_kwargs: dict[str, Any] | None = None) -> EnvFunctions:
    """The exact torch reward and termination of a registered env (None where it has none).

    Args:
        env_id: the Gymnasium id (None: nothing is known).
        env_kwargs: the constructor arguments the env was made with (e.g. ``obs="angle"``).
    """
    # an id read from a saved file: only registered ids, never "module:Env" (that would import code)
    if env_id is None or ":" in env_id or env_id not in gym.registry:
        return EnvFunctions()
    try:
        env = gym.make(env_id, **(env_kwargs or {}))
    except Exception:  # an id we cannot make here: learn both
        return EnvFunctions()
    try:
        task = known_transition_reward(env)
        if task is not None:
            return EnvFunctions(None, task.reward, task.termination if task.terminates else None,
                                not task.terminates, task.note)
        return EnvFunctions(known_reward(env), None, known_termination(env))
    finally:
        env.close()


def env_identity(env: VecEnv | None) -> tuple[str | None, dict[str, Any]]:
    """The id and constructor arguments of a VecEnv's first env, where they are plain data.

    Returns:
        ``(env_id, env_kwargs)``; ``(None, {})`` without an env, a spec, or with arguments that
        are not JSON (then the env's functions cannot be rebuilt from the id, on load least of all).
    """
    if env is None:
        return None, {}
    spec = env.get_attr("spec", 0)[0]
    if spec is None:
        return None, {}
    kwargs = dict(spec.kwargs)
    try:
        json.dumps(kwargs)
    except TypeError:
        return None, {}
    return spec.id, kwargs


def make_world_model(model: ForwardModel, obs_dim: int, act_dim: int, env_id: str | None,
                     env_kwargs: dict[str, Any] | None, reward: dict[str, Any] | None, seed: int,
                     device: str | torch.device = "cpu", reward_fn: TransitionRewardFn | None = None,
                     termination_fn: TerminationFn | None = None) -> WorldModel:
    """The world model of an agent: ``model`` with the exact reward and termination where known.

    Args:
        model: the forward model.
        obs_dim: d.
        act_dim: m.
        env_id: the env's Gymnasium id (None: learn reward and termination).
        env_kwargs: the env's constructor arguments (its reward may depend on them).
        reward: :class:`~mbrl_agents.models.reward.RewardConfig` overrides for a learned reward
            (``use_known=False`` learns the reward and termination of an env that exports them).
        seed: seeds the learned models and the world model's generator.
        device: the learned parts' and the generator's device.
        reward_fn: a user's exact ``r(obs, action, next_obs)``; overrides the env's.
        termination_fn: a user's exact ``terminated(next_obs)``; overrides the env's.

    Raises:
        ValueError: for an unknown reward setting, or a function of the wrong output shape/dtype.
    """
    config = build_config(RewardConfig, {"seed": int(seed), **(reward or {})}, "reward")
    known = env_functions(env_id, env_kwargs) if config.use_known else EnvFunctions()
    if known.note and reward_fn is None:
        LOG.info("%s: %s; learning the reward instead", env_id, known.note)
    transition = reward_fn if reward_fn is not None else known.transition_reward
    return WorldModel(model, obs_dim, act_dim, reward=None if reward_fn is not None else known.reward,
                      transition_reward=transition,
                      termination=termination_fn if termination_fn is not None else known.termination,
                      reward_config=config, seed=int(seed), device=device,
                      learn_termination=not known.never_terminates)


def buffer_transitions(buffer: ReplayBuffer, action_space: spaces.Box,
                       dtype: torch.dtype = torch.float64) -> Transitions:
    """The replay buffer's transitions with actions in the env's units (SB3 stores them in [-1, 1])."""
    data = Transitions.from_replay_buffer(buffer, dtype)
    low = torch.as_tensor(action_space.low, dtype=dtype)
    high = torch.as_tensor(action_space.high, dtype=dtype)
    act = low + 0.5 * (data.act + 1.0) * (high - low)
    return Transitions(data.obs, act, data.next_obs, data.reward, data.terminated)


def fit_and_log(fit: Callable[[Transitions], dict[str, float]], data: Transitions, logger: Logger,
                who: str, num_timesteps: int, agent: Any = None) -> dict[str, float] | None:
    """Runs a world-model fit and records ``model/...``; None when the data do not allow one yet.

    Args:
        fit: the fit, e.g. :meth:`PlannerPolicy.fit` or :meth:`WorldModel.fit`.
        data: every real transition.
        logger: SB3's logger.
        who: the agent's name, for messages.
        num_timesteps: env steps so far, for messages.
        agent: the fit's wall time is added to its ``fit_time_s`` (the run's total, which
            :func:`~mbrl_agents.training.train` reports as ``fit_wall_time_s``).

    Raises:
        PlanningError: if a metric of the fit is not finite (a diverged model).
    """
    t0 = time.perf_counter()
    try:
        metrics = fit(data)
    except DataError as err:
        warnings.warn(f"{who}: model fit skipped at {num_timesteps} steps: {err}", stacklevel=3)
        return None
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise PlanningError(f"{who}: the model fit diverged (non-finite {', '.join(bad)})")
    elapsed = time.perf_counter() - t0
    if agent is not None:
        agent.fit_time_s = float(getattr(agent, "fit_time_s", 0.0)) + elapsed
    logger.record("model/fit_time_s", elapsed)
    logger.record("model/n_transitions", len(data))
    for key, value in metrics.items():
        logger.record(f"model/{key}", value)
    return metrics


# --------------------------------------------------------------------------------------------
# the policy
# --------------------------------------------------------------------------------------------


class PlannerPolicy(BasePolicy):
    """An SB3 policy whose actions are plans on a :class:`~mbrl_agents.models.world_model.WorldModel`.

    Subclasses implement :meth:`_build_model` (the forward model) and :meth:`_plan`, and may add
    to :meth:`_planner_state` / :meth:`_load_planner_state` and :meth:`reset_planner`.

    Args:
        observation_space: a flat Box.
        action_space: a Box.
        lr_schedule: unused (SB3's signature).
        env_id: the Gymnasium id, for the env's exact reward and termination (None: learn them).
        env_kwargs: the env's constructor arguments (its reward may depend on them).
        seed: seeds the model fits and the planner's generator.
        device: torch device of models and planning.
        reward: settings of the learned reward (used only when the env exports none).
        horizon: planning horizon H.
        reward_fn: an exact ``r(obs, action, next_obs)`` instead of the env's (not saved).
        termination_fn: an exact ``terminated(next_obs)`` instead of the env's (not saved).
    """

    def __init__(self, observation_space: spaces.Space[Any], action_space: spaces.Space[Any],
                 lr_schedule: Any = None, *, env_id: str | None = None,
                 env_kwargs: dict[str, Any] | None = None, seed: int | None = 0,
                 device: str | torch.device = "cpu", reward: dict[str, Any] | None = None,
                 horizon: int = 30, reward_fn: TransitionRewardFn | None = None,
                 termination_fn: TerminationFn | None = None, **_: Any) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"model-based agents need a flat Box observation space, got {observation_space}")
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"model-based agents need a Box action space, got {action_space}")
        self.obs_dim = int(observation_space.shape[0])
        self.act_dim = int(np.prod(action_space.shape))
        self.env_id = env_id
        self.seed_value = int(seed or 0)
        self.horizon = int(horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        # a parameter-less anchor, so that SB3's ``policy.device`` follows ``.to(device)``
        self._anchor = nn.Parameter(torch.empty(0, device=torch.device(device)), requires_grad=False)
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed_value)
        self.u_low = torch.as_tensor(action_space.low.reshape(-1), dtype=torch.float64)
        self.u_high = torch.as_tensor(action_space.high.reshape(-1), dtype=torch.float64)
        self.world_model = make_world_model(self._build_model(), self.obs_dim, self.act_dim, env_id,
                                            env_kwargs, reward, self.seed_value, self.device,
                                            reward_fn=reward_fn, termination_fn=termination_fn)
        self.last_plan: dict[str, float] = {}

    # ------------------------------------------------------------------ subclass hooks

    def _build_model(self) -> ForwardModel:
        """The forward model (unfitted)."""
        raise NotImplementedError

    def _plan(self, obs: Tensor, starts: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Actions ``(B, m)`` for observations ``(B, d)`` (float64) and episode starts ``(B,)``."""
        raise NotImplementedError

    def _after_fit(self) -> None:
        """Called after every fit (e.g. to re-solve a stationary control law)."""

    def _planner_state(self) -> dict[str, Any]:
        return {}

    def _load_planner_state(self, state: dict[str, Any]) -> None:
        pass

    def reset_planner(self) -> None:
        """Forgets every warm start (a new model makes old plans stale)."""

    # ------------------------------------------------------------------ the world model's parts

    @property
    def model(self) -> ForwardModel:
        """The forward model (the world model's)."""
        return self.world_model.model

    def model_as(self, cls: type[M]) -> M:
        """The forward model, checked to be a ``cls`` (for agents built on one kind of model)."""
        model = self.world_model.model
        if not isinstance(model, cls):
            raise TypeError(f"{type(self).__name__} plans on a {cls.__name__}, got {type(model).__name__}")
        return model

    @property
    def known_reward(self) -> RewardFn | None:
        """The env's exact reward, or None."""
        return self.world_model.known_reward

    @property
    def learned_reward(self) -> LearnedOutcome | None:
        """The learned reward and termination (envs without a known reward), or None."""
        return self.world_model.learned_reward

    @property
    def known_termination(self) -> TerminationFn | None:
        """The env's exact termination, or None."""
        return self.world_model.known_termination

    @property
    def has_termination(self) -> bool:
        """Whether plans carry an alive flag (the env can terminate)."""
        return self.world_model.has_termination

    @property
    def fitted(self) -> bool:
        """Whether the world model has been fitted."""
        return self.world_model.fitted

    @fitted.setter
    def fitted(self, value: bool) -> None:
        self.world_model.fitted = bool(value)

    @property
    def ready(self) -> bool:
        """Whether the model has been fitted (before that, the agent acts uniformly at random)."""
        return self.world_model.fitted

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor | None = None) -> Tensor:
        """Reward ``(...)`` of ``obs (..., d)``, ``act (..., m)`` (and ``next_obs``, for rewards of
        the transition): the env's, or the learned one."""
        return self.world_model.reward(obs, act, next_obs)

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """The planning cost of a step (:meth:`~mbrl_agents.models.world_model.WorldModel.cost`)."""
        return self.world_model.cost(x, u)

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits the world model, then makes old plans stale.

        Returns:
            Metrics keyed for the ``model/`` TensorBoard section.
        """
        metrics = self.world_model.fit(data)
        self._after_fit()
        self.reset_planner()
        return metrics

    # ------------------------------------------------------------------ acting

    def _predict(self, observation: Any, deterministic: bool = False) -> Tensor:
        obs = torch.as_tensor(observation, dtype=torch.float64, device=self.device)
        starts = torch.zeros(obs.shape[0], dtype=torch.bool)
        return self._act(obs, starts)

    def _act(self, obs: Tensor, starts: Tensor) -> Tensor:
        if not bool(torch.isfinite(obs).all()):
            raise ValueError("predict got a non-finite observation")
        if not self.ready:  # nothing to plan with yet: act as during the random warm-up
            low, high = self.u_low.to(obs), self.u_high.to(obs)
            draw = torch.rand(obs.shape[0], self.act_dim, generator=self.generator, device=self.device)
            self.last_plan = {}
            return low + draw.to(obs) * (high - low)
        t0 = time.perf_counter()
        u, info = self._plan(obs, starts)
        info["decision_ms"] = 1e3 * (time.perf_counter() - t0)
        if not bool(torch.isfinite(u).all()):
            raise PlanningError(
                f"{type(self).__name__}: the planner returned non-finite actions; the model predicts "
                f"non-finite states (has it diverged? check model/holdout_nll in TensorBoard)")
        self.last_plan = info
        return u

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3's ``predict``, for one observation ``(d,)`` or a batch ``(B, d)``.

        ``episode_start (B,)`` (as ``evaluate_policy`` passes it) resets the warm starts of the
        envs whose episode begins. Planners are deterministic given their seeded generator, so
        ``deterministic`` changes nothing.

        Before the model's first fit the actions are uniformly random (seeded), as in the warm-up.

        Raises:
            ValueError: for an observation of the wrong shape or with NaN/inf entries.
            PlanningError: when the plan is not finite.
        """
        self.set_training_mode(False)
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.shape == (self.obs_dim,)
        if not single and (obs.ndim != 2 or obs.shape[1] != self.obs_dim):
            raise ValueError(f"observation must have shape ({self.obs_dim},) or (B, {self.obs_dim}), "
                             f"got {obs.shape}")
        batch = obs[None] if single else obs
        B = batch.shape[0]
        if episode_start is None:
            starts = torch.zeros(B, dtype=torch.bool)
        else:
            starts = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1))
            if starts.numel() != B:
                starts = torch.ones(B, dtype=torch.bool)
        with torch.no_grad():
            u = self._act(torch.as_tensor(batch, device=self.device), starts)
        space = self.action_space
        assert isinstance(space, spaces.Box)
        actions = u.detach().cpu().numpy().reshape((-1, *space.shape))
        actions = np.clip(actions, space.low, space.high).astype(space.dtype)
        return (actions[0] if single else actions), state

    # ------------------------------------------------------------------ persistence

    def get_extra_state(self) -> dict[str, Any]:
        """The policy's generator and planner state (the world model saves its own)."""
        return {"generator": self.generator.get_state(), "planner": self._planner_state()}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state`."""
        self.generator.set_state(state["generator"])
        self._load_planner_state(state["planner"])


class MPCPolicy(PlannerPolicy):
    """A planner policy that acts through one batched :class:`~mbrl_agents.control.mpc.MPC`.

    Subclasses implement :meth:`_new_mpc`; episode starts reset the MPC's plans of those envs,
    a refit invalidates (``invalidate_on_refit``) or forgets its plans.
    """

    #: after a refit: True keeps the old plan as a warm candidate (MPC.invalidate), False forgets it
    invalidate_on_refit: ClassVar[bool] = False
    #: the dtype plans are made in
    dtype: torch.dtype = torch.float64

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._mpc: MPC | None = None

    def _new_mpc(self) -> MPC:
        raise NotImplementedError

    @property
    def mpc(self) -> MPC:
        """The receding-horizon controller (made on first use)."""
        if self._mpc is None:
            self._mpc = self._new_mpc()
        return self._mpc

    @property
    def stale(self) -> bool:
        """Whether the next decision re-plans cold because the plan predates the last refit."""
        return self._mpc is not None and self._mpc.stale

    def reset_planner(self) -> None:
        if self._mpc is None:
            return
        if self.invalidate_on_refit:
            self._mpc.invalidate()
        else:
            self._mpc.reset()

    def _plan_info(self, mpc: MPC) -> dict[str, float]:
        """Diagnostics of the last decision (``plan/...``)."""
        plan = mpc.plan
        assert plan is not None
        info = {"replanned": float(mpc.last_event != "tube")}
        if mpc.last_event != "tube":
            info.update(iterations=float(plan.iterations), predicted_return=float(-plan.cost.mean()))
        return info

    def _plan(self, obs: Tensor, starts: Tensor) -> tuple[Tensor, dict[str, float]]:
        mpc = self.mpc
        if bool(starts.any()):
            mpc.reset(starts.to(obs.device))
        x = self.world_model.planning_state(obs.to(self.dtype))
        u = mpc.act(x)
        return u.to(torch.float64), self._plan_info(mpc)

    def _planner_state(self) -> dict[str, Any]:
        return {"mpc": None if self._mpc is None else self._mpc.state_dict()}

    def _load_planner_state(self, state: dict[str, Any]) -> None:
        self._mpc = None
        if state.get("mpc") is not None:
            self.mpc.load_state_dict(state["mpc"])


# --------------------------------------------------------------------------------------------
# persistence shared by our algorithms
# --------------------------------------------------------------------------------------------


class SafeLoad:
    """Mixin: SB3's ``load`` without unpickling anything from the file.

    Every item SB3 would deserialise with cloudpickle is replaced (:func:`safe_load_objects`):
    the spaces are rebuilt from their saved bounds, the policy class is the agent's, the rest
    (last observations, episode buffers ...) is reset. Weights are loaded with
    ``torch.load(weights_only=True)``.
    """

    @classmethod
    def _safe_policy_class(cls) -> type[BasePolicy]:
        raise NotImplementedError

    @classmethod
    def _safe_objects(cls, safe: dict[str, Any]) -> dict[str, Any]:
        """Hook: adjust the replacements (e.g. items that ``_setup_model`` rebuilds)."""
        return safe

    @classmethod
    def load(cls: type[SelfLoad], path: str | pathlib.Path | io.BufferedIOBase,  # type: ignore[misc]
             env: GymEnv | str | None = None, device: torch.device | str = "auto",
             custom_objects: dict[str, Any] | None = None, print_system_info: bool = False,
             force_reset: bool = True, **kwargs: Any) -> SelfLoad:
        """SB3's ``load``, without unpickling anything from the file.

        Args:
            path: the zip (with or without ``.zip``) or a file-like.
            env: an env, VecEnv or env id to continue on (None: prediction only).
            device, print_system_info, force_reset, kwargs: as in SB3.
            custom_objects: replacements that take precedence over the safe ones.

        Raises:
            ValueError: if the file was not saved by this agent.
        """
        safe = cls._safe_objects(safe_load_objects(path, cls._safe_policy_class(), cls.__name__))
        safe.update(custom_objects or {})
        if isinstance(env, str):
            env = gym.make(env)
        return super().load(path, env=env, device=device,  # type: ignore[misc,no-any-return]
                            custom_objects=safe, print_system_info=print_system_info,
                            force_reset=force_reset, **kwargs)


# --------------------------------------------------------------------------------------------
# the algorithm
# --------------------------------------------------------------------------------------------


class ModelBasedAlgorithm(SafeLoad, ThreadScope, OffPolicyAlgorithm):
    """The lecture's loop as an SB3 algorithm: random steps, then fit the model and plan.

    Args:
        env: env id, env or VecEnv.
        policy_kwargs: the policy's settings (plain data: they are saved as JSON).
        learning_starts: uniform-random steps before the first fit.
        refit_every: refit the model every this many steps of the (vectorised) env, i.e. every
            ``refit_every * n_envs`` transitions.
        buffer_size: replay buffer capacity (transitions per env).
        threads: torch threads inside ``learn`` / ``predict`` (``"auto"``: 1 on the CPU, see
            :func:`~mbrl_agents.threads.resolve_threads`; None: leave torch's setting); restored afterwards.
        reward_fn: an exact batched ``r(obs (..., d), action (..., m), next_obs (..., d)) -> (...)``
            to plan with instead of the env's (or a learned) reward. Code is not saved: pass it
            again to ``load`` (``PETS.load(path, reward_fn=fn)``).
        termination_fn: an exact ``terminated(next_obs (..., d)) -> bool (...)``, likewise.
        tensorboard_log, verbose, device, seed: as in SB3.
        policy: the policy class (SB3's ``load`` passes it; leave it to the subclass).
    """

    #: wall seconds that ``learn`` spent in model fits (summed over the run; saved with the agent)
    fit_time_s: float = 0.0

    policy_class_default: ClassVar[type[PlannerPolicy]]
    policy: PlannerPolicy

    def __init__(self, env: GymEnv | str | None, policy_kwargs: dict[str, Any] | None = None,
                 learning_starts: int = 200, refit_every: int = 50, buffer_size: int = 1_000_000,
                 tensorboard_log: str | None = None, verbose: int = 0, device: torch.device | str = "auto",
                 seed: int | None = None, policy: Any = None, threads: int | str | None = "auto",
                 reward_fn: TransitionRewardFn | None = None, termination_fn: TerminationFn | None = None,
                 _init_setup_model: bool = True) -> None:
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        if refit_every < 1 or learning_starts < 0:
            raise ValueError(f"need refit_every >= 1 and learning_starts >= 0, got {refit_every}, "
                             f"{learning_starts}")
        policy_class = policy if isinstance(policy, type) else self.policy_class_default
        if isinstance(env, str):
            env = gym.make(env)
        if env is not None:
            check_spaces(env.observation_space, env.action_space, type(self).__name__)
        super().__init__(
            policy_class, env,  # type: ignore[arg-type]
            learning_rate=0.0, buffer_size=buffer_size, learning_starts=learning_starts, batch_size=256,
            train_freq=(1, "step"), gradient_steps=1,
            policy_kwargs=plain(policy_kwargs or {}), tensorboard_log=tensorboard_log,
            verbose=verbose, device=device, support_multi_env=True, seed=seed, sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.refit_every = int(refit_every)
        #: the refit slot (vec-env steps // refit_every) of the last fit; fits start in the first
        #: slot past learning_starts, as SB3 with train_freq = refit_every would have it
        self.refit_slot = int(learning_starts) // self.refit_every
        self.threads = threads
        resolve_threads(threads, self.device)  # fail early on a bad value
        self.agent_class = type(self).__name__
        self.env_id, self.env_kwargs = env_identity(self.env)
        self.spaces_spec: dict[str, Any] | None = None
        if self.env is not None:
            self.spaces_spec = spaces_spec(self.observation_space, self.action_space)
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def _safe_policy_class(cls) -> type[BasePolicy]:
        return cls.policy_class_default

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.replay_buffer_class = ReplayBuffer
        if self.replay_buffer is None:
            self.replay_buffer = ReplayBuffer(self.buffer_size, self.observation_space, self.action_space,
                                              device="cpu", n_envs=self.n_envs)
        kwargs = {k: v for k, v in self.policy_kwargs.items() if k != "device"}
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, env_id=self.env_id,
            env_kwargs=self.env_kwargs, seed=self.seed, device=self.device, reward_fn=self.reward_fn,
            termination_fn=self.termination_fn, **kwargs)
        self.policy = self.policy.to(self.device)
        self.train_freq = (1, "step")
        self._convert_train_freq()

    # ------------------------------------------------------------------ the loop

    def _sample_action(self, learning_starts: int, action_noise: Any = None,
                       n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts or not self.policy.ready:
            unscaled = np.array([self.action_space.sample() for _ in range(n_envs)])
        else:
            assert self._last_obs is not None
            unscaled, _ = self.policy.predict(self._last_obs, episode_start=self._last_episode_starts)
            for key, value in self.policy.last_plan.items():
                self.logger.record_mean(f"plan/{key}", value)
        scaled = self.policy.scale_action(unscaled)
        return self.policy.unscale_action(scaled), scaled

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        self._last_episode_starts = np.asarray(dones, dtype=bool).copy()

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """Refits the model on every transition in the replay buffer and logs ``model/...``, when
        the env steps have entered a new refit slot (every ``refit_every`` steps)."""
        slot = (self.num_timesteps // max(self.n_envs, 1)) // self.refit_every
        if slot <= getattr(self, "refit_slot", -1):
            return
        self.refit_slot = slot
        assert self.replay_buffer is not None
        assert isinstance(self.action_space, spaces.Box)
        data = buffer_transitions(self.replay_buffer, self.action_space)
        if fit_and_log(self.policy.fit, data, self.logger, type(self).__name__, self.num_timesteps,
                       self) is None:
            return
        self._n_updates += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def fit_model(self) -> dict[str, float]:
        """Fits the model on the replay buffer now (e.g. after ``load_replay_buffer``)."""
        assert self.replay_buffer is not None and isinstance(self.action_space, spaces.Box)
        return self.policy.fit(buffer_transitions(self.replay_buffer, self.action_space))

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SB3's ``predict``: the planned action(s) for ``observation (d,)`` or ``(B, d)``."""
        with torch_threads(self._thread_count()):
            return self.policy.predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------------ persistence

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "train_freq", "lr_schedule", "replay_buffer_class",
                "ep_info_buffer", "ep_success_buffer", "_last_obs", "_last_original_obs",
                "_last_episode_starts", "action_noise", "reward_fn", "termination_fn"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy"], []


def check_spaces(observation_space: spaces.Space[Any], action_space: spaces.Space[Any], who: str) -> None:
    """One clear error for spaces a model-based agent cannot learn on.

    Raises:
        ValueError: for anything but a flat (1-D) Box observation and a Box action space.
    """
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"{who} needs a continuous Box action space, got {action_space} "
                         f"({type(action_space).__name__})")
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise ValueError(f"{who} needs an action space with finite bounds (the action limits, e.g. "
                         f"PILCO's u_max), got {action_space}; wrap the env in one with explicit limits")
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise ValueError(f"{who} needs a flat Box observation space (a vector), got {observation_space}; "
                         f"discrete, dict and image observations are not supported")


def _box_spec(space: spaces.Space[Any]) -> dict[str, Any]:
    if not isinstance(space, spaces.Box):
        raise ValueError(f"model-based agents need Box spaces, got {type(space).__name__}")
    return {"low": space.low.tolist(), "high": space.high.tolist(), "shape": list(space.shape),
            "dtype": str(space.dtype)}


def _box(spec: dict[str, Any]) -> spaces.Box:
    dtype = np.dtype(spec["dtype"])
    shape = tuple(spec["shape"])
    low = np.asarray(spec["low"], dtype=dtype).reshape(shape)
    high = np.asarray(spec["high"], dtype=dtype).reshape(shape)
    return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)  # type: ignore[arg-type]


def spaces_spec(observation_space: spaces.Space[Any], action_space: spaces.Space[Any]) -> dict[str, Any]:
    """Plain-data bounds of both (Box) spaces; keep it as an attribute so that it is saved."""
    return {"observation": _box_spec(observation_space), "action": _box_spec(action_space)}


def safe_load_objects(path: str | pathlib.Path | io.BufferedIOBase, policy_class: type[BasePolicy],
                      agent_name: str) -> dict[str, Any]:
    """``custom_objects`` for SB3's ``load`` that leave nothing to be unpickled.

    Every item of the zip's ``data`` that SB3 would deserialise with cloudpickle is replaced:
    ``observation_space`` / ``action_space`` by Boxes rebuilt from the saved ``spaces_spec``,
    ``policy_class`` by ``policy_class``, the rest (last observations, schedules, episode
    buffers) by None, which SB3 resets on the next ``learn``.

    Raises:
        ValueError: if the file has no ``spaces_spec`` (it was not saved by one of our agents).
    """
    raw = _zip_data(path)
    saved_by = raw.get("agent_class")
    if saved_by is not None and saved_by != agent_name:
        raise ValueError(f"{path} holds a {saved_by}, not a {agent_name}")
    safe: dict[str, Any] = {key: None for key, value in raw.items()
                            if isinstance(value, dict) and ":serialized:" in value}
    spec = raw.get("spaces_spec")
    if not isinstance(spec, dict):
        raise ValueError(f"{path} was not saved by a {agent_name} (it has no spaces_spec)")
    safe.update(observation_space=_box(spec["observation"]), action_space=_box(spec["action"]),
                policy_class=policy_class)
    return safe


def _zip_data(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """The plain JSON of an SB3 zip's ``data`` entry (nothing is deserialised)."""
    if isinstance(path, (str, pathlib.Path)):
        p = pathlib.Path(path)
        if not p.exists() and p.with_suffix(".zip").exists():
            p = p.with_suffix(".zip")
        with zipfile.ZipFile(p) as archive:
            text = archive.read("data").decode()
    else:
        pos = path.tell()
        with zipfile.ZipFile(path) as archive:
            text = archive.read("data").decode()
        path.seek(pos)
    data = json.loads(text)
    if not isinstance(data, dict):
        raise ValueError("the file's data entry is not a JSON object")
    return data


__all__ = ["MPCPolicy", "ModelBasedAlgorithm", "PlannerPolicy", "PlanningError", "SafeLoad",
           "buffer_transitions", "check_spaces", "env_functions", "env_identity", "fit_and_log",
           "make_world_model",
           "safe_load_objects", "spaces_spec"]
