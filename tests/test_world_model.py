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
                                {"hidden": [16], "epochs": 200}, seed=1)

    wm = build()
    assert wm.known_reward is None and wm.known_termination is None and not wm.fitted
    assert not wm.has_termination  # nothing terminal seen yet
    metrics = wm.fit(d)
    assert {"holdout_nll", "holdout_rmse_delta_frac", "reward_holdout_rmse", "reward_steps",
            "termination_recall", "termination_precision", "termination_mean_p"} <= set(metrics)
    assert not any(k.startswith("holdout_rmse_delta_frac_") for k in metrics)  # per-dim folded
    assert metrics["termination_recall"] > 0.8 and wm.has_termination and wm.fitted
    assert wm.reward_needs_next and wm.final_cost is not None
    _, rew, done = wm.step(d.obs[:50], d.act[:50])
    assert rew.shape == (50,) and done.dtype == torch.bool

    copy = build()
    buf = io.BytesIO()
    torch.save(wm.state_dict(), buf)
    buf.seek(0)
    copy.load_state_dict(torch.load(buf, weights_only=True))
    assert copy.fitted and copy.has_termination
    args = (d.obs, d.act, d.next_obs)
    for a, b in zip(copy.outcome(*args), wm.outcome(*args), strict=True):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(copy.model.predict(d.obs, d.act)[0], wm.model.predict(d.obs, d.act)[0])


def test_the_alive_flag_zeroes_the_reward_after_a_termination() -> None:
    wm = WorldModel(LinearModel(), 1, 1, reward=lambda x, u: torch.ones(x.shape[:-1], dtype=x.dtype),
                    termination=lambda x: x[..., 0] > 1.0)
    assert wm.has_termination
    step = wm.planning_step(lambda x, u: x + u)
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


def test_a_transition_reward_is_carried_in_the_plan_and_summed_exactly() -> None:
    """r(x, u, x') = x'_0: the slot holds each step's reward, cost + final cost sum all of them."""
    wm = WorldModel(LinearModel(), 1, 1, transition_reward=lambda x, u, n: n[..., 0],
                    termination=lambda n: n[..., 0] > 2.5)
    assert wm.reward_needs_next and wm.has_termination and wm.final_cost is not None
    step = wm.planning_step(lambda x, u: x + u)
    x = wm.planning_state(torch.tensor([[0.0]], dtype=F64))
    assert x.tolist() == [[0.0, 1.0, 0.0]]  # state, alive, reward of the step into it
    u = torch.tensor([[1.0]], dtype=F64)
    total = 0.0
    for _ in range(4):
        total += float(wm.cost(x, u))
        x = step(x, u)
    total += float(wm.final_cost(x))
    # next states 1, 2, 3 (terminal: earns its reward, then nothing), 4 (after the end: 0)
    assert total == -(1.0 + 2.0 + 3.0)


def test_exact_functions_of_the_wrong_shape_or_dtype_are_refused() -> None:
    with pytest.raises(ValueError, match=r"reward_fn\(obs, action, next_obs\) must return one floating"):
        WorldModel(LinearModel(), 2, 1, transition_reward=lambda x, u, n: n)  # (..., d), not (...)
    with pytest.raises(ValueError, match="termination_fn"):
        WorldModel(LinearModel(), 2, 1, transition_reward=lambda x, u, n: n[..., 0],
                   termination=lambda n: n[..., 0])  # float, not bool
    with pytest.raises(ValueError, match=r"reward\(obs, action\)"):
        WorldModel(LinearModel(), 2, 1, reward=lambda x, u: x.sum())


def test_mujoco_tasks_get_their_exact_functions_and_users_can_override_them() -> None:
    wm = make_world_model(LinearModel(), 9, 1, "InvertedDoublePendulum-v5", {}, None, seed=0)
    assert wm.transition_reward is not None and wm.known_termination is not None and wm.learned is None
    cheetah = make_world_model(LinearModel(), 17, 6, "HalfCheetah-v5", {}, None, seed=0)
    assert cheetah.transition_reward is None and cheetah.learned_reward is not None  # x is not observed
    assert not cheetah.learn_termination and not cheetah.has_termination  # never terminates: known
    exact = make_world_model(LinearModel(), 18, 6, "HalfCheetah-v5",
                             {"exclude_current_positions_from_observation": False}, None, seed=0)
    assert exact.transition_reward is not None and exact.learned is None
    mine = make_world_model(LinearModel(), 17, 6, "HalfCheetah-v5", {}, None, seed=0,
                            reward_fn=lambda x, u, n: n[..., 8])
    assert mine.learned is None and float(mine.reward(torch.zeros(1, 17), torch.zeros(1, 6),
                                                      torch.ones(1, 17))) == 1.0


def test_no_termination_seen_means_alive_and_it_is_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    d = data()
    never = Transitions(d.obs, d.act, d.next_obs, d.reward, torch.zeros_like(d.terminated))
    wm = make_world_model(LinearModel(), 2, 1, None, None, {"hidden": [8], "epochs": 3}, seed=0)
    with caplog.at_level("INFO", logger="mbrl_agents.models.world_model"):
        wm.fit(never)
        wm.fit(never)
    assert not wm.has_termination
    assert sum("plans treat every state as alive" in r.message for r in caplog.records) == 1
    assert wm.step(d.obs[:4], d.act[:4])[2].tolist() == [False] * 4


def test_planned_states_stay_near_the_data() -> None:
    """A model that extrapolates wildly (x' = 10 x) is clipped into the widened box of its data."""
    d = data()
    wm = WorldModel(LinearModel(), 2, 1, reward=lambda x, u: -(x**2).sum(-1))
    wm.fit(d)
    assert wm.bounds is not None
    seen = torch.cat((d.obs, d.next_obs))
    low, high = seen.min(0).values, seen.max(0).values
    torch.testing.assert_close(wm.bounds[0], low - (high - low))
    step = wm.planning_step(lambda x, u: 10.0 * x)
    x = torch.tensor([[0.9, -0.9]], dtype=F64)
    for _ in range(5):
        x = step(x, torch.zeros(1, 1, dtype=F64))
    torch.testing.assert_close(x[0], torch.stack((wm.bounds[1][0], wm.bounds[0][1])))
    copy = WorldModel(LinearModel(), 2, 1, reward=lambda x, u: -(x**2).sum(-1))
    copy.load_state_dict(wm.state_dict())
    assert copy.bounds is not None and torch.equal(copy.bounds[0], wm.bounds[0])
