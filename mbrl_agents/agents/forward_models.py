"""The forward models the agents build, from plain settings: defaults and one table of builders.

An agent that can be told which model to plan on (iLQR: ``"ensemble"`` or ``"gp"``) passes plain
overrides (JSON-safe, as SB3 saves them); :func:`build_forward_model` turns them into the model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import torch

from mbrl_agents.configs import build_config
from mbrl_agents.models.base import ForwardModel
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.models.gp import GPConfig, GPDynamics
from mbrl_agents.models.structured import StructuredModel, make_structure

#: The ensemble the agents use unless told otherwise: PETS' 5 members, but 3 x 64 units (the
#: pendulums need no more, and every unit costs planning time), and minibatches of 32 with up to
#: 200 epochs and patience 20 -- with a few hundred transitions, PETS' batches of 256 give only
#: one or two gradient steps per epoch, and the model stays far from converged.
DEFAULT_ENSEMBLE: dict[str, Any] = {"members": 5, "hidden": (64, 64, 64), "batch_size": 32, "epochs": 200,
                                    "patience": 20, "min_logvar_init": -15.0}


def ensemble_config(overrides: dict[str, Any] | None, seed: int,
                    device: torch.device | str) -> EnsembleConfig:
    """An :class:`EnsembleConfig` from plain overrides over :data:`DEFAULT_ENSEMBLE`.

    Raises:
        ValueError: for a key that is not a field of the config.
    """
    values = {"seed": seed, **DEFAULT_ENSEMBLE, **(overrides or {}), "device": str(device)}
    return build_config(EnsembleConfig, values, "ensemble")


def ensemble_overrides(ensemble: EnsembleConfig | dict[str, Any] | None) -> dict[str, Any]:
    """An agent's ``ensemble`` argument as plain overrides (a config's fields, without its device)."""
    if isinstance(ensemble, EnsembleConfig):
        return {k: v for k, v in asdict(ensemble).items() if k != "device"}
    return dict(ensemble or {})


def ensemble_model(obs_dim: int, act_dim: int, config: EnsembleConfig,
                   structure: str | None = None) -> GaussianEnsemble | StructuredModel:
    """The ensemble an agent plans on: over the whole observation, or completing a registered
    :mod:`~mbrl_agents.models.structured` structure (which names the dims the ensemble learns).

    Raises:
        ValueError: for an unknown structure, or one the env's sizes do not fit.
    """
    if not structure:
        return GaussianEnsemble(obs_dim, act_dim, config)
    known = make_structure(structure, obs_dim, act_dim)
    return StructuredModel(known, GaussianEnsemble(len(known.learned_dims), act_dim, config), structure)


def _ensemble(obs_dim: int, act_dim: int, overrides: dict[str, Any], seed: int,
              device: torch.device) -> ForwardModel:
    return ensemble_model(obs_dim, act_dim, ensemble_config(overrides, seed, device))


def _gp(obs_dim: int, act_dim: int, overrides: dict[str, Any], seed: int,
        device: torch.device) -> ForwardModel:
    return GPDynamics(obs_dim, act_dim, build_config(GPConfig, overrides, "GP"))


#: ``kind -> builder(obs_dim, act_dim, overrides, seed, device)``.
FORWARD_MODELS: dict[str, Callable[[int, int, dict[str, Any], int, torch.device], ForwardModel]] = {
    "ensemble": _ensemble, "gp": _gp,
}


def build_forward_model(kind: str, obs_dim: int, act_dim: int, overrides: dict[str, Any] | None, seed: int,
                        device: torch.device, structure: str | None = None) -> ForwardModel:
    """The forward model of ``kind`` with plain ``overrides`` of its settings; with ``structure``
    (``kind="ensemble"`` only) the ensemble completes that registered structure (:func:`ensemble_model`).

    Raises:
        ValueError: for an unknown kind, setting or structure, or a structure with another kind.
    """
    if kind not in FORWARD_MODELS:
        raise ValueError(f"unknown model {kind!r}; valid: {', '.join(FORWARD_MODELS)}")
    if structure:
        if kind != "ensemble":
            raise ValueError(f"a structure completes an ensemble, not model={kind!r}")
        config = ensemble_config(dict(overrides or {}), int(seed), device)
        return ensemble_model(int(obs_dim), int(act_dim), config, structure)
    return FORWARD_MODELS[kind](int(obs_dim), int(act_dim), dict(overrides or {}), int(seed), device)


__all__ = ["DEFAULT_ENSEMBLE", "FORWARD_MODELS", "build_forward_model", "ensemble_config",
           "ensemble_model", "ensemble_overrides"]
