"""Every shipped hyper-parameter entry builds its agent: each env entry of each YAML file in
``mbrl_agents/hyperparams`` is resolved through :mod:`mbrl_agents.algos` and passed to the
algorithm's constructor on that env (no training), as ``scripts/train.py`` would."""

from __future__ import annotations

import importlib.util
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml

from mbrl_agents.algos import (
    ALGOS,
    AlgoSpec,
    HyperparameterError,
    default_hyperparams,
    get_algo,
    resolve_hyperparams,
)
from mbrl_agents.autoconfig import AUTO_ALGOS, auto_hyperparams

#: Envs the ``default`` entry is built on: the first one without an entry of its own.
DEFAULT_CANDIDATES = ("Pendulum-v1", "mbrl/PendulumSwingUp-v0", "mbrl/LinearQuadratic-v0")
HAS_MUJOCO = importlib.util.find_spec("mujoco") is not None


def _shipped_files() -> list[str]:
    return sorted(p.name for p in resources.files("mbrl_agents.hyperparams").iterdir()
                  if p.name.endswith((".yml", ".yaml")))


def _table(file: str) -> dict[str, Any]:
    text = resources.files("mbrl_agents.hyperparams").joinpath(file).read_text()
    return yaml.safe_load(text) or {}


def _entries() -> list[Any]:
    """``(algo, yaml key, env id)`` for every entry of every shipped file."""
    out = []
    for name, spec in sorted(ALGOS.items()):
        if spec.hyperparams_file is None:
            continue
        table = _table(spec.hyperparams_file)
        for key in table:
            env_id = key
            if key == "default":
                env_id = next(e for e in DEFAULT_CANDIDATES if e not in table)
            out.append(pytest.param(name, key, env_id, id=f"{name}:{key}"))
    return out


def build(spec: AlgoSpec, env_id: str, raw: dict[str, Any]) -> Any:
    """The agent ``spec`` with hyper-parameters ``raw`` on ``env_id`` (an env spec ``ID@k=v``
    too), built like the trainer does."""
    from mbrl_agents.algos import parse_env_spec

    base, env_kwargs = parse_env_spec(env_id)
    env = gym.make(base, **env_kwargs)
    try:
        n_actions = int(np.prod(env.action_space.shape))
        kwargs, special = resolve_hyperparams(spec, raw, n_actions)
        assert set(special) <= {"n_timesteps", "n_envs", "normalize", "_auto"}, special
        if "normalize" in special:  # VecNormalize's arguments, which it must take
            from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

            VecNormalize(DummyVecEnv([lambda: gym.make(base, **env_kwargs)]), **special["normalize"])
        if "n_timesteps" in special:
            assert float(special["n_timesteps"]) > 0
        if "n_envs" in special:
            assert isinstance(special["n_envs"], int) and special["n_envs"] >= 1
        common = {"seed": 0, "verbose": 0, "device": "cpu"}
        if spec.takes_policy:
            return spec.cls(kwargs.pop("policy", "MlpPolicy"), env, **common, **kwargs)
        return spec.cls(env, **common, **kwargs)
    finally:
        env.close()


def test_every_shipped_file_belongs_to_a_registered_algo() -> None:
    used = {spec.hyperparams_file for spec in ALGOS.values()}
    assert _shipped_files(), "no hyper-parameter files found"
    assert set(_shipped_files()) <= used, f"files no algo reads: {set(_shipped_files()) - used}"
    for file in _shipped_files():
        table = _table(file)
        assert isinstance(table, dict) and all(isinstance(v, dict) for v in table.values()), file


@pytest.mark.parametrize("algo, key, env_id", _entries())
def test_shipped_entry_builds_its_agent(algo: str, key: str, env_id: str) -> None:
    if "BallPaddle" in env_id and not HAS_MUJOCO:
        pytest.skip("MuJoCo is not installed")
    from mbrl_agents.algos import parse_env_spec

    spec = get_algo(algo)
    raw = default_hyperparams(spec, *parse_env_spec(env_id))
    entry = dict(_table(spec.hyperparams_file or "")[key] or {})
    if key == "default" and algo in AUTO_ALGOS:  # an env without an entry: derived settings on top
        entry.update(auto_hyperparams(algo, env_id))
    assert raw == entry  # the entry we mean is the one used
    assert isinstance(build(spec, env_id, raw), spec.cls)


# --------------------------------------------------------------- the check above can fail
def test_an_unknown_key_fails_to_build() -> None:
    spec = get_algo("pets")
    with pytest.raises(HyperparameterError, match="no hyper-parameter 'horizn'"):
        build(spec, "mbrl/PendulumSwingUp-v0", {**default_hyperparams(spec, "mbrl/PendulumSwingUp-v0"),
                                                 "horizn": 40})


@pytest.mark.parametrize("algo, key, value", [
    ("pets", "horizon", "forty"),
    ("sac", "learning_rate", "fast"),
    ("ilqr", "max_iterations", [1, 2]),
])
def test_a_wrong_type_fails_to_build(algo: str, key: str, value: Any) -> None:
    spec = get_algo(algo)
    raw = {**default_hyperparams(spec, "mbrl/PendulumSwingUp-v0"), key: value}
    with pytest.raises((TypeError, ValueError, AssertionError)):  # SB3 checks some types with assert
        build(spec, "mbrl/PendulumSwingUp-v0", raw)


def test_env_specs_split_and_label_round_trip() -> None:
    from mbrl_agents.algos import env_label, parse_env_spec

    assert parse_env_spec("Pendulum-v1") == ("Pendulum-v1", {})
    env_id, kwargs = parse_env_spec("mbrl/BallPaddle-v0@reward_type=sparse,action_mode=joint_acc,"
                                    "acc_damping=0.5")
    assert env_id == "mbrl/BallPaddle-v0"
    assert kwargs == {"reward_type": "sparse", "action_mode": "joint_acc", "acc_damping": 0.5}
    label = env_label(env_id, kwargs)
    assert label == "mbrl/BallPaddle-v0@acc_damping=0.5,action_mode=joint_acc,reward_type=sparse"
    assert parse_env_spec(label) == (env_id, kwargs)
    assert env_label("Pendulum-v1", {}) == "Pendulum-v1"
    with pytest.raises(ValueError, match="expected key=value"):
        parse_env_spec("mbrl/BallPaddle-v0@joint_acc")


def test_variant_entries_match_the_env_kwargs() -> None:
    from mbrl_agents.algos import _table_entry

    table = {"E-v0": {"a": 0}, "E-v0@mode=x": {"a": 1}, "E-v0@mode=x,kind=s": {"a": 2},
             "F-v0@mode=x": {"a": 3}}
    assert _table_entry(table, "E-v0", {}) == {"a": 0}
    assert _table_entry(table, "E-v0", {"mode": "y"}) == {"a": 0}
    assert _table_entry(table, "E-v0", {"mode": "x"}) == {"a": 1}
    assert _table_entry(table, "E-v0", {"mode": "x", "kind": "s", "other": 1}) == {"a": 2}
    assert _table_entry(table, "F-v0", {}) is None
    assert _table_entry(table, "F-v0", {"mode": "x"}) == {"a": 3}
