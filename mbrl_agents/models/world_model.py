"""The world model every agent plans or branches on: forward model, reward, termination.

Notation: ``x (..., d)`` observations, ``u (..., m)`` actions, rewards ``(...)``, terminations bool
``(...)``; planning states ``(..., d + 1)`` carry an *alive* flag last when the env can terminate.

A :class:`WorldModel` joins

- a forward model (anything that follows :class:`~mbrl_agents.models.base.ForwardModel`: the
  probabilistic ensemble, a GP, the linear model, or an env's exact dynamics as
  :class:`ExactDynamics`);
- the reward: the env's exact torch function where it exports one, else a
  :class:`~mbrl_agents.models.reward.LearnedReward` fitted with the forward model;
- the termination: the env's exact function, a
  :class:`~mbrl_agents.models.termination.LearnedTermination` once terminal transitions have been
  seen, or none;
- how all of these are fitted on :class:`~mbrl_agents.models.data.Transitions`, the metrics of a
  fit (``model/...`` in TensorBoard), and how they are saved: ``get_extra_state`` holds tensors and
  plain data only, so SB3 saves it with the policy and ``torch.load(weights_only=True)`` reads it.

Reward becomes cost in exactly one place, :meth:`WorldModel.cost`. After a (predicted) termination
a plan's rollout earns nothing: the alive flag multiplies the reward.

The world model is an ``nn.Module`` without parameters only so that it travels inside an SB3
policy's ``state_dict``; it holds no trainable weights of its own.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from mbrl_agents.models.base import ForwardModel
from mbrl_agents.models.data import Transitions
from mbrl_agents.models.reward import LearnedReward, RewardConfig, RewardFn
from mbrl_agents.models.termination import LearnedTermination, TerminationFn
from mbrl_agents.types import Dynamics

#: ``step(x (..., d), u (..., m)) -> x' (..., d)``: one model step of a plan's rollout.
Step = Callable[[Tensor, Tensor], Tensor]


class ExactDynamics:
    """A known deterministic ``x' = f(x, u)`` under the :class:`ForwardModel` protocol.

    What the oracles plan on: an env's exact model. Nothing to fit, zero predictive variance.

    Args:
        dynamics: ``f(x (..., n), u (..., m)) -> x' (..., n)``, batched and differentiable.
    """

    fitted = True

    def __init__(self, dynamics: Dynamics) -> None:
        self.dynamics = dynamics

    def fit(self, data: Transitions) -> dict[str, float]:
        """Nothing to fit; returns no metrics."""
        return {}

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``f(x, u)`` and a zero variance, both ``(..., n)``."""
        nxt = self.dynamics(x, u)
        return nxt, torch.zeros_like(nxt)

    def predict_mean(self, x: Tensor, u: Tensor) -> Tensor:
        """``f(x, u)`` ``(..., n)``."""
        return self.dynamics(x, u)

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``f(x, u)`` ``(..., n)``: a deterministic model's only draw."""
        return self.dynamics(x, u)

    def state_dict(self) -> dict[str, Any]:
        """Nothing: the function is rebuilt from the env."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore."""


def summarize_fit(metrics: dict[str, Any]) -> dict[str, float]:
    """A fit's metrics for the ``model/`` section: per-dim entries ``name_<i>`` become their mean ``name``.

    Args:
        metrics: what a model's ``fit`` returned (numbers).

    Returns:
        Floats; e.g. ``holdout_rmse_delta_frac_0`` and ``_1`` become one ``holdout_rmse_delta_frac``.
    """
    out: dict[str, float] = {}
    per_dim: dict[str, list[float]] = {}
    for key, value in metrics.items():
        stem, _, index = key.rpartition("_")
        if stem and index.isdigit():
            per_dim.setdefault(stem, []).append(float(value))
        else:
            out[key] = float(value)
    for stem, values in per_dim.items():
        out[stem] = sum(values) / len(values)
    return out


