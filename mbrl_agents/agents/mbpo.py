"""MBPO (Janner et al. 2019, "When to Trust Your Model"): SAC on real and short model-branched data.

:class:`MBPO` subclasses Stable-Baselines3's :class:`~stable_baselines3.SAC`, which is used as is:
its policy, its losses, its ``learn`` / ``predict`` / ``save``. What MBPO adds happens in ``train``,
which SB3 calls after every ``train_freq`` env steps (once ``learning_starts`` are collected):

1. every ``model_train_freq`` env steps, fit a probabilistic ensemble
   (:class:`~mbrl_agents.models.ensemble.GaussianEnsemble`) on *all* real transitions of the
   replay buffer, and -- for envs that export no reward (termination) -- a learned one;
2. per env step, branch ``rollouts_per_step`` rollouts of ``k`` model steps (TS-1: a random elite
   per row and step) from real states drawn uniformly from the replay buffer, acting with the
   current stochastic SAC policy, and store them in a separate model buffer (the last
   ``model_retain_steps`` env steps' worth of rollouts);
3. run SAC's gradient steps on mixed batches: a fraction ``real_ratio`` from the replay buffer,
   the rest from the model buffer.

Rewards of model transitions come from the env's exact torch reward where it exports one
(:func:`~mbrl_agents.agents.base.env_functions`), else from a
:class:`~mbrl_agents.models.reward.LearnedOutcome` fitted together with the ensemble.

Notation: ``N`` branched rollouts, ``d`` observation dims, ``m`` action dims, ``k`` rollout length.
Actions are in env units when they go into the model, in SB3's ``[-1, 1]`` scaling in the buffers.

Loading never unpickles: every cloudpickled item of the zip is replaced
(:func:`~mbrl_agents.agents.base.safe_load_objects`) and what SAC needs of them is rebuilt from
plain data saved next to them (learning-rate schedule, ``train_freq``, ``policy_kwargs``).
"""

from __future__ import annotations

import json
from typing import Any, TypeVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, TrainFreq
from stable_baselines3.common.utils import LinearSchedule, get_device
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.sac.policies import SACPolicy
from torch import Tensor, nn

from mbrl_agents.agents.base import (
    PlanningError,
    SafeLoad,
    buffer_transitions,
    env_identity,
    fit_and_log,
    make_world_model,
    spaces_spec,
)
from mbrl_agents.agents.forward_models import ensemble_config, ensemble_model, ensemble_overrides
from mbrl_agents.configs import plain
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.models.reward import TransitionRewardFn
from mbrl_agents.models.structured import StructuredModel
from mbrl_agents.models.termination import TerminationFn
from mbrl_agents.models.world_model import WorldModel
from mbrl_agents.threads import ThreadScope, resolve_threads

SelfMBPO = TypeVar("SelfMBPO", bound="MBPO")

#: ``policy_kwargs`` entries that are classes, saved by name and looked up in these modules only.
_CLASS_KWARGS: dict[str, tuple[Any, type]] = {
    "activation_fn": (nn, nn.Module),
    "optimizer_class": (torch.optim, torch.optim.Optimizer),
}


# --------------------------------------------------------------------------------------------
# plain-data forms of SAC's non-JSON settings
# --------------------------------------------------------------------------------------------


