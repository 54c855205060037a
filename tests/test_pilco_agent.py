"""The PILCO agent beyond SB3's contract (``test_agents_contract.py`` covers that): its tasks, its
loop, what it logs, and one clear error per bad input."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_scalar_tags
from gymnasium import spaces
from torch import Tensor

import envs  # noqa: F401
from mbrl_agents.agents.base import buffer_transitions
from mbrl_agents.agents.pilco import (
    MIN_POLICY_SCALE,
    PENDULUM_V1_START_PIECES,
    PILCO,
    PILCO_TASKS,
    PILCODynamics,
    StartMixture,
    TrialLimit,
    _task_for,
)
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.gp import GPConfig
from mbrl_agents.models.pilco import features

TINY: dict[str, Any] = {"horizon": 5, "n_basis": 5, "max_evaluations": 4, "restarts": 1,
                        "time_budget_s": 600.0}


@pytest.mark.parametrize("env_id", PILCO_TASKS)
def test_shipped_tasks_map_observations_to_states_and_cost_the_tip(env_id: str) -> None:
    """The task's state is the env's (angles recovered), and its cost is PILCO's tip cost: 0 upright."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    task = _task_for(env_id, dict(env.spec.kwargs))
    assert task is not None
    x = task.state_from_obs(torch.as_tensor(obs, dtype=torch.float64)[None])[0]
    state = torch.as_tensor(np.asarray(env.unwrapped.state), dtype=torch.float64)
    wrapped = torch.remainder(state - x + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(wrapped, torch.zeros_like(wrapped), atol=1e-6, rtol=0)  # float32 observations
    upright = torch.zeros(task.state_dim, dtype=torch.float64)
    assert float(task.cost(features(upright[None], task.angle_dims))[0]) == pytest.approx(0.0, abs=1e-12)
    hanging = upright.clone()
    hanging[task.angle_dims[0]] = math.pi
    assert float(task.cost(features(hanging[None], task.angle_dims))[0]) > 0.99


def test_cartpole_task_cost_is_the_envs_reward() -> None:
    """On the cart-pole PILCO's cost is exactly minus the env's reward (same tip distance, width)."""
    from envs.cartpole_swingup import reward

    task = _task_for("mbrl/CartPoleSwingUp-v0", {})
    assert task is not None
    x = torch.randn(200, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2
    torch.testing.assert_close(task.cost(features(x, task.angle_dims)), -reward(x, torch.zeros(200, 1)))


def test_learns_episodically_logs_and_keeps_the_cost_history(tmp_path: Path) -> None:
    agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=0, tensorboard_log=str(tmp_path), **TINY)
    agent.learn(120, tb_log_name="pilco", log_interval=1)  # 1 random episode, 2 optimised ones
    assert agent.policy.ready and agent._n_updates == 3
    assert len(agent.cost_history) == 2
    for row in agent.cost_history:
        assert row["states"] == 6 and 0 <= row["predicted_cost"] <= 6 and 0 <= row["realised_cost"] <= 6
    search = agent.policy.last_search
    assert search["evaluations"] <= 4 and search["optimisation_s"] > 0
    assert_scalar_tags(tmp_path, ("pilco/expected_cost", "pilco/optimisation_s", "pilco/evaluations",
                                  "pilco/predicted_cost", "pilco/realised_cost", "model/log_ml_after",
                                  "model/snr_max", "model/fit_time_s"))


def test_trial_limit_truncates_and_resets_only_the_envs_that_reach_it() -> None:
    """Sub-envs end at ``steps`` as a truncation (terminal observation, episode info) and start
    afresh; an episode that the env itself ends sooner resets the count."""
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("Pendulum-v1", n_envs=2, seed=0, env_kwargs={"max_episode_steps": 3})
    with pytest.raises(ValueError, match="trial_steps"):
        TrialLimit(venv, 0)
    limited = TrialLimit(make_vec_env("mbrl/PendulumSwingUp-v0", n_envs=2, seed=0), 4)
    limited.reset()
    ends = []
    for t in range(1, 10):
        obs, rewards, dones, infos = limited.step(np.zeros((2, 1), dtype=np.float32))
        if dones.any():
            assert dones.all()
            ends.append(t)
            for i in range(2):
                assert infos[i]["TimeLimit.truncated"] and infos[i]["episode"]["l"] == 4
                assert infos[i]["terminal_observation"].shape == (3,)
                assert not np.array_equal(infos[i]["terminal_observation"], obs[i])  # obs is the new start
    assert ends == [4, 8]
    shorter = TrialLimit(venv, 5)
    shorter.reset()
    ends = [t for t in range(1, 8) if shorter.step(np.zeros((2, 1), dtype=np.float32))[2].all()]
    assert ends == [3, 6]  # the env's own limit, and the trial count restarts with it


def test_trials_shorter_than_the_episodes_give_more_optimisations(tmp_path: Path) -> None:
    """``trial_steps``: 60 steps of a 200-step env are 1 random and 2 optimised trials of 20."""
    agent = PILCO("mbrl/PendulumSwingUp-v0", seed=0, trial_steps=20, **TINY)
    agent.learn(60)
    assert agent._episode_num == 3 and agent._n_updates == 3 and len(agent.cost_history) == 2
    assert agent.policy.ready
    assert isinstance(agent.get_env(), TrialLimit)
    starts = agent._buffer_starts(60).nonzero().flatten().tolist()
    assert starts == [0, 20, 40]
    agent.save(tmp_path / "pilco")
    loaded = PILCO.load(tmp_path / "pilco", env="mbrl/PendulumSwingUp-v0")
    assert loaded.trial_steps == 20
    loaded.learn(20, reset_num_timesteps=False)  # wrapped on learn: one more trial, one more update
    assert isinstance(loaded.get_env(), TrialLimit) and loaded._episode_num == 4
    with pytest.raises(ValueError, match="trial_steps"):
        PILCO("mbrl/PendulumSwingUp-v0", trial_steps=0)


def test_trials_beside_an_eval_callback_raise_no_env_type_warning() -> None:
    """SB3's EvalCallback warns when the training and eval VecEnvs differ in type; the trials'
    wrapper differs on purpose, so that one warning is silenced (and only with trials)."""
    import warnings

    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env

    for trial_steps in (20, None):
        agent = PILCO("mbrl/PendulumSwingUp-v0", seed=0, trial_steps=trial_steps, **TINY)
        callback = EvalCallback(make_vec_env("mbrl/PendulumSwingUp-v0", n_envs=1, seed=1), eval_freq=10**6)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            agent.learn(5, callback=callback)
        same_type = [w for w in caught if "not of the same type" in str(w.message)]
        assert not same_type, [str(w.message) for w in same_type]
    # the filter is scoped to PILCO's setup: SB3's own check still fires elsewhere
    wrapped = PILCO(TrialLimit(make_vec_env("mbrl/PendulumSwingUp-v0", n_envs=1), 20), seed=0, **TINY)
    with pytest.warns(UserWarning, match="not of the same type"):
        EvalCallback(make_vec_env("mbrl/PendulumSwingUp-v0", n_envs=1), eval_freq=10).init_callback(wrapped)


def test_fresh_starts_run_only_on_what_the_current_search_leaves(monkeypatch: pytest.MonkeyPatch) -> None:
    """The current policy's search may use the whole budget; fresh random policies are searched
    from only on the evaluations it left (an even share each), and the best policy is kept."""
    agent = PILCO("mbrl/PendulumSwingUp-v0", seed=0, trial_steps=20, **{**TINY, "max_evaluations": 10,
                                                                          "restarts": 2})
    agent.learn(20)
    assert agent.replay_buffer is not None and isinstance(agent.action_space, spaces.Box)
    data = buffer_transitions(agent.replay_buffer, agent.action_space)
    starts = agent._buffer_starts(len(data))
    policy = agent.policy
    calls: list[tuple[int, int, Tensor]] = []

    def fake_search(uses: list[int], values: list[float]) -> Any:
        def search(mu0: Tensor, S0: Tensor, w0: Tensor, state: Any, budget_end: float,
                   eval_cap: int) -> float:
            calls.append((state.evaluations, eval_cap, policy.controller.targets.detach().clone()))
            state.evaluations = min(eval_cap, state.evaluations + uses[len(calls) - 1])
            return values[len(calls) - 1]
        return search

    # the first search uses every evaluation: no fresh start
    monkeypatch.setattr(policy, "_lbfgs", fake_search([10], [5.0]))
    out = policy.improve(data, starts)
    assert [(c[0], c[1]) for c in calls] == [(0, 10)] and out["starts"] == 1 and out["restart_best"] == 0
    # it stops after 4: the two fresh starts share the 6 left (3 each); the second one wins
    calls.clear()
    monkeypatch.setattr(policy, "_lbfgs", fake_search([4, 3, 3], [5.0, 4.0, 6.0]))
    out = policy.improve(data, starts)
    assert [(c[0], c[1]) for c in calls] == [(0, 10), (4, 7), (7, 10)]
    assert out["starts"] == 3 and out["restart_best"] == 1 and out["first_start_cost"] == 5.0
    assert not torch.equal(calls[0][2], calls[1][2]) and not torch.equal(calls[1][2], calls[2][2])  # fresh
    assert torch.equal(policy.controller.targets.detach(), calls[1][2])  # the winner is kept
    # one evaluation left for two fresh starts: the first gets none, so neither runs
    calls.clear()
    monkeypatch.setattr(policy, "_lbfgs", fake_search([9], [5.0]))
    assert policy.improve(data, starts)["starts"] == 1 and len(calls) == 1


def test_a_fresh_rbf_policy_is_not_narrower_than_the_floor() -> None:
    """Length-scales start at the visited features' spread, but never below MIN_POLICY_SCALE: the
    swing-up pendulum's random episode barely moves, and the spread of its cos(phi) is 0.002."""
    agent = PILCO("mbrl/PendulumSwingUp-v0", seed=0, trial_steps=20, **TINY)
    agent.learn(20)
    assert agent.replay_buffer is not None and isinstance(agent.action_space, spaces.Box)
    data = buffer_transitions(agent.replay_buffer, agent.action_space)
    spread = features(agent.policy.task.state_from_obs(data.obs.double()), (0,)).std(0)
    assert float(spread.min()) < 0.01  # the narrow episode this guards against
    wide = Transitions(data.obs * torch.tensor([1.0, 1.0, 40.0]), data.act, data.next_obs, data.reward,
                       data.terminated)  # phi_dot 40 times as spread out
    for d in (data, wide):
        agent.policy._initialise(d, torch.Generator().manual_seed(0))
        scales = agent.policy.controller.log_lengthscales.detach().exp()[0]
        f = features(agent.policy.task.state_from_obs(d.obs.double()), (0,))
        want = f.std(0).clamp_min(MIN_POLICY_SCALE)
        torch.testing.assert_close(scales, want)
    assert float(scales[0]) > 2 * MIN_POLICY_SCALE  # a wide feature keeps its own spread


def test_the_policy_acts_inside_the_box_and_is_deterministic() -> None:
    agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=1, **TINY)
    agent.learn(40)
    obs = np.random.default_rng(0).normal(size=(50, 4)) * 3
    a1, _ = agent.predict(obs)
    a2, _ = agent.predict(obs)
    np.testing.assert_array_equal(a1, a2)
    assert np.all(np.abs(a1) <= 10.0) and np.std(a1) > 0


