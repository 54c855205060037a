"""MBPO: the loop (model fits, branched rollouts, mixed batches), persistence without unpickling,
seeding, the learned-reward path and SB3 compatibility -- all on small budgets."""

from __future__ import annotations

import base64
import json
import math
import zipfile
from pathlib import Path
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import mbrl_agents  # noqa: F401  - registers the mbrl/ envs
from mbrl_agents.agents import MBPO, PlanningError
from mbrl_agents.agents.mbpo import MixedReplayBuffer
from mbrl_agents.algos import default_hyperparams, get_algo, resolve_hyperparams

#: A tiny MBPO: enough for every part of the loop to run a few times.
TINY: dict[str, Any] = {
    "learning_starts": 100, "gradient_steps": 1, "batch_size": 32, "rollouts_per_step": 20,
    "model_train_freq": 100, "ensemble": {"members": 3, "hidden": (32, 32), "epochs": 5, "batch_size": 64},
    "policy_kwargs": {"net_arch": [32, 32]},
}
OBS = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.5], [0.6, 0.8, -2.0], [0.0, -1.0, 4.0]], dtype=np.float32)


def _tiny(env: Any = "Pendulum-v1", seed: int = 0, **overrides: Any) -> MBPO:
    return MBPO(env, seed=seed, **{**TINY, **overrides})


@pytest.fixture(scope="module")
def trained() -> MBPO:
    model = _tiny(real_ratio=0.25)
    model.learn(300)
    return model


def test_learn_fits_model_fills_model_buffer_and_logs(trained: MBPO) -> None:
    # train runs at steps 101..300: 200 branchings of 20 one-step rollouts
    assert trained.world_model.fitted
    assert trained.model_buffer.size() == 200 * 20
    assert trained.model_fit_step == 201  # fits at 101 and 201 (every 100 steps)
    logged = trained.logger.name_to_value
    for key in ("model/train_loss", "model/holdout_nll", "model/holdout_mse", "model/fit_time_s"):
        assert key in logged and math.isfinite(logged[key]), key
    assert logged["rollout/model_buffer_size"] == 4000
    assert logged["rollout/model_nonfinite"] == 0
    assert logged["train/real_fraction"] == pytest.approx(8 / 32)
    buf = trained.model_buffer
    n = buf.size()
    for arr in (buf.observations, buf.next_observations, buf.actions, buf.rewards):
        assert np.isfinite(arr[:n]).all()
    assert np.abs(buf.actions[:n]).max() <= 1.0  # stored in SB3's [-1, 1] scaling
    # known reward of Pendulum-v1: the model transitions carry the exact reward of (obs, action)
    obs = torch.as_tensor(buf.observations[:50, 0], dtype=torch.float64)
    act = torch.as_tensor(2.0 * buf.actions[:50, 0], dtype=torch.float64)
    assert trained.world_model.known_reward is not None
    expected = trained.world_model.known_reward(obs, act).numpy()
    np.testing.assert_allclose(buf.rewards[:50, 0], expected, rtol=1e-5, atol=1e-5)


def test_mixed_batches_have_the_real_fraction(trained: MBPO) -> None:
    assert trained.replay_buffer is not None
    real, fake = trained.replay_buffer, trained.model_buffer
    mixed = MixedReplayBuffer(real, fake, 0.25)
    batch = mixed.sample(200)
    assert batch.observations.shape == (200, 3) and batch.rewards.shape == (200, 1)
    real_rows = {tuple(r) for r in real.observations[: real.size(), 0].tolist()}
    fake_rows = {tuple(r) for r in fake.observations[: fake.size(), 0].tolist()}
    rows = [tuple(r) for r in batch.observations.cpu().numpy().tolist()]
    assert all(r in real_rows for r in rows[:50])
    # model transitions start from real states; their *next* states are the model's
    fake_next = {tuple(r) for r in fake.next_observations[: fake.size(), 0].tolist()}
    real_next = {tuple(r) for r in real.next_observations[: real.size(), 0].tolist()}
    nxt = [tuple(r) for r in batch.next_observations.cpu().numpy().tolist()]
    assert all(r in real_next for r in nxt[:50]) and all(r in fake_next for r in nxt[50:])
    assert all(r in fake_rows for r in rows[50:])
    assert mixed.n_real(256) == 64
    empty = MixedReplayBuffer(real, type(fake)(10, fake.observation_space, fake.action_space), 0.05)
    assert empty.n_real(32) == 32  # nothing branched yet: all real