def _policy_kwargs_spec(policy_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """``policy_kwargs`` as JSON data: ``activation_fn`` / ``optimizer_class`` by class name.

    Raises:
        ValueError: for an entry that is neither plain data nor one of those classes (it could
            not be restored on load without unpickling).
    """
    spec: dict[str, Any] = {}
    for key, value in (policy_kwargs or {}).items():
        if key in _CLASS_KWARGS and isinstance(value, type):
            module, base = _CLASS_KWARGS[key]
            name = value.__name__
            if not issubclass(value, base) or getattr(module, name, None) is not value:
                raise ValueError(f"policy_kwargs[{key!r}] must be a class of {module.__name__}, got {value}")
            spec[key] = {"class": name}
            continue
        plain_value = plain(value)
        try:
            json.dumps(plain_value)
        except TypeError:
            raise ValueError(f"policy_kwargs[{key!r}] = {value!r} is not plain data; MBPO saves its "
                             "settings as JSON (classes only as activation_fn / optimizer_class)") from None
        spec[key] = plain_value
    return spec


def _policy_kwargs_from_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`_policy_kwargs_spec` (class names are looked up, never imported)."""
    out: dict[str, Any] = {}
    for key, value in spec.items():
        if key in _CLASS_KWARGS and isinstance(value, dict) and set(value) == {"class"}:
            module, base = _CLASS_KWARGS[key]
            cls = getattr(module, str(value["class"]), None)
            if not (isinstance(cls, type) and issubclass(cls, base)):
                raise ValueError(f"policy_kwargs[{key!r}]: {value['class']!r} is not a class of "
                                 f"{module.__name__}")
            out[key] = cls
        else:
            out[key] = value
    return out


def _fused_adam(policy_kwargs: dict[str, Any] | None, device: torch.device | str) -> dict[str, Any] | None:
    """``policy_kwargs`` with ``optimizer_kwargs={"fused": True}`` added where SAC's optimiser is
    the default Adam, none are given and the device is a CPU or a CUDA GPU.

    MBPO's cost is SAC's gradient steps (20 per env step); the fused Adam update is the same
    arithmetic in one kernel per parameter group instead of a dozen small ops per tensor: 12 %
    less time per ``train(20)`` on InvertedDoublePendulum's 256 x 256 SAC (2 cores, one thread).
    """
    kwargs = dict(policy_kwargs or {})
    adam = kwargs.get("optimizer_class", torch.optim.Adam) is torch.optim.Adam
    if "optimizer_kwargs" in kwargs or not adam or get_device(device).type not in ("cpu", "cuda"):
        return policy_kwargs
    kwargs["optimizer_kwargs"] = {"fused": True}
    return kwargs


def _learning_rate_spec(learning_rate: float | Any) -> float | list[float]:
    """A constant as is; a schedule as ``[value at progress 1, value at progress 0]``."""
    if callable(learning_rate):
        return [float(learning_rate(1.0)), float(learning_rate(0.0))]
    return float(learning_rate)


def _learning_rate_from_spec(spec: float | list[float]) -> float | LinearSchedule:
    if isinstance(spec, list):
        return LinearSchedule(float(spec[0]), float(spec[1]), 1.0)
    return float(spec)


def _rollout_schedule(rollout_length: int | list[int] | tuple[int, ...]) -> list[int]:
    """``k`` or MBPO's ``[start_step, end_step, k_start, k_end]`` as the 4-list form.

    Raises:
        ValueError: for lengths below 1 or a malformed schedule.
    """
    if isinstance(rollout_length, (int, np.integer)):
        k = int(rollout_length)
        sched = [0, 1, k, k]
    else:
        sched = [int(v) for v in rollout_length]
        if len(sched) != 4:
            raise ValueError(f"rollout_length must be an int or [start_step, end_step, k_start, k_end], "
                             f"got {rollout_length!r}")
    if min(sched[2:]) < 1 or sched[1] <= sched[0]:
        raise ValueError(f"rollout lengths must be >= 1 and end_step > start_step, got {rollout_length!r}")
    return sched


# --------------------------------------------------------------------------------------------
# the model and its buffers
# --------------------------------------------------------------------------------------------


class ModelReplayBuffer(ReplayBuffer):
    """SB3's ``ReplayBuffer`` (one env) with a batched :meth:`extend` for model rollouts."""

    def extend(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
               done: np.ndarray) -> None:
        """Appends ``N`` transitions at once, overwriting the oldest when full.

        Args:
            obs: ``(N, d)``.
            next_obs: ``(N, d)``.
            action: ``(N, m)`` in SB3's ``[-1, 1]`` scaling.
            reward: ``(N,)``.
            done: ``(N,)`` terminations (model transitions are never time-limit truncations).
        """
        n = len(obs)
        if n == 0:
            return
        if n > self.buffer_size:  # only the newest fit
            keep = slice(n - self.buffer_size, n)
            obs, next_obs, action = obs[keep], next_obs[keep], action[keep]
            reward, done, n = reward[keep], done[keep], self.buffer_size
        idx = (self.pos + np.arange(n)) % self.buffer_size
        self.observations[idx, 0] = obs.reshape(n, *self.obs_shape)
        self.next_observations[idx, 0] = next_obs.reshape(n, *self.obs_shape)
        self.actions[idx, 0] = action.reshape(n, self.action_dim)
        self.rewards[idx, 0] = reward
        self.dones[idx, 0] = done
        self.timeouts[idx, 0] = 0.0
        if self.pos + n >= self.buffer_size:
            self.full = True
        self.pos = int((self.pos + n) % self.buffer_size)


class MixedReplayBuffer:
    """What SAC's ``train`` samples from in MBPO: a ``real_ratio`` share of real transitions.

    Args:
        real: the replay buffer of env transitions.
        model: the buffer of model transitions.
        real_ratio: fraction of each batch drawn from ``real`` (rounded to whole transitions);
            while ``model`` is empty, all of it.
    """

    def __init__(self, real: ReplayBuffer, model: ReplayBuffer, real_ratio: float) -> None:
        self.real, self.model, self.real_ratio = real, model, float(real_ratio)

    def n_real(self, batch_size: int) -> int:
        """How many of ``batch_size`` samples come from the real buffer."""
        if self.model.size() == 0:
            return batch_size
        return min(batch_size, int(round(self.real_ratio * batch_size)))

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """``batch_size`` transitions: ``n_real`` real ones first, then model ones.

        Returns:
            SB3's ``ReplayBufferSamples`` with ``(batch_size, ...)`` tensors (no n-step discounts).
        """
        n_real = self.n_real(batch_size)
        parts = []
        if n_real > 0:
            parts.append(self.real.sample(n_real, env=env))
        if batch_size - n_real > 0:
            parts.append(self.model.sample(batch_size - n_real, env=env))
        if len(parts) == 1:
            return parts[0]
        a, b = parts
        return ReplayBufferSamples(
            observations=torch.cat((a.observations, b.observations)),
            actions=torch.cat((a.actions, b.actions)),
            next_observations=torch.cat((a.next_observations, b.next_observations)),
            dones=torch.cat((a.dones, b.dones)),
            rewards=torch.cat((a.rewards, b.rewards)),
        )


# --------------------------------------------------------------------------------------------
# the algorithm
# --------------------------------------------------------------------------------------------


def _ensemble_of(model: GaussianEnsemble | StructuredModel) -> GaussianEnsemble:
    """The ensemble itself, or the learned part of a structured model."""
    return model.ensemble if isinstance(model, StructuredModel) else model


class MBPO(SafeLoad, ThreadScope, SAC):
    """MBPO: SAC trained on real and short model-branched transitions (``--algo mbpo``).

    Args:
        env: env id, env or VecEnv (flat Box observations, Box actions).
        rollout_length: ``k``, model steps per branched rollout; or MBPO's schedule
            ``[start_step, end_step, k_start, k_end]`` (linear in env steps, clamped outside).
        rollouts_per_step: branched rollouts per env step (MBPO's 100,000 per 250 steps = 400).
        real_ratio: fraction of every SAC batch drawn from the real replay buffer.
        model_train_freq: refit the ensemble every this many env steps (summed over envs).
        model_retain_steps: the model buffer keeps the rollouts of this many env steps
            (capacity ``rollouts_per_step * max k * model_retain_steps``).
        ensemble: :class:`~mbrl_agents.models.ensemble.EnsembleConfig` or overrides of
            :data:`~mbrl_agents.agents.forward_models.DEFAULT_ENSEMBLE` (5 members, 3 x 128 SiLU).
        structure: known physics for part of the state (a registered
            :mod:`~mbrl_agents.models.structured` structure, e.g. ``"ball_paddle"``), or None.
        reward: :class:`~mbrl_agents.models.reward.RewardConfig` overrides, for envs without a
            known reward.
        learning_starts: uniform-random env steps before the first model fit and SAC update.
        gradient_steps: SAC updates per ``train_freq`` (MBPO's updates-to-data ratio, 20).
        batch_size: SAC minibatch size (real and model transitions together).
        buffer_size: capacity of the real replay buffer.
        learning_rate: SAC's Adam step size, a float or a schedule (saved as its two end values
            and restored as a linear schedule).
        gamma: discount factor.
        tau: soft update coefficient of the target critics.
        ent_coef: SAC's entropy coefficient (``"auto"``: learned, ``"auto_0.1"``: from 0.1).
        target_entropy: target of the learned entropy coefficient (``"auto"``: ``-m``).
        train_freq: SB3's ``train_freq``: an int (env steps) or ``(n, "step" | "episode")``.
        policy_kwargs: the SAC policy's settings (plain data; ``activation_fn`` and
            ``optimizer_class`` may be classes of ``torch.nn`` / ``torch.optim``). Without
            ``optimizer_kwargs`` and with the default Adam, the actor's and critic's Adam is the
            fused one on a CPU or CUDA device (``optimizer_kwargs={"fused": True}``, same
            arithmetic, 12 % faster updates); pass ``optimizer_kwargs={}`` for the plain one.
        tensorboard_log, verbose, device, seed: as in SB3.
        policy: the SAC policy (``"MlpPolicy"`` or a ``SACPolicy`` subclass).
        threads: torch threads inside ``learn`` / ``predict`` (``"auto"``: 1 on the CPU; None:
            leave torch's setting), restored afterwards
            (:func:`~mbrl_agents.threads.resolve_threads`).
        reward_fn, termination_fn: exact functions to branch with instead of the env's or learned
            ones (as :class:`~mbrl_agents.agents.base.ModelBasedAlgorithm`; not saved).
        sac_kwargs: further keyword arguments of :class:`~stable_baselines3.SAC`
            (``target_update_interval``, ``use_sde``, ``replay_buffer_kwargs`` ...); ``n_steps``
            must stay 1 and ``optimize_memory_usage`` False (the ensemble fits on the buffer).

    Beyond SB3's keys it logs ``model/train_loss``, ``model/holdout_nll``, ``model/holdout_mse``,
    ``model/holdout_rmse_delta_frac``, ``model/epochs``, ``model/fit_time_s``,
    ``model/n_transitions`` (and ``model/reward_*`` / ``model/termination_*`` for learned ones) at
    each fit, and ``rollout/model_buffer_size``, ``rollout/model_rollout_length``,
    ``rollout/model_reward_mean``, ``rollout/model_nonfinite``, ``train/real_fraction`` per update.

    Raises:
        ValueError: for settings out of range, or observation spaces that are not flat Boxes.
    """

    #: wall seconds that ``learn`` spent in model fits (summed over the run; saved with the agent)
    fit_time_s: float = 0.0

    def __init__(self, env: GymEnv | str | None, rollout_length: int | list[int] | tuple[int, ...] = 1,
                 rollouts_per_step: int = 400, real_ratio: float = 0.05, model_train_freq: int = 250,
                 model_retain_steps: int = 1000, ensemble: EnsembleConfig | dict[str, Any] | None = None,
                 structure: str | None = None, reward: dict[str, Any] | None = None,
                 learning_starts: int = 1000, gradient_steps: int = 20,
                 batch_size: int = 256, buffer_size: int = 1_000_000, learning_rate: float | Any = 3e-4,
                 gamma: float = 0.99, tau: float = 0.005, ent_coef: str | float = "auto",
                 target_entropy: str | float = "auto", train_freq: int | tuple[int, str] = 1,
                 policy_kwargs: dict[str, Any] | None = None, tensorboard_log: str | None = None,
                 verbose: int = 0, device: torch.device | str = "auto", seed: int | None = None,
                 policy: str | type[SACPolicy] = "MlpPolicy", threads: int | str | None = "auto",
                 reward_fn: TransitionRewardFn | None = None, termination_fn: TerminationFn | None = None,
                 _init_setup_model: bool = True, **sac_kwargs: Any) -> None:
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        if int(sac_kwargs.get("n_steps", 1)) != 1:
            raise ValueError("MBPO needs n_steps=1 (model transitions are single steps)")
        if sac_kwargs.get("optimize_memory_usage", False):
            raise ValueError("MBPO needs optimize_memory_usage=False (the ensemble fits on the replay "
                             "buffer)")
        rb_class = sac_kwargs.get("replay_buffer_class")
        if rb_class is not None and rb_class is not ReplayBuffer:
            raise ValueError(f"MBPO fits on SB3's ReplayBuffer; replay_buffer_class {rb_class} is not "
                             "supported")
        if rollouts_per_step < 1 or model_train_freq < 1 or model_retain_steps < 1:
            raise ValueError(f"rollouts_per_step, model_train_freq and model_retain_steps must be >= 1, got "
                             f"{rollouts_per_step}, {model_train_freq}, {model_retain_steps}")
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        ensemble = ensemble_overrides(ensemble)
        if isinstance(train_freq, (list, tuple)):
            train_freq = (int(train_freq[0]), str(train_freq[1]))
        if isinstance(learning_rate, str):  # YAML reads "1e-3" as a string
            learning_rate = float(learning_rate)
        super().__init__(
            policy, env,  # type: ignore[arg-type]
            learning_rate=learning_rate, buffer_size=buffer_size, learning_starts=learning_starts,
            batch_size=batch_size, tau=tau, gamma=gamma, train_freq=train_freq, gradient_steps=gradient_steps,
            ent_coef=ent_coef, target_entropy=target_entropy,
            policy_kwargs=_fused_adam(policy_kwargs, device), tensorboard_log=tensorboard_log,
            verbose=verbose, device=device, seed=seed,
            _init_setup_model=False, **sac_kwargs)
        # every setting as plain data: SB3 saves these attributes as JSON
        self.rollout_length = _rollout_schedule(rollout_length)
        self.rollouts_per_step = int(rollouts_per_step)
        self.real_ratio = float(real_ratio)
        self.model_train_freq = int(model_train_freq)
        self.model_retain_steps = int(model_retain_steps)
        self.ensemble = plain(dict(ensemble or {}))
        self.structure = structure or None
        self.reward = plain(dict(reward or {}))
        ensemble_config(self.ensemble, 0, torch.device("cpu"))  # fail early on unknown keys
        self.threads = threads
        resolve_threads(threads, self.device)
        self.learning_rate_spec = _learning_rate_spec(learning_rate)
        self.train_freq_spec = [int(train_freq), "step"] if isinstance(train_freq, int) \
            else [int(train_freq[0]), str(train_freq[1])]
        self.policy_kwargs_spec = _policy_kwargs_spec(self.policy_kwargs)
        self.agent_class = "MBPO"
        self.env_id, self.env_kwargs = env_identity(self.env)
        self.spaces_spec: dict[str, Any] | None = None
        self.model_fit_step: int | None = None  # num_timesteps at the last model fit
        self.rollout_step: int | None = None  # num_timesteps at the last branching
        self.model_nonfinite = 0  # branched transitions dropped for non-finite predictions, in total
        if self.env is not None:
            if not isinstance(self.observation_space, spaces.Box) or len(self.observation_space.shape) != 1:
                raise ValueError(f"MBPO needs a flat Box observation space, got {self.observation_space}")
            self.spaces_spec = spaces_spec(self.observation_space, self.action_space)
        self.world_model: WorldModel
        self.model_buffer: ModelReplayBuffer
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup

    def _setup_model(self) -> None:
        # after a safe load, the items SB3 had cloudpickled are None: rebuild them from plain data
        if self.learning_rate is None:
            self.learning_rate = _learning_rate_from_spec(self.learning_rate_spec)
        if not isinstance(self.train_freq, TrainFreq):
            self.train_freq = tuple(self.train_freq_spec)  # type: ignore[assignment]
        self.policy_kwargs = _policy_kwargs_from_spec(self.policy_kwargs_spec or {})
        super()._setup_model()
        assert isinstance(self.observation_space, spaces.Box) and isinstance(self.action_space, spaces.Box)
        obs_dim = int(np.prod(self.observation_space.shape))
        act_dim = int(np.prod(self.action_space.shape))
        seed = int(self.seed or 0)
        config = ensemble_config(self.ensemble, seed, self.device)
        ensemble = ensemble_model(obs_dim, act_dim, config, getattr(self, "structure", None))
        env_kwargs = getattr(self, "env_kwargs", {})  # absent in files saved before it was kept
        self.world_model = make_world_model(ensemble, obs_dim, act_dim, self.env_id, env_kwargs, self.reward,
                                            seed, _ensemble_of(ensemble).device,
                                            reward_fn=getattr(self, "reward_fn", None),
                                            termination_fn=getattr(self, "termination_fn", None))
        capacity = self.rollouts_per_step * max(self.rollout_length[2:]) * self.model_retain_steps
        self.model_buffer = ModelReplayBuffer(capacity, self.observation_space, self.action_space,
                                              device=self.device, n_envs=1)
        self._u_low = torch.as_tensor(self.action_space.low.reshape(-1), dtype=torch.float64)
        self._u_high = torch.as_tensor(self.action_space.high.reshape(-1), dtype=torch.float64)
        box = self.observation_space
        self._obs_low = torch.as_tensor(np.where(np.isfinite(box.low), box.low, -np.inf).reshape(-1),
                                        dtype=torch.float64)
        self._obs_high = torch.as_tensor(np.where(np.isfinite(box.high), box.high, np.inf).reshape(-1),
                                         dtype=torch.float64)

    # ------------------------------------------------------------------ the loop

    def learn(self: SelfMBPO, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 4,
              tb_log_name: str = "MBPO", reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SelfMBPO:
        """SB3's ``learn`` (TensorBoard runs named ``MBPO`` by default)."""
        return super().learn(total_timesteps=total_timesteps, callback=callback, log_interval=log_interval,
                             tb_log_name=tb_log_name, reset_num_timesteps=reset_num_timesteps,
                             progress_bar=progress_bar)

    def current_rollout_length(self) -> int:
        """``k`` at the current env step (the schedule's value, rounded)."""
        start, end, k0, k1 = self.rollout_length
        frac = min(max((self.num_timesteps - start) / (end - start), 0.0), 1.0)
        return int(round(k0 + frac * (k1 - k0)))

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Refits the model when due, branches rollouts, then runs SAC's updates on mixed batches.

        Raises:
            PlanningError: if the model fit diverges or every branched prediction is non-finite.
        """
        assert self.replay_buffer is not None
        last = self.model_fit_step
        if last is None or not 0 <= self.num_timesteps - last < self.model_train_freq:
            self._fit_and_log()
        if not self.world_model.fitted:  # too little data for a fit yet: SAC on real data
            super().train(gradient_steps, batch_size)
            return
        last = self.rollout_step
        steps = 1 if last is None or self.num_timesteps <= last else self.num_timesteps - last
        self.branch(self.rollouts_per_step * steps)
        self.rollout_step = self.num_timesteps
        real = self.replay_buffer
        mixed = MixedReplayBuffer(real, self.model_buffer, self.real_ratio)
        self.replay_buffer = mixed  # type: ignore[assignment]
        try:
            super().train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = real
        self.logger.record("train/real_fraction", mixed.n_real(batch_size) / batch_size)

    def _fit_and_log(self) -> None:
        assert self.replay_buffer is not None and isinstance(self.action_space, spaces.Box)
        data = buffer_transitions(self.replay_buffer, self.action_space)
        # a fit the data do not allow yet is retried after model_train_freq more steps
        self.model_fit_step = self.num_timesteps
        fit_and_log(self.world_model.fit, data, self.logger, "MBPO", self.num_timesteps, self)

    def fit_model(self) -> dict[str, float]:
        """Fits the model on every real transition now (e.g. after ``load_replay_buffer``).

        Returns:
            The fit's metrics (see :meth:`WorldModel.fit`).

        Raises:
            DataError: for too few transitions.
        """
        assert self.replay_buffer is not None and isinstance(self.action_space, spaces.Box)
        metrics = self.world_model.fit(buffer_transitions(self.replay_buffer, self.action_space))
        self.model_fit_step = self.num_timesteps
        return metrics

    @torch.no_grad()
    def branch(self, n: int) -> int:
        """Branches ``n`` model rollouts from real states into the model buffer.

        Starts are drawn uniformly from the replay buffer, actions from the current stochastic
        policy; a rollout ends after ``k`` steps or at a (predicted) termination. Transitions
        with non-finite predictions are dropped (counted in ``rollout/model_nonfinite``), and
        predicted observations are clipped to the observation space's finite bounds.

        Args:
            n: number of rollouts N.

        Returns:
            The number of transitions stored.

        Raises:
            RuntimeError: before the model's first fit.
            PlanningError: if every prediction of a step is non-finite (a diverged model).
        """
        if not self.world_model.fitted:
            raise RuntimeError("MBPO.branch needs a fitted model: call fit_model() or learn() first")
        assert self.replay_buffer is not None
        k = self.current_rollout_length()
        obs = self.replay_buffer.sample(n).observations.to(torch.float64).reshape(n, -1)
        stored, rewards, dropped = 0, [], 0
        dev = obs.device
        low, high = self._u_low.to(dev), self._u_high.to(dev)
        obs_low, obs_high = self._obs_low.to(dev), self._obs_high.to(dev)
        for _ in range(k):
            if obs.shape[0] == 0:
                break
            scaled = self.actor(self._actor_input(obs), deterministic=False).to(torch.float64)
            act = low + 0.5 * (scaled + 1.0) * (high - low)
            nxt, rew, done = self.world_model.step(obs, act, (obs_low, obs_high))
            finite = torch.isfinite(nxt).all(-1) & torch.isfinite(rew)
            n_bad = int((~finite).sum())
            if n_bad == obs.shape[0]:
                raise PlanningError(f"MBPO: all {n_bad} model predictions are non-finite (has the ensemble "
                                    "diverged? check model/holdout_nll in TensorBoard)")
            dropped += n_bad
            o, a, nx, r, d = obs[finite], scaled[finite], nxt[finite], rew[finite], done[finite]
            self.model_buffer.extend(o.cpu().numpy(), nx.cpu().numpy(), a.cpu().numpy(), r.cpu().numpy(),
                                     d.cpu().numpy().astype(np.float32))
            stored += int(o.shape[0])
            rewards.append(r)
            obs = nx[~d]
        self.model_nonfinite += dropped
        if stored:
            self.logger.record("rollout/model_reward_mean", float(torch.cat(rewards).mean()))
        self.logger.record("rollout/model_buffer_size", self.model_buffer.size())
        self.logger.record("rollout/model_rollout_length", k)
        self.logger.record("rollout/model_nonfinite", self.model_nonfinite)
        return stored

    def _actor_input(self, obs: Tensor) -> Tensor:
        """Observations as the actor sees them (normalised when training under VecNormalize)."""
        if self._vec_normalize_env is None:
            return obs.to(torch.float32)
        norm = self._vec_normalize_env.normalize_obs(obs.cpu().numpy())
        return torch.as_tensor(norm, dtype=torch.float32, device=obs.device)

    # ------------------------------------------------------------------ persistence

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """SAC's ``predict``, refusing non-finite observations (they would give NaN actions).

        Raises:
            ValueError: for an observation with NaN/inf entries (or of the wrong shape, from SB3).
        """
        finite = isinstance(observation, dict) or np.all(np.isfinite(np.asarray(observation, dtype=float)))
        if not finite:
            raise ValueError("predict got a non-finite observation")
        return super().predict(observation, state, episode_start, deterministic)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "model_buffer", "_u_low", "_u_high", "_obs_low",
                "_obs_high", "reward_fn", "termination_fn"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "world_model"], variables

    @classmethod
    def _safe_policy_class(cls) -> type[BasePolicy]:
        return SACPolicy

    @classmethod
    def _safe_objects(cls, safe: dict[str, Any]) -> dict[str, Any]:
        """SB3 reads ``policy_kwargs`` before ``_setup_model`` rebuilds it from its plain copy.

        The learning-rate schedule, ``train_freq`` and ``policy_kwargs`` are rebuilt there; the
        policy class is SAC's ``MlpPolicy`` (pass ``custom_objects={"policy_class": ...}`` for a
        subclass).
        """
        if "policy_kwargs" in safe:
            safe["policy_kwargs"] = {}
        return safe


__all__ = ["MBPO", "MixedReplayBuffer", "ModelReplayBuffer"]
