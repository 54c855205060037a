"""Grey-box forward models: known physics for part of the state, the ensemble for the rest.

A :class:`Structure` knows how some observation dims evolve (a ball's ballistic flight and its
impacts, say) once it is told how the others do; the probabilistic ensemble learns only those
others (:attr:`Structure.learned_dims`, e.g. a robot arm's joints). :class:`StructuredModel` joins
the two under the :class:`~mbrl_agents.models.base.ForwardModel` protocol and the ensemble's
planner hot path (:meth:`StructuredModel.sample_particles`), so that every agent that plans on an
ensemble plans on it unchanged.

Structures are registered by name in :data:`STRUCTURES` as ``"module:Class"`` strings (imported on
first use, so that this module imports no env), and a saved agent rebuilds its structure from the
name.

Notation: ``x (..., n)`` observations, ``u (..., m)`` actions, ``L`` learned dims.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from mbrl_agents.models.data import Transitions
from mbrl_agents.models.ensemble import GaussianEnsemble

#: ``name -> "module:Class"`` of every known structure; the class is built as ``Class(obs_dim, act_dim)``.
STRUCTURES: dict[str, str] = {"ball_paddle": "envs.ball_paddle_model:BallPaddleStructure"}


@runtime_checkable
class Structure(Protocol):
    """Known physics of the dims the ensemble does not learn."""

    learned_dims: tuple[int, ...]
    """The observation dims the ensemble predicts (from themselves and the action)."""

    def fit(self, data: Transitions) -> dict[str, float]:
        """Identifies the structure's parameters on transitions (the true next state given);
        returns metrics."""
        ...

    def complete(self, x: Tensor, u: Tensor, learned_next: Tensor) -> tuple[Tensor, Tensor]:
        """The whole next state from the learned dims' next values.

        Args:
            x: ``(..., n)`` observations.
            u: ``(..., m)`` actions.
            learned_next: ``(..., L)`` next values of :attr:`learned_dims`.

        Returns:
            ``mean (..., n)`` (equal to ``learned_next`` in the learned dims) and ``std (..., n)``,
            the known dims' noise (zero in the learned dims).
        """
        ...

    def sample(self, x: Tensor, u: Tensor, learned_next: Tensor,
               generator: torch.Generator | None = None) -> Tensor:
        """One draw ``(..., n)`` of the whole next state: :meth:`complete`'s mean plus its ``std``
        times standard normal noise drawn from ``generator`` (the planners' hot path: a structure
        may fuse the two)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Identified parameters (tensors and plain data)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        ...


def make_structure(name: str, obs_dim: int, act_dim: int) -> Structure:
    """The registered structure ``name`` for an env of these sizes.

    Raises:
        ValueError: for an unknown name (or one the env's sizes do not fit, raised by the structure).
    """
    if name not in STRUCTURES:
        raise ValueError(f"unknown model structure {name!r}; valid: {', '.join(sorted(STRUCTURES))}")
    module, cls = STRUCTURES[name].split(":")
    built = getattr(importlib.import_module(module), cls)(int(obs_dim), int(act_dim))
    assert isinstance(built, Structure), f"{STRUCTURES[name]} does not follow the Structure protocol"
    return built


class StructuredModel:
    """A :class:`Structure` completed by a :class:`GaussianEnsemble` over its learned dims.

    Args:
        structure: the known physics.
        ensemble: an ensemble of ``len(structure.learned_dims)`` states and the env's actions.
        name: the structure's registered name (kept for the record).
    """

    def __init__(self, structure: Structure, ensemble: GaussianEnsemble, name: str = "") -> None:
        self.structure = structure
        self.ensemble = ensemble
        self.name = name
        self.learned = list(structure.learned_dims)
        lo = self.learned[0] if self.learned else 0
        # a run of dims is a view (no gather) in the planners' hot path
        self._index: slice | list[int] = (slice(lo, lo + len(self.learned))
                                          if self.learned == list(range(lo, lo + len(self.learned)))
                                          else self.learned)
        if ensemble.n != len(self.learned):
            raise ValueError(f"the ensemble models {ensemble.n} dims, the structure learns "
                             f"{len(self.learned)}")

    # the ensemble's bookkeeping, for planners that read it
    @property
    def fitted(self) -> bool:
        return self.ensemble.fitted

    @property
    def members(self) -> int:
        return self.ensemble.members

    @property
    def config(self) -> Any:
        return self.ensemble.config

    def _sub(self, x: Tensor) -> Tensor:
        return x[..., self._index]

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits the ensemble on the learned dims and identifies the structure on all of them.

        Returns:
            The ensemble's metrics, and the structure's under ``structure_<name>``.
        """
        sub = Transitions(self._sub(data.obs), data.act, self._sub(data.next_obs), data.reward,
                          data.terminated)
        metrics = dict(self.ensemble.fit(sub))
        metrics.update({f"structure_{k}": v for k, v in self.structure.fit(data).items()})
        return metrics

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and variance ``(..., n)``: the ensemble's moments in the learned dims, the structure
        completed from the ensemble's mean (and its noise) in the others."""
        lm, lv = self.ensemble.predict(self._sub(x), u)
        mean, std = self.structure.complete(x, u, lm)
        var = std * std
        var[..., self.learned] = lv
        return mean, var

    def predict_mean(self, x: Tensor, u: Tensor) -> Tensor:
        """The mean ``(..., n)`` of :meth:`predict`."""
        return self.structure.complete(x, u, self.ensemble.predict_mean(self._sub(x), u))[0]

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One draw ``(..., n)``: the ensemble's draw of the learned dims, completed with noise."""
        return self.structure.sample(x, u, self.ensemble.sample(self._sub(x), u, generator), generator)

    def sample_particles(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None,
                         noise: bool = True) -> Tensor:
        """TS-infinity particles ``(..., K, n)`` (see :meth:`GaussianEnsemble.sample_particles`)."""
        learned_next = self.ensemble.sample_particles(self._sub(x), u, generator, noise)
        if noise:
            return self.structure.sample(x, u, learned_next, generator)
        return self.structure.complete(x, u, learned_next)[0]

    def state_dict(self) -> dict[str, Any]:
        """The ensemble's and the structure's state."""
        return {"name": self.name, "ensemble": self.ensemble.state_dict(),
                "structure": self.structure.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.ensemble.load_state_dict(state["ensemble"])
        self.structure.load_state_dict(state["structure"])


__all__ = ["STRUCTURES", "Structure", "StructuredModel", "make_structure"]