def test_optimisation_lowers_the_expected_cost() -> None:
    agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=0, **{**TINY, "max_evaluations": 15, "restarts": 0})
    agent.learn(40)
    search = agent.policy.last_search
    data = buffer_transitions(agent.replay_buffer, agent.action_space)
    agent.policy._initialise(data, torch.Generator().manual_seed(123))  # a fresh random policy
    mu0, S0, w0 = agent.policy.start_distribution(data, agent._buffer_starts(len(data)))
    with torch.no_grad():
        fresh = float(agent.policy.trajectory_cost(mu0, S0, w0)[0].sum())
    assert search["expected_cost"] < fresh - 0.01


def test_the_gp_noise_is_kept_above_the_snr_cap() -> None:
    """A noise-free simulator drives the GP's noise to the floor without the cap (PILCO's hypCurb)."""
    agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=0, **TINY)
    agent.learn(40)
    gp = agent.policy.dynamics.gp
    snr = gp.signal_var.sqrt() / gp.noise_var.sqrt()
    assert float(snr.max()) < 600.0


def test_pendulum_v1_searches_over_its_whole_start_box() -> None:
    """Pendulum-v1 starts anywhere on the circle: its task's p(x0) is a mixture with the start box's
    mean and covariance, theta ~ U(-pi, pi), theta_dot ~ U(-1, 1)."""
    agent = PILCO("Pendulum-v1", seed=0, **TINY)
    mixture = agent.policy.task.start_mixture
    assert mixture is not None and len(mixture.weights) == math.prod(PENDULUM_V1_START_PIECES)
    means, covs, w = mixture.tensors()
    mean = w @ means
    cov = (w[:, None, None] * (covs + (means - mean)[:, :, None] * (means - mean)[:, None, :])).sum(0)
    torch.testing.assert_close(mean, torch.zeros(2, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(cov, torch.diag(torch.tensor([math.pi**2 / 3, 1 / 3], dtype=torch.float64)))
    # Monte Carlo: the env's own starts have those moments (and the mixture is what the search uses)
    env = gym.make("Pendulum-v1")

    def start(seed: int) -> np.ndarray:
        env.reset(seed=seed)
        return np.array(env.unwrapped.state)  # type: ignore[attr-defined]  # [theta, theta_dot]

    x0 = torch.tensor(np.stack([start(i) for i in range(4000)]), dtype=torch.float64)
    assert torch.allclose(x0.mean(0), mean, atol=0.06) and torch.allclose(torch.cov(x0.T), cov, atol=0.08)
    z = torch.zeros(2, 3, dtype=torch.float64)  # the data does not enter a task's mixture
    data = Transitions(z, z[:, :1], z, z[:, 0], torch.zeros(2, dtype=torch.bool))
    mu0, S0, w0 = agent.policy.start_distribution(data, torch.ones(2, dtype=torch.bool))
    assert mu0.shape == (len(mixture.weights), 2) and S0.shape == (len(mixture.weights), 2, 2)
    torch.testing.assert_close(w0, w)


def test_start_mixture_from_a_uniform_box_and_its_checks() -> None:
    m = StartMixture.uniform((0.0, -1.0, 5.0), (2.0, 1.0, 6.0), (2, 3, 1))
    assert len(m.weights) == 6 and m.state_dim == 3
    assert m.means[0] == pytest.approx((0.5, -2 / 3, 5.5))
    assert m.stds[0] == pytest.approx((1 / 12**0.5, (2 / 3) / 12**0.5, 12**-0.5))
    with pytest.raises(ValueError, match="low < high"):
        StartMixture.uniform((0.0,), (0.0,))
    with pytest.raises(ValueError, match="sum to 1"):
        StartMixture(((0.0,), (1.0,)), ((1.0,), (1.0,)), (0.5, 0.6))
    with pytest.raises(ValueError, match="stds > 0"):
        StartMixture(((0.0,),), ((0.0,),), (1.0,))
    with pytest.raises(ValueError, match="state dims"):
        PILCO("Pendulum-v1", seed=0, task={"start_low": [0.0], "start_high": [1.0]}, **TINY)
    with pytest.raises(ValueError, match="go together"):
        PILCO("Pendulum-v1", seed=0, task={"start_low": [0.0, 0.0]}, **TINY)
    # a box from the task settings, and a Gaussian override drops the shipped mixture
    agent = PILCO("Pendulum-v1", seed=0, task={"start_low": [2.0, -0.5], "start_high": [4.0, 0.5],
                                                "start_pieces": [4, 1]}, **TINY)
    assert agent.policy.task.start_mixture == StartMixture.uniform((2.0, -0.5), (4.0, 0.5), (4, 1))
    gaussian = PILCO("Pendulum-v1", seed=0, task={"start_mean": [math.pi, 0.0], "start_std": [0.1, 0.1]},
                     **TINY)
    assert gaussian.policy.task.start_mixture is None


def test_start_distribution_from_the_data_when_the_task_has_none() -> None:
    agent = PILCO("Pendulum-v1", seed=0, task={"start_mean": None, "start_std": None}, **TINY)
    env = agent.get_env()
    data = Transitions(torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, 1, dtype=torch.float64),
                       torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, dtype=torch.float64),
                       torch.zeros(4, dtype=torch.bool))
    obs = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, 0.0], [-1.0, 0.0, -0.5], [0.0, 1.0, 0.3]],
                       dtype=torch.float64)
    data = Transitions(obs, data.act, obs, data.reward, data.terminated)
    mean, cov, weights = agent.policy.start_distribution(data, torch.tensor([True, False, True, False]))
    torch.testing.assert_close(mean, torch.tensor([[math.pi / 2, 0.0]], dtype=torch.float64))
    assert weights.tolist() == [1.0]
    assert env is not None and float(cov[0, 0, 0]) == pytest.approx(float(torch.tensor([0.0, math.pi]).var()))