def test_save_load_same_actions_and_same_model(trained: MBPO, tmp_path: Path) -> None:
    trained.save(tmp_path / "mbpo")
    loaded = MBPO.load(tmp_path / "mbpo", env="Pendulum-v1")
    a0, _ = trained.predict(OBS, deterministic=True)
    a1, _ = loaded.predict(OBS, deterministic=True)
    np.testing.assert_array_equal(a0, a1)
    x = torch.as_tensor(OBS, dtype=torch.float64)
    u = torch.linspace(-2, 2, 4, dtype=torch.float64)[:, None]
    m0, v0 = trained.world_model.model.predict(x, u)
    m1, v1 = loaded.world_model.model.predict(x, u)
    torch.testing.assert_close(m0, m1, rtol=0, atol=0)
    torch.testing.assert_close(v0, v1, rtol=0, atol=0)
    assert loaded.rollouts_per_step == 20 and loaded.real_ratio == 0.25
    assert loaded.ensemble["hidden"] == [32, 32]
    # SAC keeps training after load (schedules, train_freq, buffers rebuilt from plain data)
    with pytest.warns(UserWarning, match="model fit skipped"):  # its replay buffer is empty (not saved)
        loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 340
    assert loaded.model_buffer.size() > 0
    # without an env: prediction only
    bare = MBPO.load(tmp_path / "mbpo.zip")
    np.testing.assert_array_equal(bare.predict(OBS, deterministic=True)[0], a0)


def test_save_load_restores_schedules_and_policy_classes(tmp_path: Path) -> None:
    model = _tiny(learning_rate=lambda p: 1e-3 * p,
                  policy_kwargs={"net_arch": [16, 16], "activation_fn": torch.nn.Tanh})
    model.learn(120)
    model.save(tmp_path / "m")
    raw = json.loads(zipfile.ZipFile(tmp_path / "m.zip").read("data"))
    assert ":serialized:" in raw["learning_rate"] and ":serialized:" in raw["policy_kwargs"]
    loaded = MBPO.load(tmp_path / "m", env="Pendulum-v1")
    assert loaded.policy_kwargs["activation_fn"] is torch.nn.Tanh
    assert loaded.lr_schedule(0.5) == pytest.approx(5e-4)
    np.testing.assert_array_equal(model.predict(OBS, deterministic=True)[0],
                                  loaded.predict(OBS, deterministic=True)[0])
    with pytest.raises(ValueError, match="not plain data"):
        _tiny(policy_kwargs={"net_arch": [8], "features_extractor_kwargs": {"f": object()}})


def test_adam_is_fused_by_default_and_plain_on_request(tmp_path: Path) -> None:
    def fused(model: MBPO) -> list[bool | None]:
        return [opt.param_groups[0]["fused"] for opt in (model.actor.optimizer, model.critic.optimizer)]

    model = _tiny(device="cpu")
    assert fused(model) == [True, True]
    model.learn(110)  # updates run through the fused kernel
    model.save(tmp_path / "m")
    assert fused(MBPO.load(tmp_path / "m", env="Pendulum-v1", device="cpu")) == [True, True]
    plain_adam = _tiny(device="cpu", policy_kwargs={"net_arch": [32, 32], "optimizer_kwargs": {}})
    assert fused(plain_adam) == [None, None]
    other = _tiny(device="cpu", policy_kwargs={"net_arch": [32, 32], "optimizer_class": torch.optim.RMSprop})
    assert "fused" not in other.policy_kwargs.get("optimizer_kwargs", {})


