"""Agents that plan on an env's exact model, and the uniform-random baseline.

They learn nothing: they exist to measure the two ends of the **normalised score** that every
data-efficiency figure uses, ``score = (R - R_random) / (R_oracle - R_random)``. Both speak
enough of SB3's interface for ``evaluate_policy``, ``EvalCallback`` and ``scripts/train.py``:
``predict(obs, state, episode_start, deterministic) -> (action, state)``, ``get_env``,
``num_timesteps``, ``save``/``load``; ``learn`` accepts only ``total_timesteps=0``.

The oracle is a planner on the env's *exact* world model: :func:`envs.gym_models.env_model` (our
``mbrl/`` envs and Gymnasium's ``Pendulum-v1``) gives the dynamics and reward, which become a
:meth:`WorldModel.exact <mbrl_agents.models.world_model.WorldModel.exact>` (whose ``cost`` is where
reward becomes cost, as for every agent); each observation's state is recovered, and one batched
receding-horizon iLQR or CEM (:class:`~mbrl_agents.control.mpc.MPC`) plans for all the VecEnv's
envs at once.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from envs.gym_models import env_model
from mbrl_agents.control import CEMConfig, ILQRConfig, cem, ilqr
from mbrl_agents.control.mpc import MPC, MPCConfig
from mbrl_agents.models.world_model import WorldModel
from mbrl_agents.types import PlanResult


def _as_vec_env(env: str | gym.Env | VecEnv) -> VecEnv:
    if isinstance(env, VecEnv):
        return env
    if isinstance(env, str):
        return DummyVecEnv([lambda: gym.make(env)])
    return DummyVecEnv([lambda: env])


def _first_env(venv: VecEnv) -> gym.Env:
    if isinstance(venv, DummyVecEnv):
        return venv.envs[0]
    raise ValueError("planning agents need a DummyVecEnv (they read the model of the env in-process)")


class _NonLearningAgent:
    """The part of SB3's algorithm interface that an agent without training needs."""

    #: train.py refuses ``--total-timesteps > 0`` for agents that do not learn.
    learns = False

    def __init__(self, env: str | gym.Env | VecEnv, seed: int | None = 0, verbose: int = 0,
                 device: str = "auto", tensorboard_log: str | None = None) -> None:
        self.env = _as_vec_env(env)
        self.seed = seed
        self.verbose = verbose
        self.device = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                                   ("cpu" if device == "auto" else device))
        self.tensorboard_log = tensorboard_log
        self.num_timesteps = 0
        self.action_space = self.env.action_space
        self.observation_space = self.env.observation_space
        self._rng = np.random.default_rng(seed)

    def get_env(self) -> VecEnv:
        """The env the agent was built with (a VecEnv, as in SB3)."""
        return self.env

    def learn(self, total_timesteps: int, **_: Any) -> _NonLearningAgent:
        """Nothing to learn: only ``total_timesteps=0`` is accepted (evaluation-only runs)."""
        if total_timesteps != 0:
            raise ValueError(f"{type(self).__name__} does not learn; use total_timesteps=0")
        return self

    def _hyperparams(self) -> dict[str, Any]:
        return {}

    def save(self, path: str | Path) -> None:
        """Writes the agent's settings as JSON (there are no weights)."""
        path = Path(path).with_suffix(".json")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"class": type(self).__name__, "seed": self.seed,
                                    "hyperparams": self._hyperparams()}, indent=2))

    @classmethod
    def load(cls, path: str | Path, env: str | gym.Env | VecEnv) -> _NonLearningAgent:
        """Rebuilds an agent from :meth:`save`'s JSON (data only, no code is executed)."""
        data = json.loads(Path(path).with_suffix(".json").read_text())
        if data.get("class") != cls.__name__:
            raise ValueError(f"{path} holds a {data.get('class')}, not a {cls.__name__}")
        return cls(env, seed=data["seed"], **data["hyperparams"])

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Actions for one observation ``(d,)`` or a batch ``(B, d)``, like SB3's ``predict``."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == len(self.observation_space.shape or ())
        batch = obs[None] if single else obs
        starts = np.ones(len(batch), dtype=bool) if episode_start is None else np.asarray(episode_start, bool)
        if not np.all(np.isfinite(batch)):
            raise ValueError("predict got a non-finite observation")
        actions = self._act(batch, starts.reshape(-1))
        return (actions[0] if single else actions), state

    def _act(self, obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Actions ``(B, m)`` for observations ``(B, d)`` and episode starts ``(B,)``."""
        raise NotImplementedError


class RandomAgent(_NonLearningAgent):
    """Uniform random actions over the action box: the zero of the normalised score."""

    def _act(self, obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
        space = self.action_space
        assert isinstance(space, gym.spaces.Box)
        return np.stack([self._rng.uniform(space.low, space.high).astype(space.dtype) for _ in obs])


class ScriptedOracle(_NonLearningAgent):
    """The hand-written juggler of ``mbrl/BallPaddle-v0`` in the env's own action mode
    (``--algo scripted-oracle``): the top of the normalised score on the ball-paddling env, where
    no planner on the exact model juggles (the contacts are MuJoCo's, not a differentiable model).

    It computes the paddle's acceleration from the observation alone
    (:class:`envs.ball_paddle_scripted.ScriptedJuggler`) and turns it into the mode's action with
    :meth:`envs.ball_paddle.BallPaddleEnv.paddle_acceleration_action`.

    Args:
        env: env id, env, or DummyVecEnv of ``mbrl/BallPaddle-v0`` (any action mode and reward).
        seed, verbose, device, tensorboard_log: as in SB3 (the controller is deterministic).

    Raises:
        ValueError: for any other env.
    """

    def __init__(self, env: str | gym.Env | VecEnv, seed: int | None = 0, verbose: int = 0,
                 device: str = "auto", tensorboard_log: str | None = None) -> None:
        super().__init__(env, seed=seed, verbose=verbose, device=device, tensorboard_log=tensorboard_log)
        from envs.ball_paddle_scripted import ScriptedJuggler

        self.juggler = ScriptedJuggler(env=_first_env(self.env))

    def _act(self, obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
        actions, _ = self.juggler.predict(obs)
        return np.asarray(actions, dtype=self.action_space.dtype)


class _OracleMPC(_NonLearningAgent):
    """Receding-horizon planning on the env's exact world model, one batched MPC for all envs."""

    def __init__(self, env: str | gym.Env | VecEnv, horizon: int = 30, replan_every: int = 1,
                 **kwargs: Any) -> None:
        super().__init__(env, **{k: kwargs.pop(k) for k in ("seed", "verbose", "device", "tensorboard_log")
                                 if k in kwargs})
        self.horizon, self.replan_every = int(horizon), int(replan_every)
        self._planner_kwargs = kwargs
        self.model = env_model(_first_env(self.env))
        self.dtype = torch.float64
        m = int(np.prod(self.action_space.shape or (1,)))
        self.world_model = WorldModel.exact(self.model.dynamics, self.model.reward, self.model.state_dim, m)
        self.u_min = torch.as_tensor(self.model.action_low, dtype=self.dtype, device=self.device)
        self.u_max = torch.as_tensor(self.model.action_high, dtype=self.dtype, device=self.device)
        self.mpc = MPC(self._plan, int(self.u_min.numel()), MPCConfig(self.horizon, self.replan_every),
                       self.u_min, self.u_max, self.model.state_diff)

    def _hyperparams(self) -> dict[str, Any]:
        return {"horizon": self.horizon, "replan_every": self.replan_every, **self._planner_kwargs}

    def cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The planning cost: minus the env's reward (the exact world model's cost)."""
        return self.world_model.cost(x, u)

    def _plan(self, x0: torch.Tensor, U0: torch.Tensor) -> PlanResult:
        raise NotImplementedError

    def _act(self, obs: np.ndarray, starts: np.ndarray) -> np.ndarray:
        mask = torch.as_tensor(starts, device=self.device)
        if bool(mask.any()):
            self.mpc.reset(mask)
        x = self.model.state_from_obs(torch.as_tensor(obs, dtype=self.dtype, device=self.device))
        u = self.mpc.act(x)
        if not torch.isfinite(u).all():
            raise RuntimeError(f"{type(self).__name__}: the planner returned a non-finite action")
        return u.detach().cpu().numpy().astype(self.action_space.dtype)  # type: ignore[arg-type]


class ILQROracle(_OracleMPC):
    """iLQR-MPC on the env's exact model (``--algo ilqr-oracle``).

    Args:
        env: env id, env, or DummyVecEnv of an env that exports its model.
        horizon: planning horizon (steps).
        replan_every: re-plan every this many steps, tube feedback in between.
        max_iterations: iLQR iterations per decision (warm-started).
        seed, verbose, device, tensorboard_log: as in SB3 (the planner is deterministic).
    """

    def __init__(self, env: str | gym.Env | VecEnv, horizon: int = 50, replan_every: int = 1,
                 max_iterations: int = 5, seed: int | None = 0, verbose: int = 0, device: str = "auto",
                 tensorboard_log: str | None = None) -> None:
        super().__init__(env, horizon=horizon, replan_every=replan_every, max_iterations=max_iterations,
                         seed=seed, verbose=verbose, device=device, tensorboard_log=tensorboard_log)
        # gains at the returned plan are only used between re-plans: skip them when re-planning always
        self.config = ILQRConfig(u_min=self.u_min, u_max=self.u_max, max_iterations=max_iterations,
                                 final_gains=self.replan_every > 1)

    def _plan(self, x0: torch.Tensor, U0: torch.Tensor) -> PlanResult:
        return ilqr(self.model.dynamics, self.cost, x0, U0, self.config)


class CEMOracle(_OracleMPC):
    """CEM-MPC on the env's exact model (``--algo cem-oracle``).

    Args:
        env: env id, env, or DummyVecEnv of an env that exports its model.
        horizon: planning horizon (steps).
        replan_every: re-plan every this many steps.
        population: samples per iteration.
        num_elites: elites per iteration.
        iterations: CEM iterations per decision (warm-started).
        init_std: initial sampling std as a fraction of the action range's half-width.
        seed, verbose, device, tensorboard_log: as in SB3; ``seed`` seeds the sampler.
    """

    def __init__(self, env: str | gym.Env | VecEnv, horizon: int = 40, replan_every: int = 1,
                 population: int = 500, num_elites: int = 50, iterations: int = 5, init_std: float = 0.7,
                 seed: int | None = 0, verbose: int = 0, device: str = "auto",
                 tensorboard_log: str | None = None) -> None:
        super().__init__(env, horizon=horizon, replan_every=replan_every, population=population,
                         num_elites=num_elites, iterations=iterations, init_std=init_std, seed=seed,
                         verbose=verbose, device=device, tensorboard_log=tensorboard_log)
        half = (self.u_max - self.u_min) / 2
        self.config = CEMConfig(population=population, num_elites=num_elites, iterations=iterations,
                                init_std=(init_std * half).tolist(), u_min=self.u_min.tolist(),
                                u_max=self.u_max.tolist(), seed=seed or 0)
        self.generator = torch.Generator(device=self.device).manual_seed(seed or 0)

    def _plan(self, x0: torch.Tensor, U0: torch.Tensor) -> PlanResult:
        return cem(self.model.dynamics, self.cost, x0, U0, self.config, generator=self.generator)
