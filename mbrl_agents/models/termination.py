"""Terminations: the env's own batched function where it exports one, a learned classifier otherwise.

Notation: ``x (..., n)`` observations (the state *after* a step), results bool ``(...)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from mbrl_agents.models.base import IOTransform
from mbrl_agents.models.data import DataError, Transitions

if TYPE_CHECKING:  # models load no Gymnasium: an env is only passed in
    import gymnasium as gym

TerminationFn = Callable[[Tensor], Tensor]


def known_termination(env: gym.Env) -> TerminationFn | None:
    """The env's batched ``terminated(obs) -> bool`` if it exports one (``termination_fn()``), else None."""
    base = env.unwrapped
    make = getattr(base, "termination_fn", None)
    return make() if callable(make) else None


class LearnedTermination:
    """A logistic MLP ``p(terminated | x')`` on normalised next observations.

    Args:
        state_dim: n.
        hidden: hidden widths.
        epochs: full-batch Adam steps.
        seed: seeds the initialisation.
    """

    def __init__(self, state_dim: int, hidden: tuple[int, ...] = (64, 64), epochs: int = 500,
                 seed: int = 0) -> None:
        self.n, self.epochs, self.seed = int(state_dim), int(epochs), int(seed)
        self.io = IOTransform(state_dim, 0)
        layers: list[nn.Module] = []
        width = state_dim
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for h in hidden:
                layers += [nn.Linear(width, h), nn.SiLU()]
                width = h
            layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers).double()
        self.fitted = False

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits on ``next_obs -> terminated`` with class-balanced weights.

        Returns:
            ``termination_accuracy`` and ``termination_recall`` on the training data.

        Raises:
            DataError: with fewer than 10 transitions.
        """
        if len(data) < 10:
            raise DataError(f"the termination model needs at least 10 transitions, got {len(data)}")
        d = data.to(torch.float64)
        x, y = d.next_obs, d.terminated.to(torch.float64)
        empty = torch.zeros(len(d), 0, dtype=torch.float64)
        self.io.fit(Transitions(x, empty, x, d.reward, d.terminated))
        z = self.io.inputs(x, empty)
        pos = float(y.sum().clamp_min(1.0))
        weight = torch.where(y > 0, len(y) / (2 * pos), len(y) / (2 * max(len(y) - pos, 1.0)))
        opt = torch.optim.Adam(self.net.parameters(), lr=3e-3)
        loss_fn = nn.BCEWithLogitsLoss(weight=weight)
        for _ in range(self.epochs):
            loss = loss_fn(self.net(z)[:, 0], y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        self.fitted = True
        with torch.no_grad():
            pred = self.net(z)[:, 0] > 0
        truth = y > 0
        recall = float((pred & truth).sum() / truth.sum().clamp_min(1))
        return {"termination_accuracy": float((pred == truth).double().mean()), "termination_recall": recall}

    def __call__(self, x: Tensor) -> Tensor:
        """Bool ``(...)``: predicted terminal."""
        z = self.io.inputs(x.to(torch.float64), x.new_zeros(*x.shape[:-1], 0, dtype=torch.float64))
        return self.net(z.reshape(-1, z.shape[-1]))[:, 0].reshape(z.shape[:-1]) > 0

    def state_dict(self) -> dict[str, Any]:
        """Weights and normalisation."""
        return {"net": self.net.state_dict(), "io": self.io.state_dict(), "fitted": self.fitted}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.net.load_state_dict(state["net"])
        self.io = IOTransform.from_state_dict(state["io"])
        self.fitted = bool(state["fitted"])


__all__ = ["LearnedTermination", "TerminationFn", "known_termination"]