class _Evil:
    """Creates a file when unpickled."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (Path.touch, (Path(self.path),))


def test_load_never_executes_pickled_code(trained: MBPO, tmp_path: Path) -> None:
    trained.save(tmp_path / "clean")
    marker = tmp_path / "pwned"
    payload = {":type:": "<class 'function'>",
               ":serialized:": base64.b64encode(cloudpickle.dumps(_Evil(str(marker)))).decode()}
    with zipfile.ZipFile(tmp_path / "clean.zip") as src, zipfile.ZipFile(tmp_path / "evil.zip", "w") as dst:
        for item in src.infolist():
            content = src.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                for key in ("lr_schedule", "policy_kwargs", "learning_rate", "observation_space",
                            "policy_class", "train_freq"):
                    data[key] = payload
                data["evil"] = payload
                content = json.dumps(data).encode()
            dst.writestr(item, content)
    loaded = MBPO.load(tmp_path / "evil.zip", env="Pendulum-v1")
    assert not marker.exists()
    np.testing.assert_array_equal(loaded.predict(OBS, deterministic=True)[0],
                                  trained.predict(OBS, deterministic=True)[0])
    assert loaded.evil is None  # type: ignore[attr-defined]
    # the payload is live: unpickling it would have created the file
    cloudpickle.loads(base64.b64decode(payload[":serialized:"]))
    assert marker.exists()


def test_load_rejects_files_of_other_agents(tmp_path: Path) -> None:
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}).save(tmp_path / "sac")
    with pytest.raises(ValueError, match="spaces_spec"):
        MBPO.load(tmp_path / "sac.zip")


def test_same_seed_same_actions() -> None:
    a = _tiny(seed=3).learn(160)  # SB3 seeds the global RNGs at construction: construct, learn, repeat
    b = _tiny(seed=3).learn(160)
    np.testing.assert_array_equal(a.predict(OBS, deterministic=True)[0],
                                  b.predict(OBS, deterministic=True)[0])
    n = a.model_buffer.size()
    assert n == b.model_buffer.size() > 0
    np.testing.assert_array_equal(a.model_buffer.next_observations[:n], b.model_buffer.next_observations[:n])


def test_learned_reward_on_env_without_known_reward() -> None:
    model = _tiny("MountainCarContinuous-v0", reward={"hidden": [16], "epochs": 20})
    wm = model.world_model
    assert wm.known_reward is None and wm.learned_reward is not None
    model.learn(220)
    logged = model.logger.name_to_value
    assert math.isfinite(logged["model/reward_holdout_rmse"])
    n = model.model_buffer.size()
    assert n == 120 * 20
    rewards = model.model_buffer.rewards[:n, 0]
    assert np.isfinite(rewards).all() and rewards.std() > 0
    # the newest stored rewards (branched after the last fit) are the learned model's
    obs = torch.as_tensor(model.model_buffer.observations[n - 20:n, 0], dtype=torch.float64)
    act = torch.as_tensor(model.model_buffer.actions[n - 20:n, 0], dtype=torch.float64)  # box is [-1, 1]
    nxt = torch.as_tensor(model.model_buffer.next_observations[n - 20:n, 0], dtype=torch.float64)
    with torch.no_grad():
        predicted = wm.learned_reward.reward(obs, act, nxt).numpy()
    np.testing.assert_allclose(rewards[n - 20:], predicted, rtol=1e-5, atol=1e-6)


def test_evaluate_policy_works(trained: MBPO) -> None:
    env = Monitor(gym.make("Pendulum-v1"))
    mean, _ = evaluate_policy(trained, env, n_eval_episodes=2, deterministic=True)
    assert math.isfinite(float(mean)) and -2000 < float(mean) <= 0


def test_non_finite_predictions_are_dropped_or_raise(trained: MBPO, monkeypatch: pytest.MonkeyPatch) -> None:
    wm = trained.world_model
    real_sample = wm.model.sample

    def half_nan(x: torch.Tensor, u: torch.Tensor, generator: Any = None) -> torch.Tensor:
        out = real_sample(x, u, generator)
        out[::2] = float("nan")
        return out

    before, dropped = trained.model_buffer.size(), trained.model_nonfinite
    monkeypatch.setattr(wm.model, "sample", half_nan)
    stored = trained.branch(10)
    assert stored == 5 and trained.model_nonfinite == dropped + 5
    assert trained.model_buffer.size() == before + 5
    assert np.isfinite(trained.model_buffer.next_observations[: trained.model_buffer.size()]).all()
    monkeypatch.setattr(wm.model, "sample", lambda x, u, generator=None: torch.full_like(x, float("inf")))
    with pytest.raises(PlanningError, match="non-finite"):
        trained.branch(10)


def test_rollout_length_schedule_and_termination() -> None:
    model = _tiny(rollout_length=[100, 200, 1, 3], rollouts_per_step=10)
    model.num_timesteps = 50
    assert model.current_rollout_length() == 1
    model.num_timesteps = 150
    assert model.current_rollout_length() == 2
    model.num_timesteps = 1000
    assert model.current_rollout_length() == 3
    assert model.model_buffer.buffer_size == 10 * 3 * 1000
    model.learn(110)  # k = 1 .. 2 while training
    assert model.model_buffer.size() > 0
    # predicted terminations end rollouts: a k-step branch of all-terminal steps stores N rows
    model.num_timesteps = 1000
    model.world_model.known_termination = lambda obs: torch.ones(obs.shape[:-1], dtype=torch.bool)
    before = model.model_buffer.size()
    assert model.branch(7) == 7
    assert model.model_buffer.dones[before:before + 7, 0].tolist() == [1.0] * 7


@pytest.mark.parametrize("bad", [{"real_ratio": 1.5}, {"rollouts_per_step": 0}, {"n_steps": 3},
                                 {"rollout_length": [0, 10, 1]}, {"rollout_length": 0},
                                 {"ensemble": {"hiden": [8]}}])
def test_rejects_bad_settings(bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        _tiny(**bad)


def test_replay_buffer_save_load_and_refit(trained: MBPO, tmp_path: Path) -> None:
    trained.save(tmp_path / "m")
    trained.save_replay_buffer(tmp_path / "rb")
    loaded = MBPO.load(tmp_path / "m", env="Pendulum-v1")
    loaded.load_replay_buffer(tmp_path / "rb")
    assert loaded.replay_buffer is not None and trained.replay_buffer is not None
    assert loaded.replay_buffer.size() == trained.replay_buffer.size() == 300
    metrics = loaded.fit_model()
    assert math.isfinite(metrics["holdout_nll"])


def test_registered_with_shipped_hyperparams() -> None:
    spec = get_algo("mbpo")
    assert spec.cls is MBPO and not spec.takes_policy
    for env_id in ("mbrl/PendulumSwingUp-v0", "Pendulum-v1", "MountainCarContinuous-v0"):
        raw = default_hyperparams(spec, env_id)
        kwargs, _ = resolve_hyperparams(spec, raw, n_actions=1)
        assert "policy" in kwargs
    tuned = default_hyperparams(spec, "mbrl/PendulumSwingUp-v0")
    assert {"gradient_steps", "rollouts_per_step", "real_ratio", "ensemble"} <= set(tuned)
