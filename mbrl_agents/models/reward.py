"""Rewards and terminations: the env's exact functions where known, one learned model otherwise.

Notation: ``x (..., n)`` observations, ``u (..., m)`` actions, ``x' (..., n)`` next observations,
rewards ``(...)``, terminations bool ``(...)``.

Two kinds of exact reward exist:

- ``RewardFn`` ``r(x, u)``: the reward of a state and action (the pendulums, the LQ system,
  ball paddling), from the env's own ``reward_fn()`` or its exported model;
- ``TransitionRewardFn`` ``r(x, u, x')``: the reward of a transition, as Gymnasium's MuJoCo tasks
  score a step (:mod:`envs.gym_tasks`, or a user's ``reward_fn=``).

Where neither is known, :class:`LearnedOutcome` learns both the reward of a transition and the
probability that it ends the episode, as *one* small network on ``(x, u, x' − x)``: a planner
calls it once per model step (one fused call, batched over population, particles and members).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mbrl_agents.models.base import IOTransform
from mbrl_agents.models.data import DataError, Transitions, warm_refit

if TYPE_CHECKING:  # models load no Gymnasium: an env is only passed in
    import gymnasium as gym

    from envs.gym_tasks import TaskFunctions

#: ``r(x (..., n), u (..., m)) -> (...)``.
RewardFn = Callable[[Tensor, Tensor], Tensor]
#: ``r(x (..., n), u (..., m), x' (..., n)) -> (...)``.
TransitionRewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]


def known_reward(env: gym.Env) -> RewardFn | None:
    """The env's exact reward as a batched torch function of *observation* and action, or None.

    The env's own ``reward_fn()`` where it has one (e.g. ``mbrl/BallPaddle-v0``), else its
    exported model (:func:`envs.gym_models.env_model`): the reward of the state recovered from
    the observation. None for envs without either (see :func:`known_transition_reward`).
    """
    from envs.gym_models import env_model

    own = getattr(env.unwrapped, "reward_fn", None)
    if callable(own):
        return own()  # type: ignore[no-any-return]

    try:
        model = env_model(env)
    except ValueError:
        return None

    def reward(obs: Tensor, act: Tensor) -> Tensor:
        return model.reward(model.state_from_obs(obs), act)

    return reward


def known_transition_reward(env: gym.Env) -> TaskFunctions | None:
    """The exact reward of a transition and termination of a Gymnasium MuJoCo task
    (:func:`envs.gym_tasks.task_functions`), or None for an env not in that table."""
    from envs.gym_tasks import task_functions

    return task_functions(env)


@dataclass(frozen=True)
class RewardConfig:
    """Settings of :class:`LearnedOutcome` (the learned reward and termination)."""

    use_known: bool = True
    """Plan with the env's exact reward and termination where it exports them (False: learn both
    even then, e.g. to report a task both ways; a user's ``reward_fn`` / ``termination_fn`` still
    wins)."""

    hidden: tuple[int, ...] = (64,)
    """Hidden layer widths of the MLP. One layer of 64 costs a planner about a fifth of a 3 x 64
    ensemble member's step; the shaped rewards of the MuJoCo tasks are smooth in (x, u, x')."""
    learning_rate: float = 3e-3
    """Adam step size."""
    epochs: int = 300
    """Full passes over the data at most."""
    max_steps: int = 2000
    """Gradient steps of a fit from scratch at most."""
    warm_start: bool = True
    """Continue from the last fit's weights (a refit then needs few steps)."""
    warm_steps: int = 200
    """Gradient steps of a warm-started refit at most."""
    cold_refit_growth: float = 2.0
    """With ``warm_start``: fit from scratch (and renormalise) when the data have grown by this
    factor since the last fit from scratch (as :class:`~mbrl_agents.models.ensemble.EnsembleConfig`)."""
    batch_size: int = 256
    """Minibatch size."""
    holdout_fraction: float = 0.1
    """Share of the data held out for early stopping and the metrics."""
    patience: int = 30
    """Stop after this many epochs without held-out improvement (best weights are kept)."""
    angle_dims: tuple[int, ...] = ()
    """Observation dims that are angles (fed as sin/cos, their changes wrapped)."""
    seed: int = 0
    """Seed of initialisation, split and minibatches."""

    def __post_init__(self) -> None:
        if any(h < 1 for h in self.hidden) or min(self.epochs, self.max_steps, self.warm_steps,
                                                   self.batch_size) < 1:
            raise ValueError("hidden widths, epochs, max_steps, warm_steps and batch_size must be >= 1")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if not self.cold_refit_growth > 1.0:
            raise ValueError(f"cold_refit_growth must be > 1, got {self.cold_refit_growth}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "angle_dims", tuple(int(d) for d in self.angle_dims))


class LearnedOutcome:
    """What a transition yields besides the next state: its reward and whether the episode ends.

    One MLP on ``[normalise(features(x, u)), normalise(x' − x)]`` with three outputs: the
    normalised reward of a transition that goes on, that of one that ends the episode (tasks pay an
    alive bonus, or a penalty, that jumps at termination; one smooth head would blur it across the
    boundary), and the logit of termination. Each reward head is fitted by squared error on its own
    transitions, the logit by binary cross-entropy; the prediction is the expected reward
    ``(1 − p) r_on + p r_end``. The termination is *not* class-reweighted however rare it is: a
    planner multiplies its alive flag by ``1 − p``, so it needs calibrated probabilities, not
    balanced decisions; precision, recall and calibration (the mean ``p`` against the rate) are
    reported on held-out data. Until the data hold a terminal transition, :attr:`terminates` is
    False, one head serves and nothing is predicted terminal.

    The network runs in float32 on ``device`` (the planner's dtype); fits are warm-started and
    bounded by ``max_steps``.

    Args:
        state_dim: n.
        action_dim: m.
        config: network and training settings.
        device: where the network runs.
    """

    def __init__(self, state_dim: int, action_dim: int, config: RewardConfig = RewardConfig(),
                 device: str | torch.device = "cpu") -> None:
        self.config = config
        self.n, self.m = int(state_dim), int(action_dim)
        self.device = torch.device(device)
        self.io = IOTransform(state_dim, action_dim, config.angle_dims)
        self.net = self._build()
        self.r_mean, self.r_std = 0.0, 1.0
        self.r_low, self.r_high = -math.inf, math.inf
        self.terminates = False
        self.fits = 0
        self.cold_n = 0  # transitions of the last fit from scratch
        self._cache()

    def _build(self) -> nn.Sequential:
        layers: list[nn.Module] = []
        width = self.io.input_dim + self.n
        with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching global RNG
            torch.manual_seed(self.config.seed)
            for h in self.config.hidden:
                layers += [nn.Linear(width, h), nn.SiLU()]
                width = h
            layers.append(nn.Linear(width, 3))
        return nn.Sequential(*layers).to(self.device)

    def _cache(self) -> None:
        """float32 normalisation on the device, so a planner's call converts nothing."""
        io, dev = self.io, self.device
        self._in = tuple(t.to(dev, torch.float32) for t in (io.in_mean, io.in_std, io.out_mean, io.out_std))

    def inputs(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """Normalised float32 network inputs ``(..., input_dim + n)``."""
        dev = self.device
        x, u, x_next = x.to(dev, torch.float32), u.to(dev, torch.float32), x_next.to(dev, torch.float32)
        in_mean, in_std, out_mean, out_std = self._in
        z = (self.io.features(x, u) - in_mean) / in_std
        y = (self.io.delta(x, x_next) - out_mean) / out_std
        return torch.cat((z, y.expand(*z.shape[:-1], y.shape[-1])), dim=-1)

    # ------------------------------------------------------------------ fitting

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits on ``(x, u, x') -> (reward, terminated)``.

        Returns:
            ``reward_train_rmse`` and ``reward_holdout_rmse`` (reward units), ``reward_steps``
            (gradient steps run) and, once terminations were seen, ``termination_positives``,
            held-out ``termination_precision``, ``termination_recall``, ``termination_rate`` and
            ``termination_mean_p``.

        Raises:
            DataError: with fewer than 10 transitions.
        """
        if len(data) < 10:
            raise DataError(f"the reward model needs at least 10 transitions, got {len(data)}")
        if data.state_dim != self.n or data.action_dim != self.m:
            raise DataError(f"data have n = {data.state_dim}, m = {data.action_dim}; the reward model was "
                            f"built for n = {self.n}, m = {self.m}")
        cfg = self.config
        d = data.to(torch.float64)
        gen = torch.Generator().manual_seed(cfg.seed + self.fits)
        train, held = d.split_stable(cfg.holdout_fraction, cfg.seed)  # the same side at every refit
        terminates = bool(d.terminated.any())
        # warm: continue in the normalisation the weights were trained in (and with the heads they
        # had: the first terminal transition changes the loss, so it starts over too)
        warm = (warm_refit(cfg.warm_start, self.fits > 0, len(d), self.cold_n, cfg.cold_refit_growth)
                and terminates == self.terminates)
        self.terminates = terminates
        if not warm:
            self.cold_n = len(d)
            self.io.fit(train)
            self._cache()
            self.r_mean, self.r_std = float(train.reward.mean()), max(float(train.reward.std()), 1e-8)
            self.net = self._build()
        self.r_low, self.r_high = float(d.reward.min()), float(d.reward.max())
        max_steps = cfg.warm_steps if warm else cfg.max_steps
        z_tr, y_tr, t_tr = self._io(train)
        z_ho, y_ho, t_ho = self._io(held)
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate)
        best, stale, steps = float(self._loss(z_ho, y_ho, t_ho)), 0, 0
        best_state = {k: v.clone() for k, v in self.net.state_dict().items()}
        for _ in range(cfg.epochs):
            perm = torch.randperm(len(z_tr), generator=gen).to(self.device)
            for i in range(0, len(perm), cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = self._loss(z_tr[idx], y_tr[idx], t_tr[idx], grad=True)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                steps += 1
                if steps >= max_steps:
                    break
            ho = float(self._loss(z_ho, y_ho, t_ho))
            if ho < best - 1e-9:
                best, stale = ho, 0
                best_state = {k: v.clone() for k, v in self.net.state_dict().items()}
            else:
                stale += 1
            if stale >= cfg.patience or steps >= max_steps:
                break
        self.net.load_state_dict(best_state)
        self.fits += 1
        return self._metrics(z_tr, y_tr, z_ho, y_ho, t_ho, steps)

    def _io(self, part: Transitions) -> tuple[Tensor, Tensor, Tensor]:
        z = self.inputs(part.obs, part.act, part.next_obs)
        y = ((part.reward - self.r_mean) / self.r_std).to(z)
        return z, y, part.terminated.to(z)

    def _loss(self, z: Tensor, y: Tensor, t: Tensor, grad: bool = False) -> Tensor:
        """Squared error of each transition's own reward head, plus BCE of termination (``t`` 0/1)."""
        with torch.set_grad_enabled(grad):
            out = self.net(z)
            if not self.terminates:
                return (out[:, 0] - y).pow(2).mean()
            own = torch.where(t > 0.5, out[:, 1], out[:, 0])
            return (own - y).pow(2).mean() + F.binary_cross_entropy_with_logits(out[:, 2], t)

    def _combine(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised expected reward and termination probability of network outputs ``(..., 3)``."""
        if not self.terminates:
            return out[..., 0], torch.zeros_like(out[..., 0])
        p = torch.sigmoid(out[..., 2])
        return out[..., 0] + p * (out[..., 1] - out[..., 0]), p

    @torch.no_grad()
    def _metrics(self, z_tr: Tensor, y_tr: Tensor, z_ho: Tensor, y_ho: Tensor, t_ho: Tensor,
                 steps: int) -> dict[str, float]:
        r_tr, _ = self._combine(self.net(z_tr))
        r_ho, p = self._combine(self.net(z_ho))
        metrics = {"reward_train_rmse": float((r_tr - y_tr).pow(2).mean().sqrt()) * self.r_std,
                   "reward_holdout_rmse": float((r_ho - y_ho).pow(2).mean().sqrt()) * self.r_std,
                   "reward_steps": float(steps)}
        if self.terminates:
            truth = t_ho > 0.5
            pred = p > 0.5
            hits = float((pred & truth).sum())
            metrics.update({"termination_positives": float(truth.sum()),
                            "termination_rate": float(truth.float().mean()),
                            "termination_mean_p": float(p.mean())})
            if bool(pred.any()):  # (undefined, so left out, without a prediction or a positive)
                metrics["termination_precision"] = hits / float(pred.sum())
            if bool(truth.any()):
                metrics["termination_recall"] = hits / float(truth.sum())
        return metrics

    # ------------------------------------------------------------------ predicting

    def __call__(self, x: Tensor, u: Tensor, x_next: Tensor) -> tuple[Tensor, Tensor]:
        """Reward ``(...)`` and termination probability ``(...)`` of transitions, in one network call.

        Differentiable and batched over any leading dims; in ``x``'s dtype. The reward is clipped
        into the range of the rewards it was fitted on (a planner searches the model's states
        for the highest reward, and finds an extrapolating network's errors first). The
        probability is 0 while :attr:`terminates` is False.
        """
        z = self.inputs(x, u, x_next)
        out = self.net(z.reshape(-1, z.shape[-1])).reshape(*z.shape[:-1], 3)
        r, p = self._combine(out)
        reward = (r * self.r_std + self.r_mean).clamp(self.r_low, self.r_high)
        return reward.to(x.dtype), p.to(x.dtype)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """Predicted rewards ``(...)``."""
        return self(x, u, x_next)[0]

    def terminal_probability(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """Predicted probability ``(...)`` that the transition ends the episode."""
        return self(x, u, x_next)[1]

    # ------------------------------------------------------------------ persistence

    def state_dict(self) -> dict[str, Any]:
        """Weights, normalisation, whether terminations were seen (tensors and plain data)."""
        return {"net": self.net.state_dict(), "io": self.io.state_dict(), "r_mean": self.r_mean,
                "r_std": self.r_std, "r_range": [self.r_low, self.r_high], "terminates": self.terminates,
                "fits": self.fits, "cold_n": self.cold_n}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.net.load_state_dict(state["net"])
        self.io = IOTransform.from_state_dict(state["io"])
        self.r_mean, self.r_std = float(state["r_mean"]), float(state["r_std"])
        self.r_low, self.r_high = (float(v) for v in state["r_range"])
        self.terminates, self.fits = bool(state["terminates"]), int(state["fits"])
        self.cold_n = int(state.get("cold_n", 0))
        self._cache()


__all__ = ["LearnedOutcome", "RewardConfig", "RewardFn", "TransitionRewardFn", "known_reward",
           "known_transition_reward"]