class _Unbounded(gym.Env[np.ndarray, np.ndarray]):
    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float64)
    action_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        return np.zeros(2), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(2), 0.0, False, False, {}


class _ImageObs(_Unbounded):
    observation_space = spaces.Box(0, 255, (8, 8, 3), np.uint8)  # type: ignore[assignment]
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        return np.zeros((8, 8, 3), np.uint8), {}


def test_bad_inputs_give_one_clear_error_each() -> None:
    with pytest.raises(ValueError, match="continuous Box action space"):
        PILCO("CartPole-v1", task={"cost": {"matrix": [[1, 0, 0, 0]], "target": [0], "width": 1}})
    with pytest.raises(ValueError, match="flat Box observation space"):
        PILCO(_ImageObs(), task={"cost": {"matrix": [[1]], "target": [0], "width": 1}})
    with pytest.raises(ValueError, match="finite bounds"):
        PILCO(_Unbounded(), task={"cost": {"matrix": [[1, 0]], "target": [0], "width": 1}})
    with pytest.raises(ValueError, match="saturating cost"):
        PILCO("mbrl/LinearQuadratic-v0")
    with pytest.raises(ValueError, match="unknown PILCO task"):
        PILCO("mbrl/CartPoleSwingUp-v0", task={"costs": 1})
    with pytest.raises(ValueError, match="columns"):
        PILCO("mbrl/CartPoleSwingUp-v0", task={"cost": {"matrix": [[1, 0]], "target": [0], "width": 1}})
    with pytest.raises(ValueError, match="controller"):
        PILCO("mbrl/CartPoleSwingUp-v0", controller="mlp")
    with pytest.raises(ValueError, match="n_random"):
        PILCO("mbrl/CartPoleSwingUp-v0", n_random=0)
    # NaNs in the data: the transitions refuse them, naming the column; so does the GP itself
    obs = torch.zeros(5, 4, dtype=torch.float64)
    obs[2, 1] = float("nan")
    with pytest.raises(DataError, match=r"non-finite values .* obs\[:, 1\]"):
        Transitions(obs, torch.zeros(5, 1, dtype=torch.float64), torch.zeros(5, 4, dtype=torch.float64),
                    torch.zeros(5, dtype=torch.float64), torch.zeros(5, dtype=torch.bool))
    task = _task_for("mbrl/CartPoleSwingUp-v0", {})
    assert task is not None
    model = PILCODynamics(task, 1, GPConfig(max_snr=500.0))
    with pytest.raises(DataError, match="non-finite"):
        model.gp.fit(torch.cat((obs, torch.zeros(5, 2, dtype=torch.float64)), 1),
                     torch.zeros(5, 4, dtype=torch.float64))


def test_a_custom_task_on_an_env_without_a_shipped_one() -> None:
    """LQ system: the cost on the raw state (no angles), start from the data."""
    env = gym.make("mbrl/LinearQuadratic-v0")
    n = env.observation_space.shape[0]
    agent = PILCO(env, seed=0, controller="linear", n_random=1,
                  task={"cost": {"matrix": np.eye(n).tolist(), "target": [0.0] * n, "width": 3.0}},
                  **{k: v for k, v in TINY.items() if k != "n_basis"})
    steps = env.spec.max_episode_steps
    agent.learn(2 * steps)
    assert agent.policy.ready and np.isfinite(agent.policy.last_search["expected_cost"])
