"""The registry of algorithms that ``scripts/train.py`` can run, and their tuned hyper-parameters.

Adding an algorithm is one call, ``register_algo("name", Class)``, next to the class (or at the
end of this module for SB3's own). Per-env hyper-parameters live in YAML files shipped with the
package (``mbrl_agents/hyperparams/<algo>.yml``), keyed by env id, RL-Zoo style; ``default`` is
the fallback entry for envs without one.

YAML values are data, never code: ``policy_kwargs`` is a mapping (``activation_fn`` by name),
``"lin_<x>"`` is a linear schedule from x to 0, lists become tuples (``train_freq: [1, episode]``).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise
from torch import nn

import envs  # noqa: F401  - registers the mbrl/ env ids (the YAML files name them)
from mbrl_agents.agents import ILQR, LQR, PETS, CEMOracle, ILQROracle, RandomAgent, ScriptedOracle
from mbrl_agents.agents.mbpo import MBPO
from mbrl_agents.agents.pilco import PILCO
from mbrl_agents.autoconfig import AUTO_ALGOS, auto_hyperparams

#: Hyper-parameter keys that are not constructor arguments but are understood by the trainer.
SPECIAL_KEYS: frozenset[str] = frozenset({"n_timesteps", "n_envs", "noise_type", "noise_std", "normalize",
                                         "_auto"})
#: What ``normalize`` may set (RL-Zoo's key: SB3's ``VecNormalize`` around the training envs).
NORMALIZE_KEYS: frozenset[str] = frozenset({"norm_obs", "norm_reward", "clip_obs", "clip_reward", "epsilon"})

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "leaky_relu": nn.LeakyReLU,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
}


class HyperparameterError(ValueError):
    """A hyper-parameter name or value that the algorithm does not accept."""


@dataclass(frozen=True)
class AlgoSpec:
    """One registered algorithm."""

    name: str
    """The CLI name (``--algo``)."""
    cls: type[Any]
    """The algorithm class: SB3's constructor, ``learn`` and ``predict`` API."""
    hyperparams_file: str | None
    """File name in ``mbrl_agents/hyperparams`` with the per-env defaults, or None for none."""
    auto: str | None = None
    """For ``<algo>-auto``: the algorithm whose automatic settings
    (:func:`~mbrl_agents.autoconfig.auto_hyperparams`) it uses on *every* env, even one with a YAML
    entry -- how the automatic settings are measured against the tuned ones."""

    @property
    def learns(self) -> bool:
        """False for agents that only act (oracles, random): they take ``total_timesteps=0`` only."""
        return bool(getattr(self.cls, "learns", True))

    @property
    def takes_policy(self) -> bool:
        """Whether the constructor's first argument is SB3's ``policy`` (model-free agents)."""
        params = [p for p in inspect.signature(self.cls.__init__).parameters if p != "self"]
        return bool(params) and params[0] == "policy"

    def constructor_keys(self) -> frozenset[str]:
        """Keyword arguments the constructor accepts (those a hyper-parameter may set)."""
        params = inspect.signature(self.cls.__init__).parameters
        return frozenset(
            k
            for k, p in params.items()
            if k != "self" and not k.startswith("_") and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        )


ALGOS: dict[str, AlgoSpec] = {}


def register_algo(name: str, cls: type[Any], hyperparams_file: str | None = None,
                  auto: str | None = None) -> None:
    """Registers an algorithm under a CLI name.

    Args:
        name: the ``--algo`` value, lower case.
        cls: the algorithm class.
        hyperparams_file: a YAML file in ``mbrl_agents/hyperparams`` keyed by env id.
        auto: see :attr:`AlgoSpec.auto`.

    Raises:
        ValueError: if the name is taken by another class.
    """
    existing = ALGOS.get(name)
    if existing is not None and existing.cls is not cls:
        raise ValueError(f"algorithm name {name!r} is already registered for {existing.cls.__name__}")
    ALGOS[name] = AlgoSpec(name=name, cls=cls, hyperparams_file=hyperparams_file, auto=auto)


def get_algo(name: str) -> AlgoSpec:
    """Looks an algorithm up by CLI name.

    Raises:
        KeyError: with the list of valid names.
    """
    try:
        return ALGOS[name]
    except KeyError:
        raise KeyError(f"unknown algo {name!r}; choose from: {', '.join(sorted(ALGOS))}") from None


