"""Automatic settings for envs without a YAML entry, and the warm-started refits they use."""

from __future__ import annotations

import time
from dataclasses import asdict

import gymnasium as gym
import pytest
import torch

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from mbrl_agents.algos import default_hyperparams, get_algo
from mbrl_agents.autoconfig import auto_hyperparams, env_facts
from mbrl_agents.models.data import Transitions
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.training import ConfigError, TrainConfig, prepare


def test_facts_are_read_from_the_env() -> None:
    facts = env_facts("InvertedDoublePendulum-v5")
    assert (facts.obs_dim, facts.act_dim, facts.dt, facts.episode_steps) == (9, 1, 0.05, 1000)
    assert facts.terminates is True and facts.bounded_actions
    assert env_facts("Reacher-v5").terminates is False and env_facts("Reacher-v5").dt == pytest.approx(0.02)
    assert env_facts("mbrl/PendulumSwingUp-v0").dt == pytest.approx(0.05)  # from render_fps
    assert env_facts("MountainCarContinuous-v0").terminates is None  # not known either way


def test_the_rules() -> None:
    idp = auto_hyperparams("pets", "InvertedDoublePendulum-v5")
    assert idp["horizon"] == 15 and idp["population"] == 100 and idp["refit_every"] == 250
    assert idp["planner_config"] == {"beta": 0.0}  # terminates: short look-ahead, white noise
    assert idp["learning_starts"] == 200
    assert idp["ensemble"]["hidden"] == [64, 64, 64] and idp["ensemble"]["warm_start"]
    cheetah = auto_hyperparams("pets", "HalfCheetah-v5")
    assert cheetah["population"] == 200 and cheetah["ensemble"]["hidden"] == [128] * 3
    reacher = auto_hyperparams("pets", "Reacher-v5")
    assert reacher["horizon"] == 40 and reacher["refit_every"] == 50  # 2 s is 100 steps: capped
    assert "planner_config" not in reacher and reacher["learning_starts"] == 50  # half of 50, floored
    short = auto_hyperparams("pets", gym.make("Reacher-v5", max_episode_steps=20))
    assert short["horizon"] == 20  # never longer than an episode
    mbpo = auto_hyperparams("mbpo", "InvertedDoublePendulum-v5")
    assert mbpo["rollout_length"][-1] == 5 and mbpo["model_train_freq"] == 250


def test_envs_with_an_entry_keep_it_and_others_get_derived_settings() -> None:
    pets = get_algo("pets")
    assert "_auto" not in default_hyperparams(pets, "mbrl/PendulumSwingUp-v0")
    derived = default_hyperparams(pets, "Pusher-v5")
    assert derived["_auto"]["obs_dim"] == 23
    reacher = default_hyperparams(pets, "Reacher-v5")  # an entry of its own (a per-env setting)
    assert "_auto" not in reacher and reacher["planner_config"] == {"init_std": 0.1}
    # the env's kwargs reach the facts (HalfCheetah with x in the observation has 18 dims)
    cheetah = default_hyperparams(pets, "HalfCheetah-v5",
                                  {"exclude_current_positions_from_observation": False})
    assert cheetah["_auto"]["obs_dim"] == 18
    assert "_auto" not in default_hyperparams(get_algo("sac"), "Reacher-v5")
    # pets-auto: the derived settings even where an entry exists (to measure them against it)
    auto = default_hyperparams(get_algo("pets-auto"), "mbrl/PendulumSwingUp-v0")
    assert auto["horizon"] == 40 and auto["population"] == 100 and auto["_auto"]["dt"] == pytest.approx(0.05)
    assert auto["learning_starts"] == 100


def test_train_builds_the_agent_from_derived_settings() -> None:
    run = prepare(TrainConfig(algo="pets", env="Pusher-v5", total_timesteps=10))
    assert run.model.policy.horizon == 40
    assert run.resolved["resolved_hyperparams"]["_auto"]["dt"] == pytest.approx(0.05)
    assert run.model.policy.ensemble.config.warm_start


def test_unsupported_spaces_get_one_clear_error() -> None:
    with pytest.raises(ValueError, match="flat Box observation and a Box action"):
        env_facts("CartPole-v1")
    with pytest.raises(ConfigError, match="Discrete action space|Box"):
        prepare(TrainConfig(algo="pets", env="CartPole-v1", total_timesteps=10))


def _data(n: int, seed: int) -> Transitions:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1
    u = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1
    nxt = x + 0.1 * torch.sin(3 * x) + 0.2 * u
    return Transitions(x, u, nxt, torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.bool))


def test_a_warm_started_refit_continues_and_is_bounded() -> None:
    cfg = dict(members=2, hidden=(32, 32), batch_size=32, epochs=60, patience=60, device="cpu")
    warm = GaussianEnsemble(3, 1, EnsembleConfig(**cfg, warm_start=True, warm_steps=50,
                                                  cold_refit_growth=2.5))
    cold = GaussianEnsemble(3, 1, EnsembleConfig(**cfg))
    first = warm.fit(_data(600, 0))
    cold.fit(_data(600, 0))
    assert first["epochs"] == 60
    more = _data(1200, 1)
    t0 = time.perf_counter()
    again = warm.fit(more)
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cold_again = cold.fit(more)
    cold_s = time.perf_counter() - t0
    assert again["epochs"] <= 2 and cold_again["epochs"] == 60  # 50 steps: 1.5 passes over 1,080
    assert warm_s < cold_s
    # it continued from the first fit: far better than 3 epochs from scratch
    scratch = GaussianEnsemble(3, 1, EnsembleConfig(**{**cfg, "epochs": 2}))
    assert again["holdout_mse"] < 0.7 * scratch.fit(more)["holdout_mse"]


def test_the_stable_split_keeps_old_transitions_on_their_side() -> None:
    small, large = _data(300, 0), _data(300, 0)
    grown = Transitions(*(torch.cat((a, b)) for a, b in zip(
        (small.obs, small.act, small.next_obs, small.reward, small.terminated),
        (large.obs, large.act, 2 * large.next_obs, large.reward, large.terminated), strict=True)))
    _, held_small = small.split_stable(0.1, seed=3)
    _, held_grown = grown.split_stable(0.1, seed=3)
    n_small = len(held_small)
    assert 10 < n_small < 60
    torch.testing.assert_close(held_grown.next_obs[:n_small], held_small.next_obs)  # the same, first
    assert len(held_grown) > n_small


def test_warm_refits_start_over_when_the_data_have_doubled() -> None:
    cfg = EnsembleConfig(members=2, hidden=(16,), batch_size=32, epochs=8, patience=8, warm_start=True,
                         warm_steps=3, device="cpu")
    ens = GaussianEnsemble(3, 1, cfg)
    epochs = [ens.fit(_data(n, 0))["epochs"] for n in (100, 150, 199, 200, 300)]
    assert epochs == [8, 1, 1, 8, 1]  # cold at 100, warm below 200, cold at 200 (= 2 x 100), warm
    late = GaussianEnsemble(3, 1, EnsembleConfig(**{**asdict(cfg), "hidden": (16,), "warm_after": 150}))
    assert [late.fit(_data(n, 0))["epochs"] for n in (100, 120, 150)] == [8, 8, 1]
    copy = GaussianEnsemble(3, 1, cfg)
    copy.load_state_dict(ens.state_dict())
    assert copy.fit(_data(399, 0))["epochs"] == 1 and copy.fit(_data(400, 0))["epochs"] == 8
