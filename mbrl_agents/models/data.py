"""Transition data D = {(x_i, u_i, x_i+1, r_i, terminated_i)} for model fitting.

Collection uses SB3's own ``ReplayBuffer`` (agents get its saving and loading for free);
:class:`Transitions` is the checked, tensor view of it that models fit on.

Notation: ``N`` transitions, ``obs (N, n)``, ``act (N, m)``, ``next_obs (N, n)``, ``reward (N,)``,
``terminated (N,)``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:  # models load no SB3: the buffer is only read through its attributes
    from stable_baselines3.common.buffers import ReplayBuffer


class DataError(ValueError):
    """Transition data that cannot be fitted on (non-finite values, bad shapes, too little)."""


def warm_refit(warm_start: bool, fitted: bool, n: int, cold_n: int, growth: float,
               warm_after: int = 0) -> bool:
    """Whether a refit on ``n`` transitions continues the last fit (else it starts from scratch).

    The schedule the ensemble and the learned reward share: warm once a model is fitted and the
    data hold ``warm_after`` transitions, until they have grown by ``growth`` since the last fit
    from scratch (on ``cold_n``), so that fits from scratch fall at geometrically spaced sizes.
    """
    return warm_start and fitted and n >= warm_after and n < growth * cold_n


@dataclass(frozen=True)
class Transitions:
    """A batch of transitions; construction checks shapes and finiteness, naming the column."""

    obs: Tensor
    """``(N, n)`` states (observations) x_i."""
    act: Tensor
    """``(N, m)`` actions u_i."""
    next_obs: Tensor
    """``(N, n)`` next states x_i+1."""
    reward: Tensor
    """``(N,)`` rewards r_i."""
    terminated: Tensor
    """``(N,)`` bool: x_i+1 is terminal (a time-limit truncation is not)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, Tensor):
                object.__setattr__(self, f.name, torch.as_tensor(np.asarray(value)))
        N = self.obs.shape[0] if self.obs.dim() >= 1 else -1
        expected = {"obs": 2, "act": 2, "next_obs": 2, "reward": 1, "terminated": 1}
        for name, ndim in expected.items():
            t = getattr(self, name)
            if t.dim() != ndim or t.shape[0] != N:
                want = "(N,)" if ndim == 1 else "(N, d)"
                raise DataError(f"{name} must have shape {want} with N = {N}, got {tuple(t.shape)}")
        if self.next_obs.shape != self.obs.shape:
            raise DataError(f"next_obs {tuple(self.next_obs.shape)} and obs {tuple(self.obs.shape)} differ")
        for name in ("obs", "act", "next_obs", "reward"):
            t = getattr(self, name)
            bad = ~torch.isfinite(t)
            if bool(bad.any()):
                if t.dim() == 2:
                    cols = bad.any(0).nonzero().flatten().tolist()
                    detail = ", ".join(f"{name}[:, {c}] ({int(bad[:, c].sum())} rows)" for c in cols)
                else:
                    detail = f"{name} ({int(bad.sum())} rows)"
                raise DataError(f"non-finite values (NaN/inf) in {detail}, first at row "
                                f"{int(bad.reshape(N, -1).any(1).nonzero()[0])}")
        object.__setattr__(self, "terminated", self.terminated.to(torch.bool))

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def state_dim(self) -> int:
        """n."""
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        """m."""
        return int(self.act.shape[1])

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Transitions:
        """A copy with the float columns in ``dtype`` on ``device``."""
        def conv(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)

        return Transitions(conv(self.obs), conv(self.act), conv(self.next_obs), conv(self.reward),
                           self.terminated.to(device=device))

    def split(
        self, fraction: float, generator: torch.Generator | None = None
    ) -> tuple[Transitions, Transitions]:
        """A random ``(1 - fraction, fraction)`` split, e.g. training and held-out data."""
        if not 0 < fraction < 1:
            raise ValueError(f"fraction must be in (0, 1), got {fraction}")
        perm = torch.randperm(len(self), generator=generator)
        k = max(1, int(round(fraction * len(self))))
        return self.index(perm[k:]), self.index(perm[:k])

    def split_stable(self, fraction: float, seed: int) -> tuple[Transitions, Transitions]:
        """A ``(1 - fraction, fraction)`` split that keeps every transition on its side as data grow.

        Transition ``i`` is held out when the ``i``-th draw of a generator seeded ``seed`` is below
        ``fraction``, so appending transitions never moves an old one: a warm-started model never
        finds points it trained on in its held-out set (which would make its early stopping keep
        the old weights). At least one transition is held out.
        """
        if not 0 < fraction < 1:
            raise ValueError(f"fraction must be in (0, 1), got {fraction}")
        u = torch.rand(len(self), generator=torch.Generator().manual_seed(int(seed)), dtype=torch.float64)
        held = u < fraction
        if not bool(held.any()):
            held[int(u.argmin())] = True
        return self.index(~held), self.index(held)

    def index(self, idx: Tensor) -> Transitions:
        """The transitions at ``idx`` (a long or bool tensor)."""
        return Transitions(self.obs[idx], self.act[idx], self.next_obs[idx], self.reward[idx],
                           self.terminated[idx])

    @classmethod
    def from_replay_buffer(cls, buffer: ReplayBuffer, dtype: torch.dtype = torch.float64) -> Transitions:
        """Everything stored in an SB3 ``ReplayBuffer`` (all of its parallel envs), in order.

        Raises:
            DataError: if the buffer is empty or stores observations memory-optimised.
        """
        if buffer.optimize_memory_usage:
            raise DataError("replay buffers with optimize_memory_usage=True are not supported")
        size = buffer.buffer_size if buffer.full else buffer.pos
        if size == 0:
            raise DataError("the replay buffer is empty")

        def flat(a: np.ndarray) -> Tensor:
            a = a[:size]
            return torch.as_tensor(a.reshape(size * a.shape[1], *a.shape[2:]), dtype=dtype)

        obs = flat(buffer.observations).reshape(-1, int(np.prod(buffer.obs_shape)))
        next_obs = flat(buffer.next_observations).reshape(-1, obs.shape[1])
        act = flat(buffer.actions).reshape(-1, buffer.action_dim)
        reward = flat(buffer.rewards).reshape(-1)
        done = flat(buffer.dones).reshape(-1) > 0.5
        timeout = flat(buffer.timeouts).reshape(-1) > 0.5
        return cls(obs, act, next_obs, reward, done & ~timeout)
