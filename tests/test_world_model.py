"""The world model every agent shares: fit, reward, termination, alive flag, persistence."""

from __future__ import annotations

import io

import pytest
import torch

from envs.pendulum_swingup import dynamics as pendulum_dynamics
from envs.pendulum_swingup import reward as pendulum_reward
from mbrl_agents.agents.base import make_world_model
from mbrl_agents.models.data import Transitions
from mbrl_agents.models.ensemble import EnsembleConfig, GaussianEnsemble
from mbrl_agents.models.linear import LinearModel
from mbrl_agents.models.world_model import ExactDynamics, WorldModel, summarize_fit

F64 = torch.float64


def data(n: int = 300, seed: int = 0) -> Transitions:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 2, generator=g, dtype=F64) * 2 - 1
    act = torch.rand(n, 1, generator=g, dtype=F64) * 2 - 1
    nxt = obs + 0.1 * act
    return Transitions(obs, act, nxt, -(obs**2).sum(-1), nxt[:, 0] > 0.5)


def test_learns_reward_and_termination_and_round_trips_through_weights_only_load() -> None:
    d = data()
    cfg = EnsembleConfig(members=2, hidden=(16,), epochs=5, device="cpu")

    def build() -> WorldModel:
        return make_world_model(GaussianEnsemble(2, 1, cfg), 2, 1, None, None,
                                {"hidden": [16], "epochs": 30}, seed=1)

    wm = build()
    assert wm.known_reward is None and wm.known_termination is None and not wm.fitted
    assert not wm.has_termination  # nothing terminal seen yet
    metrics = wm.fit(d)
    assert {"holdout_nll", "holdout_rmse_delta_frac", "reward_holdout_rmse", "reward_epochs",
            "termination_accuracy"} <= set(metrics)
    assert not any(k.startswith("holdout_rmse_delta_frac_") for k in metrics)  # per-dim folded
    assert metrics["termination_accuracy"] > 0.9 and wm.has_termination and wm.fitted
    _, rew, done = wm.step(d.obs[:50], d.act[:50])
    assert rew.shape == (50,) and done.dtype == torch.bool

    copy = build()
    buf = io.BytesIO()
    torch.save(wm.state_dict(), buf)
    buf.seek(0)
    copy.load_state_dict(torch.load(buf, weights_only=True))
    assert copy.fitted and copy.has_termination
    assert copy.learned_termination is not None and wm.learned_termination is not None
    assert bool((copy.learned_termination(d.next_obs) == wm.learned_termination(d.next_obs)).all())
    torch.testing.assert_close(copy.reward(d.obs, d.act), wm.reward(d.obs, d.act))
    torch.testing.assert_close(copy.model.predict(d.obs, d.act)[0], wm.model.predict(d.obs, d.act)[0])


def test_the_alive_flag_zeroes_the_reward_after_a_termination() -> None:
    wm = WorldModel(LinearModel(), 1, 1, reward=lambda x, u: torch.ones(x.shape[:-1], dtype=x.dtype),
                    termination=lambda x: x[..., 0] > 1.0)
    assert wm.has_termination
    step = wm.with_termination(lambda x, u: x + u)
    x = wm.planning_state(torch.tensor([[0.0]], dtype=F64))
    assert x.shape == (1, 2) and float(x[0, 1]) == 1.0
    u = torch.tensor([[0.7]], dtype=F64)
    costs = []
    for _ in range(3):
        costs.append(float(wm.cost(x, u)))
        x = step(x, u)
    assert costs == [-1.0, -1.0, 0.0]  # 0 -> 0.7 -> 1.4 (terminal): the third step earns nothing
    assert float(x[0, 1]) == 0.0


def test_the_exact_world_model_is_the_env_s_functions() -> None:
    wm = WorldModel.exact(pendulum_dynamics, pendulum_reward, 2, 1)
    assert wm.fitted and isinstance(wm.model, ExactDynamics) and not wm.has_termination
    x = torch.tensor([[2.0, -1.0], [0.1, 0.3]], dtype=F64)
    u = torch.tensor([[0.5], [-1.0]], dtype=F64)
    mean, var = wm.model.predict(x, u)
    torch.testing.assert_close(mean, pendulum_dynamics(x, u))
    assert bool((var == 0).all())
    torch.testing.assert_close(wm.cost(x, u), -pendulum_reward(x, u))
    assert wm.fit(data()) == {}  # nothing to learn


def test_summarize_fit_folds_per_dim_metrics_into_their_mean() -> None:
    out = summarize_fit({"holdout_nll": 1.5, "z_var_0": 1.0, "z_var_1": 3.0, "epochs": 4})
    assert out == {"holdout_nll": 1.5, "z_var": 2.0, "epochs": 4.0}


def test_unknown_reward_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown reward setting"):
        make_world_model(LinearModel(), 2, 1, None, None, {"widths": [3]}, seed=0)