def default_hyperparams(spec: AlgoSpec, env_id: str,
                        env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The shipped hyper-parameters of an algorithm for an env.

    The env's own YAML entry where there is one (an entry ``ID@key=value,...`` for the env made
    with those arguments, the most specific match first; see :func:`parse_env_spec`); else, for the
    algorithms of
    :data:`~mbrl_agents.autoconfig.AUTO_ALGOS`, the ``default`` entry overridden by the settings
    derived from the env (:func:`~mbrl_agents.autoconfig.auto_hyperparams`, their facts under
    ``_auto``); else the ``default`` entry. An ``<algo>-auto`` spec gets the derived settings on
    every env.

    Args:
        spec: the algorithm.
        env_id: a Gymnasium id.
        env_kwargs: the env's constructor arguments (they may change its sizes).

    Returns:
        A fresh dict of raw (YAML) values.
    """
    if spec.auto is not None:
        return _auto_entry(spec.auto, env_id, env_kwargs)
    if spec.hyperparams_file is None:
        return {}
    text = resources.files("mbrl_agents.hyperparams").joinpath(spec.hyperparams_file).read_text()
    table = yaml.safe_load(text) or {}
    entry = _table_entry(table, env_id, env_kwargs)
    if entry is not None:
        return dict(entry or {})
    entry = dict(table.get("default", {}) or {})
    if spec.name in AUTO_ALGOS:
        entry.update(_auto_entry(spec.name, env_id, env_kwargs))
    return entry


def _auto_entry(algo: str, env_id: str, env_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    env = gym.make(env_id, **dict(env_kwargs or {}))
    try:
        return auto_hyperparams(algo, env)
    finally:
        env.close()


def _schedule(value: Any) -> Any:
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[len("lin_") :])

        def linear(progress_remaining: float) -> float:
            return progress_remaining * start

        return linear
    return value


def _policy_kwargs(raw: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(raw)
    act = out.get("activation_fn")
    if isinstance(act, str):
        key = act.lower().removeprefix("nn.")
        if key not in _ACTIVATIONS:
            raise HyperparameterError(
                f"unknown activation_fn {act!r}; choose from: {', '.join(_ACTIVATIONS)}"
            )
        out["activation_fn"] = _ACTIVATIONS[key]
    return out


def _action_noise(noise_type: str, noise_std: float, n_actions: int) -> Any:
    mean, sigma = np.zeros(n_actions), float(noise_std) * np.ones(n_actions)
    if noise_type == "normal":
        return NormalActionNoise(mean=mean, sigma=sigma)
    if noise_type == "ornstein-uhlenbeck":
        return OrnsteinUhlenbeckActionNoise(mean=mean, sigma=sigma)
    raise HyperparameterError(f"unknown noise_type {noise_type!r}; choose from: normal, ornstein-uhlenbeck")


def resolve_hyperparams(
    spec: AlgoSpec, raw: Mapping[str, Any], n_actions: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Splits raw hyper-parameters into constructor kwargs and trainer settings, and checks them.

    Args:
        spec: the algorithm.
        raw: YAML defaults merged with CLI overrides.
        n_actions: the action dimension (for action noise).

    Returns:
        ``(kwargs, special)``: constructor keyword arguments with schedules, noise objects and
        activations built, and the trainer's own keys (``n_timesteps``, ``n_envs``).

    Raises:
        HyperparameterError: for a key the algorithm does not take, or a bad value.
    """
    valid = spec.constructor_keys() | SPECIAL_KEYS
    unknown = sorted(set(raw) - valid)
    if unknown:
        raise HyperparameterError(
            f"{spec.name} has no hyper-parameter {', '.join(map(repr, unknown))}; "
            f"valid: {', '.join(sorted(valid - {'env', 'seed', 'tensorboard_log', 'verbose', 'device'}))}"
        )
    special = {k: raw[k] for k in SPECIAL_KEYS if k in raw}
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        if key in SPECIAL_KEYS:
            continue
        if key == "policy_kwargs":
            if not isinstance(value, Mapping):
                raise HyperparameterError(f"policy_kwargs must be a mapping, got {value!r}")
            value = _policy_kwargs(value)
        elif isinstance(value, list):
            value = tuple(value)
        else:
            value = _schedule(value)
        kwargs[key] = value
    if "noise_type" in special:
        kwargs["action_noise"] = _action_noise(
            str(special.pop("noise_type")), float(special.pop("noise_std", 0.1)), n_actions
        )
    elif "noise_std" in special:
        raise HyperparameterError("noise_std needs noise_type (normal or ornstein-uhlenbeck)")
    if "normalize" in special:
        special["normalize"] = normalize_kwargs(spec, special["normalize"], raw.get("gamma"))
    return kwargs, special


def normalize_kwargs(spec: AlgoSpec, value: Any, gamma: Any = None) -> dict[str, Any] | None:
    """``VecNormalize``'s arguments from RL-Zoo's ``normalize`` key, or None for no normalisation.

    ``true`` normalises observations and rewards, ``false`` nothing, a mapping sets
    :data:`NORMALIZE_KEYS`; the return normaliser discounts with the algorithm's ``gamma`` when it
    has one, as RL-Zoo's does. Only SB3's model-free agents take it: the model-based ones plan in
    the env's own units (their reward functions read raw observations).

    Raises:
        HyperparameterError: for another algorithm, a value of another type or an unknown key.
    """
    if value is False or value is None:
        return None
    if not spec.takes_policy:
        raise HyperparameterError(f"normalize (VecNormalize) is for SB3's model-free agents, not "
                                  f"{spec.name}: the model-based agents plan on the env's own observations "
                                  "and rewards")
    if value is True:
        out: dict[str, Any] = {}
    elif isinstance(value, Mapping):
        unknown = sorted(set(value) - NORMALIZE_KEYS)
        if unknown:
            raise HyperparameterError(f"normalize has no key {', '.join(map(repr, unknown))}; "
                                      f"valid: {', '.join(sorted(NORMALIZE_KEYS))}")
        out = dict(value)
    else:
        raise HyperparameterError(f"normalize must be true, false or a mapping of {sorted(NORMALIZE_KEYS)}, "
                                  f"got {value!r}")
    if gamma is not None:
        out["gamma"] = float(gamma)
    return out


