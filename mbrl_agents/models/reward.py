"""Reward models: the env's own reward where it exports one, a learned r^(x, u) otherwise.

Notation: ``x (..., n)`` states (observations), ``u (..., m)`` actions, rewards ``(...)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from mbrl_agents.models.base import IOTransform
from mbrl_agents.models.data import DataError, Transitions

if TYPE_CHECKING:  # models load no Gymnasium: an env is only passed in
    import gymnasium as gym

RewardFn = Callable[[Tensor, Tensor], Tensor]


def known_reward(env: gym.Env) -> RewardFn | None:
    """The env's exact reward as a batched torch function of *observation* and action, or None.

    The env's own ``reward_fn()`` where it has one (e.g. ``mbrl/BallPaddle-v0``), else its
    exported model (:func:`envs.gym_models.env_model`): the reward of the state recovered from
    the observation. None for envs without either (then learn it).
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


@dataclass(frozen=True)
class RewardConfig:
    """Settings of :class:`LearnedReward`."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the MLP."""
    learning_rate: float = 3e-3
    """Adam step size."""
    epochs: int = 300
    """Full passes over the data at most."""
    batch_size: int = 256
    """Minibatch size."""
    holdout_fraction: float = 0.1
    """Share of the data held out for early stopping."""
    patience: int = 30
    """Stop after this many epochs without held-out improvement (best weights are kept)."""
    angle_dims: tuple[int, ...] = ()
    """Observation dims that are angles (fed as sin/cos)."""
    seed: int = 0
    """Seed of initialisation, split and minibatches."""


class LearnedReward:
    """A small MLP ``r^(x, u)`` fitted by mean-squared error on normalised inputs and targets.

    Args:
        state_dim: n.
        action_dim: m.
        config: network and training settings.
    """

    def __init__(self, state_dim: int, action_dim: int, config: RewardConfig = RewardConfig()) -> None:
        self.config = config
        self.io = IOTransform(state_dim, action_dim, config.angle_dims)
        layers: list[nn.Module] = []
        width = self.io.input_dim
        with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching global RNG
            torch.manual_seed(config.seed)
            for h in config.hidden:
                layers += [nn.Linear(width, h), nn.SiLU()]
                width = h
            layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers).double()
        self.r_mean = torch.zeros((), dtype=torch.float64)
        self.r_std = torch.ones((), dtype=torch.float64)

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits on ``(obs, act) -> reward``; returns train and held-out RMSE (in reward units).

        Raises:
            DataError: with fewer than 10 transitions.
        """
        if len(data) < 10:
            raise DataError(f"the reward model needs at least 10 transitions, got {len(data)}")
        cfg = self.config
        d = data.to(torch.float64)
        gen = torch.Generator().manual_seed(cfg.seed)
        train, held = d.split(cfg.holdout_fraction, gen)
        self.io.fit(train)
        self.r_mean, self.r_std = train.reward.mean(), train.reward.std().clamp_min(1e-8)
        z_tr, y_tr = self.io.inputs(train.obs, train.act), (train.reward - self.r_mean) / self.r_std
        z_ho, y_ho = self.io.inputs(held.obs, held.act), (held.reward - self.r_mean) / self.r_std
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate)
        best, best_state, stale, epochs = float("inf"), None, 0, 0
        for epoch in range(1, cfg.epochs + 1):
            epochs = epoch
            perm = torch.randperm(len(z_tr), generator=gen)
            for i in range(0, len(perm), cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = (self.net(z_tr[idx])[:, 0] - y_tr[idx]).pow(2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                ho = float((self.net(z_ho)[:, 0] - y_ho).pow(2).mean())
            if ho < best - 1e-9:
                best, stale = ho, 0
                best_state = {k: v.clone() for k, v in self.net.state_dict().items()}
            else:
                stale += 1
                if stale >= cfg.patience:
                    break
        assert best_state is not None
        self.net.load_state_dict(best_state)
        with torch.no_grad():
            tr = float((self.net(z_tr)[:, 0] - y_tr).pow(2).mean())
        s = float(self.r_std)
        return {"reward_train_rmse": tr**0.5 * s, "reward_holdout_rmse": best**0.5 * s,
                "epochs": float(epochs)}

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        """Predicted rewards ``(...)``; differentiable, batched, in the inputs' dtype and device."""
        z = self.io.inputs(x.to(torch.float64), u.to(torch.float64))
        lead = z.shape[:-1]
        out = self.net(z.reshape(-1, z.shape[-1]))[:, 0].reshape(lead)
        return (out * self.r_std + self.r_mean).to(x.dtype)

    def state_dict(self) -> dict[str, Any]:
        """Weights, normalisation and settings."""
        return {"net": self.net.state_dict(), "io": self.io.state_dict(), "r_mean": self.r_mean,
                "r_std": self.r_std}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.net.load_state_dict(state["net"])
        self.io = IOTransform.from_state_dict(state["io"])
        self.r_mean, self.r_std = state["r_mean"], state["r_std"]


__all__ = ["LearnedReward", "RewardConfig", "known_reward"]
