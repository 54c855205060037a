"""The world model every agent plans or branches on: forward model, reward, termination.

Notation: ``x (..., d)`` observations, ``u (..., m)`` actions, rewards ``(...)``, terminations bool
``(...)``; planning states ``(..., d [+ 1] [+ 1])`` carry an *alive* flag when the env can terminate
and the reward of the step into them when the reward is a function of the transition.

A :class:`WorldModel` joins

- a forward model (anything that follows :class:`~mbrl_agents.models.base.ForwardModel`: the
  probabilistic ensemble, a GP, the linear model, or an env's exact dynamics as
  :class:`ExactDynamics`);
- the reward: the env's exact torch function where it exports one (of ``(x, u)``, or of the
  transition ``(x, u, x')`` for Gymnasium's MuJoCo tasks), else learned;
- the termination: the env's exact function, else learned (used once terminal transitions have
  been seen); the learned reward and termination are one
  :class:`~mbrl_agents.models.reward.LearnedOutcome`, fitted with the forward model;
- how all of these are fitted on :class:`~mbrl_agents.models.data.Transitions`, the metrics of a
  fit (``model/...`` in TensorBoard), and how they are saved: ``get_extra_state`` holds tensors and
  plain data only, so SB3 saves it with the policy and ``torch.load(weights_only=True)`` reads it.

Reward becomes cost in exactly one place, :meth:`WorldModel.cost`. After a (predicted) termination
a plan's rollout earns nothing: the alive flag multiplies the reward.

The world model is an ``nn.Module`` without parameters only so that it travels inside an SB3
policy's ``state_dict``; it holds no trainable weights of its own.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from mbrl_agents.models.base import ForwardModel
from mbrl_agents.models.data import Transitions
from mbrl_agents.models.reward import LearnedOutcome, RewardConfig, RewardFn, TransitionRewardFn
from mbrl_agents.models.termination import TerminationFn
from mbrl_agents.types import Dynamics, FinalCost

LOG = logging.getLogger(__name__)
#: Planned observations stay within the fitted data's box widened by this share of its width per side.
BOUNDS_MARGIN = 1.0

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

    The reward is one of: the env's ``r(x, u)`` (``reward``), the env's (or a user's) ``r(x, u, x')``
    (``transition_reward``), or learned (neither given). The termination is the env's
    ``terminated(x')`` or learned (when ``learn_termination``); both learned parts are one
    :class:`~mbrl_agents.models.reward.LearnedOutcome`, called once per model step.

    Planning states: ``x (..., d)``, then the alive flag when :attr:`has_termination`, then the
    reward of the step that led to the state when :attr:`reward_needs_next` (0 at the start): a
    plan's step cost is minus that slot, its final cost minus the last one (:meth:`final_cost`), so
    the solvers' ``cost(x, u)`` sums exactly the transitions' rewards.

    Args:
        model: the forward model in observation space.
        obs_dim: d.
        act_dim: m.
        reward: the env's exact ``r(x (..., d), u (..., m)) -> (...)``.
        transition_reward: an exact ``r(x, u, x') -> (...)`` (used instead of ``reward``).
        termination: the env's exact ``terminated(x' (..., d)) -> bool (...)``, or None (then one is
            learned, and used as soon as the data hold a terminal transition).
        reward_config: settings of the learned reward and termination.
        seed: seeds the learned parts and the sampling generator.
        learn_termination: whether to learn a termination when none is known.
        device: device of the learned parts and the sampling generator (the forward model's).

    Raises:
        ValueError: if an exact function returns the wrong shape or dtype for a probe batch.
    """

    def __init__(self, model: ForwardModel, obs_dim: int, act_dim: int, *, reward: RewardFn | None = None,
                 transition_reward: TransitionRewardFn | None = None,
                 termination: TerminationFn | None = None, reward_config: RewardConfig | None = None,
                 seed: int = 0, learn_termination: bool = True, device: str | torch.device = "cpu") -> None:
        super().__init__()
        self.model = model
        self.obs_dim, self.act_dim, self.seed = int(obs_dim), int(act_dim), int(seed)
        self.known_reward = reward if transition_reward is None else None
        self.transition_reward = transition_reward
        self.known_termination = termination
        self.learn_termination = bool(learn_termination) and termination is None
        self._check_functions()
        self.learned: LearnedOutcome | None = None
        if self.known_reward is None and transition_reward is None or self.learn_termination:
            config = reward_config if reward_config is not None else RewardConfig(seed=self.seed)
            self.learned = LearnedOutcome(self.obs_dim, self.act_dim, config, device)
        self.fitted = isinstance(model, ExactDynamics) and self.learned is None
        self._said_alive = False
        self.bounds: tuple[Tensor, Tensor] | None = None  # of the observations fitted on, widened
        self._bounds_cache: dict[tuple[torch.dtype, torch.device], tuple[Tensor, Tensor]] = {}
        self.generator = torch.Generator(device=torch.device(device)).manual_seed(self.seed)

    def _check_functions(self) -> None:
        """Calls the exact functions on a probe batch ``(2, 3, d)``; wrong shapes or dtypes raise."""
        x = torch.full((2, 3, self.obs_dim), 0.1, dtype=torch.float64)
        u = torch.full((2, 3, self.act_dim), 0.1, dtype=torch.float64)
        r2, r3, term = self.known_reward, self.transition_reward, self.known_termination
        outputs: dict[str, Callable[[], Any] | None] = {
            "reward(obs, action)": None if r2 is None else (lambda: r2(x, u)),
            "reward_fn(obs, action, next_obs)": None if r3 is None else (lambda: r3(x, u, 1.01 * x)),
            "termination_fn(next_obs)": None if term is None else (lambda: term(x)),
        }
        for name, call in outputs.items():
            if call is None:
                continue
            out = torch.as_tensor(call())
            want_bool = name.startswith("termination")
            ok_dtype = out.dtype == torch.bool if want_bool else out.dtype.is_floating_point
            if tuple(out.shape) != (2, 3) or not ok_dtype:
                kind = "bool" if want_bool else "floating"
                raise ValueError(f"{name} must return one {kind} value per row: for a batch of shape "
                                 f"(2, 3, {self.obs_dim}) it returned shape {tuple(out.shape)}, "
                                 f"dtype {out.dtype}")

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
            :func:`summarize_fit` of the forward model's metrics, plus the learned part's
            ``reward_*`` and ``termination_*`` metrics.

        Raises:
            DataError: for too few or non-finite transitions.
        """
        metrics = summarize_fit(self.model.fit(data))
        if not isinstance(self.model, ExactDynamics):
            seen = torch.cat((data.obs, data.next_obs)).to(torch.float64)
            low, high = seen.min(0).values, seen.max(0).values
            width = (high - low) * BOUNDS_MARGIN
            self.bounds = (low - width, high + width)
            self._bounds_cache = {}
        if self.learned is not None:
            metrics.update(self.learned.fit(data))
            if self.learn_termination and not self.learned.terminates and not self._said_alive:
                self._said_alive = True
                LOG.info("no terminal transition in %d: plans treat every state as alive until one is "
                         "seen", len(data))
        self.fitted = True
        return metrics

    # ------------------------------------------------------------------ reward, termination, cost

    @property
    def learned_reward(self) -> LearnedOutcome | None:
        """The learned model when it supplies the reward (no exact one is known), else None."""
        if self.known_reward is None and self.transition_reward is None:
            return self.learned
        return None

    @property
    def reward_needs_next(self) -> bool:
        """Whether the reward is a function of the transition ``(x, u, x')`` (not of ``(x, u)`` alone)."""
        return self.known_reward is None

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor | None = None) -> Tensor:
        """Reward ``(...)`` of ``x (..., d)``, ``u (..., m)`` (and ``x' (..., d)``).

        Raises:
            ValueError: if the reward needs ``x_next`` and none is given.
        """
        if self.known_reward is not None:
            return self.known_reward(x, u)
        if x_next is None:
            raise ValueError("this reward is a function of (obs, action, next_obs): pass x_next")
        rew = self.outcome(x, u, x_next)[0]
        assert rew is not None
        return rew

    def outcome(self, x: Tensor, u: Tensor, x_next: Tensor, need_reward: bool = True
                ) -> tuple[Tensor | None, Tensor | None]:
        """Reward ``(...)`` of transitions and the factor ``(...)`` their alive flag keeps, in one pass.

        The factor is ``1 - terminated`` for an exact termination, ``1 - p`` for the learned one,
        None when the env is not known to terminate. The learned model is called once for both.

        Args:
            x, u, x_next: the transitions.
            need_reward: False to skip the reward (it is then None).
        """
        rew: Tensor | None = None
        keep: Tensor | None = None
        learned_reward = need_reward and self.learned_reward is not None
        if self.learned is not None and (learned_reward or self._learned_termination):
            r_learned, p = self.learned(x, u, x_next)
            rew = r_learned if learned_reward else None
            keep = 1.0 - p if self._learned_termination else None
        if need_reward and self.known_reward is not None:
            rew = self.known_reward(x, u)
        elif need_reward and self.transition_reward is not None:
            rew = self.transition_reward(x, u, x_next)
        if self.known_termination is not None:
            keep = (~self.known_termination(x_next)).to(x.dtype)
        return rew, keep

    @property
    def _learned_termination(self) -> bool:
        return self.learn_termination and self.learned is not None and self.learned.terminates

    def terminated(self, x_next: Tensor, x: Tensor | None = None, u: Tensor | None = None) -> Tensor | None:
        """Bool ``(...)``: ``x' (..., d)`` is terminal (the learned one draws from its probability,
        given ``x`` and ``u``); None if the env is not known to terminate."""
        if self.known_termination is not None:
            return self.known_termination(x_next)
        if self._learned_termination and x is not None and u is not None:
            assert self.learned is not None
            p = self.learned.terminal_probability(x, u, x_next)
            draw = torch.rand(p.shape, generator=self.generator, device=self.generator.device, dtype=p.dtype)
            return draw.to(p.device) < p
        return None

    @property
    def has_termination(self) -> bool:
        """Whether plans carry an alive flag (the env can terminate)."""
        return self.known_termination is not None or self._learned_termination

    def cost(self, x: Tensor, u: Tensor) -> Tensor:
        """The planning cost of a step: minus the reward, zero after a (predicted) termination.

        Args:
            x: ``(..., d)`` states, or planning states (:meth:`planning_state`).
            u: ``(..., m)`` actions.
        """
        if self.reward_needs_next:
            return -x[..., -1]
        if self.has_termination:
            return -self.reward(x[..., :-1], u) * x[..., -1]
        return -self.reward(x, u)

    @property
    def final_cost(self) -> FinalCost | None:
        """Minus the reward of a plan's last step (the last state's slot) when :attr:`reward_needs_next`."""
        if not self.reward_needs_next:
            return None
        return lambda x: -x[..., -1]

    def _bounded(self, step: Step) -> Step:
        """``step`` with its next observations clipped into :attr:`bounds` (when fitted on data)."""
        if self.bounds is None:
            return step
        cache, bounds = self._bounds_cache, self.bounds

        def bounded(x: Tensor, u: Tensor) -> Tensor:
            nxt = step(x, u)
            key = (nxt.dtype, nxt.device)
            if key not in cache:
                cache[key] = (bounds[0].to(nxt), bounds[1].to(nxt))
            low, high = cache[key]
            return torch.minimum(torch.maximum(nxt, low), high)

        return bounded

    def planning_step(self, step: Step) -> Step:
        """``step`` on observations, extended to planning states (alive flag, reward slot).

        A learned model's next observations are clipped into the box of the observations it was
        fitted on, widened by :data:`BOUNDS_MARGIN` of its width on each side: a rollout that
        leaves the data (an unobserved joint force, a velocity the model extrapolates) would
        otherwise feed the network inputs many standard deviations out and diverge, and one such
        particle's reward (1e13 on InvertedDoublePendulum) outweighs every other plan's.
        """
        step = self._bounded(step)
        if not self.has_termination and not self.reward_needs_next:
            return step
        d, alive_flag, slot = self.obs_dim, self.has_termination, self.reward_needs_next

        def augmented(xa: Tensor, u: Tensor) -> Tensor:
            x = xa[..., :d]
            nxt = step(x, u)
            rew, keep = self.outcome(x, u, nxt, need_reward=slot)
            parts = [nxt]
            if alive_flag:
                alive = xa[..., d:d + 1]
                assert keep is not None
                parts.append(alive * keep[..., None])
                if rew is not None:
                    rew = rew * alive[..., 0]
            if rew is not None:
                parts.append(rew[..., None])
            return torch.cat(parts, dim=-1)

        return augmented

    def planning_state(self, x: Tensor) -> Tensor:
        """``x (B, d)`` with the alive flag (1) and the reward slot (0) appended where plans carry them."""
        parts = [x]
        if self.has_termination:
            parts.append(torch.ones_like(x[..., :1]))
        if self.reward_needs_next:
            parts.append(torch.zeros_like(x[..., :1]))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else x

    # ------------------------------------------------------------------ sampled transitions

    @torch.no_grad()
    def step(self, x: Tensor, u: Tensor, bounds: tuple[Tensor, Tensor] | None = None
             ) -> tuple[Tensor, Tensor, Tensor]:
        """One sampled model step of a batch (the forward model's ``sample``: TS-1 for the ensemble).

        Args:
            x: ``(N, d)`` observations.
            u: ``(N, m)`` actions in env units.
            bounds: ``(low (d,), high (d,))`` the finite next observations are clipped into
                before they are scored (an observation space's bounds), or None; like a plan's
                (:meth:`planning_step`), they are clipped into :attr:`bounds` first.

        Returns:
            ``next (N, d)``, ``reward (N,)`` (of the transition, as the env rewards a step) and
            bool ``terminated (N,)`` (of ``next``; all False if the env is not known to terminate).
        """
        nxt = self.model.sample(x, u, self.generator)
        for box in (self.bounds, bounds):  # (a non-finite prediction stays non-finite: the caller drops it)
            if box is not None:
                clipped = torch.maximum(torch.minimum(nxt, box[1].to(nxt)), box[0].to(nxt))
                nxt = torch.where(torch.isfinite(nxt), clipped, nxt)
        rew = self.reward(x, u, nxt)
        done = self.terminated(nxt, x, u)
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
            "learned": None if self.learned is None or not fitted else self.learned.state_dict(),
            "bounds": None if self.bounds is None else torch.stack(self.bounds),
            "generator": self.generator.get_state(),
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state`."""
        self.fitted = bool(state["fitted"])
        if state["model"] is not None:
            self.model.load_state_dict(state["model"])
        learned = state.get("learned")  # (absent in files of older versions, whose learned reward and
        if learned is not None and self.learned is not None:  # termination start unfitted here)
            self.learned.load_state_dict(learned)
        bounds = state.get("bounds")
        self.bounds = None if bounds is None else (bounds[0].cpu(), bounds[1].cpu())
        self._bounds_cache = {}
        self.generator.set_state(state["generator"].cpu())


__all__ = ["ExactDynamics", "Step", "WorldModel", "summarize_fit"]