#: Separates an env id from its constructor arguments in an env spec: ``ID@key=value,key=value``.
ENV_SPEC_SEP = "@"


def parse_env_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Splits ``"mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"`` into the id and
    its constructor arguments (values read as YAML); a plain id has none.

    Raises:
        HyperparameterError: for a malformed ``key=value`` item.
    """
    env_id, sep, rest = spec.partition(ENV_SPEC_SEP)
    if not sep:
        return spec, {}
    return env_id, parse_overrides([p for p in rest.split(",") if p])


def env_label(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> str:
    """The env spec of an id and its arguments (keys sorted): what summaries and tables call the env."""
    if not env_kwargs:
        return env_id
    items = ",".join(f"{k}={_yaml_scalar(v)}" for k, v in sorted(env_kwargs.items()))
    return f"{env_id}{ENV_SPEC_SEP}{items}"


def _yaml_scalar(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
    return text.removesuffix("...").strip()


def _table_entry(table: Mapping[str, Any], env_id: str, env_kwargs: Mapping[str, Any] | None) -> Any:
    """The YAML entry of an env: the variant entry ``ID@k=v,...`` whose arguments all match
    ``env_kwargs`` and are the most, else the plain ``ID`` entry, else None."""
    best, best_n = table.get(env_id), -1 if env_id in table else -2
    for key, entry in table.items():
        kid, sep, _ = str(key).partition(ENV_SPEC_SEP)
        if not sep or kid != env_id:
            continue
        _, wanted = parse_env_spec(str(key))
        if all(k in (env_kwargs or {}) and (env_kwargs or {})[k] == v for k, v in wanted.items()) \
                and len(wanted) > best_n:
            best, best_n = entry, len(wanted)
    return best


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """Parses ``key=value`` strings; values are read as YAML (numbers, lists, mappings, strings).

    Raises:
        HyperparameterError: for an item without ``=`` or with a value that is not valid YAML.
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise HyperparameterError(f"expected key=value, got {pair!r}")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise HyperparameterError(f"cannot parse value of {key!r}: {value!r}") from err
    return out


def apply_overrides(defaults: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``defaults`` with ``overrides`` applied: a plain key replaces the value, a dotted key
    ``outer.inner`` (any depth) replaces one entry of a nested mapping and keeps the others.

    ``ensemble={planning_dtype: bfloat16}`` replaces the whole tuned ``ensemble`` (its members,
    widths and schedule fall back to the constructor's defaults); ``ensemble.planning_dtype=bfloat16``
    changes that one setting. Plain keys are applied first, so ``ensemble={...}`` together with
    ``ensemble.hidden=[64, 64]`` edits the given mapping. Neither argument is modified.

    Raises:
        HyperparameterError: for a dotted key whose outer value is set and not a mapping, or an
            empty part (``a..b``, ``.a``).
    """
    out = dict(defaults)
    for key, value in sorted(overrides.items(), key=lambda kv: "." in kv[0]):
        head, dot, rest = key.partition(".")
        if not dot:
            out[key] = value
            continue
        if not head or not rest:
            raise HyperparameterError(f"bad dotted hyper-parameter {key!r}: every part needs a name")
        inner = out.get(head)
        if inner is None:
            inner = {}
        if not isinstance(inner, Mapping):
            raise HyperparameterError(f"cannot set {key!r}: {head!r} is {inner!r}, not a mapping")
        out[head] = apply_overrides(inner, {rest: value})
    return out


register_algo("sac", SAC, "sac.yml")
register_algo("td3", TD3, "td3.yml")
register_algo("ppo", PPO, "ppo.yml")
register_algo("ilqr-oracle", ILQROracle, "ilqr-oracle.yml")
register_algo("cem-oracle", CEMOracle, "cem-oracle.yml")
register_algo("scripted-oracle", ScriptedOracle)
register_algo("random", RandomAgent)
register_algo("lqr", LQR, "lqr.yml")
register_algo("ilqr", ILQR, "ilqr.yml")
register_algo("pets", PETS, "pets.yml")
register_algo("mbpo", MBPO, "mbpo.yml")
register_algo("pets-auto", PETS, auto="pets")
register_algo("mbpo-auto", MBPO, auto="mbpo")
register_algo("pilco", PILCO, "pilco.yml")