class WorldModel(nn.Module):
    """Forward model + reward + termination, fitted together, planned on by every agent.

    Args:
        model: the forward model in observation space.
        obs_dim: d.
        act_dim: m.
        reward: the env's exact ``r(x (..., d), u (..., m)) -> (...)``, or None to learn one.
        termination: the env's exact ``terminated(x' (..., d)) -> bool (...)``, or None (then one is
            learned as soon as the data hold a terminal transition).
        reward_config: settings of the learned reward (only used when ``reward`` is None).
        seed: seeds the learned reward and termination and the sampling generator.
        learn_termination: whether to learn a termination when none is known.
        device: device of the sampling generator (the forward model's).
    """

    def __init__(self, model: ForwardModel, obs_dim: int, act_dim: int, *, reward: RewardFn | None = None,
                 termination: TerminationFn | None = None, reward_config: RewardConfig | None = None,
                 seed: int = 0, learn_termination: bool = True, device: str | torch.device = "cpu") -> None:
        super().__init__()
        self.model = model
        self.obs_dim, self.act_dim, self.seed = int(obs_dim), int(act_dim), int(seed)
        self.known_reward, self.known_termination = reward, termination
        self.learned_reward: LearnedReward | None = None
        if reward is None:
            config = reward_config if reward_config is not None else RewardConfig(seed=self.seed)
            self.learned_reward = LearnedReward(self.obs_dim, self.act_dim, config)
        self.learn_termination = bool(learn_termination)
        self.learned_termination: LearnedTermination | None = None
        self.fitted = isinstance(model, ExactDynamics) and reward is not None
        self.generator = torch.Generator(device=torch.device(device)).manual_seed(self.seed)

    @classmethod
    def exact(cls, dynamics: Dynamics, reward: RewardFn, state_dim: int, act_dim: int,
              termination: TerminationFn | None = None) -> WorldModel:
        """A world model of an env's exact functions (states in the env's own coordinates).

        Args:
            dynamics: ``f(x (..., n), u (..., m)) -> x' (..., n)``.
            reward: ``r(x (..., n), u (..., m)) -> (...)``.
            state_dim: n.
            act_dim: m.
            termination: ``terminated(x' (..., n))`` or None.
        """
        return cls(ExactDynamics(dynamics), state_dim, act_dim, reward=reward, termination=termination,
                   learn_termination=False)

    # ------------------------------------------------------------------ fitting

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits the forward model, and the learned reward / termination where the env has none.

        Returns:
            :func:`summarize_fit` of the forward model's metrics, plus ``reward_*`` and
            ``termination_*`` of the learned ones.

        Raises:
            DataError: for too few or non-finite transitions.
        """
        metrics = summarize_fit(self.model.fit(data))
        if self.learned_reward is not None:
            for key, value in self.learned_reward.fit(data).items():
                metrics[key if key.startswith("reward_") else f"reward_{key}"] = float(value)
        if self.learn_termination and self.known_termination is None and bool(data.terminated.any()):
            if self.learned_termination is None:
                self.learned_termination = LearnedTermination(self.obs_dim, seed=self.seed)
            metrics.update(self.learned_termination.fit(data))
        self.fitted = True
        return metrics

    # ------------------------------------------------------------------ reward, termination, cost

    def reward(self, x: Tensor, u: Tensor) -> Tensor:
        """Reward ``(...)`` of ``x (..., d)``, ``u (..., m)``: the env's, or the learned one."""
        if self.known_reward is not None:
            return self.known_reward(x, u)
        assert self.learned_reward is not None
        return self.learned_reward(x, u)

    def terminated(self, x: Tensor) -> Tensor | None:
        """Bool ``(...)``: ``x (..., d)`` is terminal; None if the env is not known to terminate."""
        if self.known_termination is not None:
            return self.known_termination(x)
        if self.learned_termination is not None and self.learned_termination.fitted:
            return self.learned_termination(x)
        return None

    @property
    def has_termination(self) -> bool:
        """Whether plans carry an alive flag (the env can terminate)."""
        return self.known_termination is not None or (
            self.learned_termination is not None and self.learned_termination.fitted)

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """The planning cost of a step: minus the reward, zero after a (predicted) termination.

        Args:
            x: ``(..., d)`` states, or ``(..., d + 1)`` with the alive flag last when
                :attr:`has_termination`.
            u: ``(..., m)`` actions.
        """
        if self.has_termination:
            return -self.reward(x[..., :-1], u) * x[..., -1]
        return -self.reward(x, u)

    def with_termination(self, step: Step) -> Step:
        """``step`` on states, extended by the alive flag when the env can terminate."""
        if not self.has_termination:
            return step

        def augmented(x: Tensor, u: Tensor) -> Tensor:
            nxt = step(x[..., :-1], u)
            done = self.terminated(nxt)
            assert done is not None
            alive = x[..., -1:] * (~done).to(x.dtype)[..., None]
            return torch.cat((nxt, alive), dim=-1)

        return augmented

    def planning_state(self, x: Tensor) -> Tensor:
        """``x (B, d)`` with the alive flag (1) appended when the env can terminate."""
        if self.has_termination:
            return torch.cat((x, torch.ones_like(x[..., :1])), dim=-1)
        return x

    # ------------------------------------------------------------------ sampled transitions

    @torch.no_grad()
    def step(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One sampled model step of a batch (the forward model's ``sample``: TS-1 for the ensemble).

        Args:
            x: ``(N, d)`` observations.
            u: ``(N, m)`` actions in env units.

        Returns:
            ``next (N, d)``, ``reward (N,)`` (of ``x`` and ``u``, as the env rewards a step) and
            bool ``terminated (N,)`` (of ``next``; all False if the env is not known to terminate).
        """
        nxt = self.model.sample(x, u, self.generator)
        rew = self.reward(x, u)
        done = self.terminated(nxt)
        if done is None:
            done = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        return nxt, rew.to(x.dtype), done.to(torch.bool)

    # ------------------------------------------------------------------ persistence

    def get_extra_state(self) -> dict[str, Any]:
        """Forward model, learned reward / termination, fitted flag, generator (tensors, plain data)."""
        fitted = self.fitted
        return {
            "fitted": fitted,
            "model": self.model.state_dict() if fitted else None,
            "learned_reward": None if self.learned_reward is None or not fitted
            else self.learned_reward.state_dict(),
            "learned_termination": None if self.learned_termination is None
            else self.learned_termination.state_dict(),
            "generator": self.generator.get_state(),
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state`."""
        self.fitted = bool(state["fitted"])
        if state["model"] is not None:
            self.model.load_state_dict(state["model"])
        if state["learned_reward"] is not None and self.learned_reward is not None:
            self.learned_reward.load_state_dict(state["learned_reward"])
        if state["learned_termination"] is not None:
            self.learned_termination = LearnedTermination(self.obs_dim, seed=self.seed)
            self.learned_termination.load_state_dict(state["learned_termination"])
        self.generator.set_state(state["generator"].cpu())


__all__ = ["ExactDynamics", "Step", "WorldModel", "summarize_fit"]
