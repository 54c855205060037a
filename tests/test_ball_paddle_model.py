"""The ball of mbrl/BallPaddle-v0 as known physics (envs.ball_paddle_model) and the structured
ensemble around it (mbrl_agents.models.structured), checked against MuJoCo's own steps."""

from __future__ import annotations

import io
import warnings
from functools import cache

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("mujoco")

import envs  # noqa: E402,F401  - registers mbrl/ ids
import envs.ball_paddle_model as bpm  # noqa: E402
from envs.ball_paddle import BALL_RADIUS, GRAVITY, PADDLE_RADIUS  # noqa: E402
from envs.ball_paddle_model import BallPaddleStructure  # noqa: E402
from envs.ball_paddle_scripted import ScriptedJuggler  # noqa: E402
from mbrl_agents.agents.forward_models import ensemble_config, ensemble_model  # noqa: E402
from mbrl_agents.models.data import Transitions  # noqa: E402
from mbrl_agents.models.structured import STRUCTURES, StructuredModel, make_structure  # noqa: E402

ENV_ID = "mbrl/BallPaddle-v0"


@cache
def _juggling(n: int = 1500, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Transitions of the scripted juggler with action noise (opspace_acc): flights and contacts."""
    env = gym.make(ENV_ID, action_mode="opspace_acc")
    juggler, rng = ScriptedJuggler(), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    sigma, rows = 0.1, []
    while len(rows) < n:
        act = np.clip(juggler.predict(obs)[0] + sigma * rng.standard_normal(3), -1, 1).astype(np.float32)
        nxt, rew, term, trunc, info = env.step(act)
        rows.append((obs, act, nxt, rew, term, info["bounces_step"]))
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
            sigma = float(rng.choice([0.05, 0.2, 0.5]))
    env.close()
    return tuple(np.array(c) for c in zip(*rows, strict=True))


def _transitions(arrays: tuple[np.ndarray, ...]) -> Transitions:
    obs, act, nxt, rew, term, _ = arrays
    f = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    return Transitions(f(obs), f(act), f(nxt), f(rew), torch.as_tensor(term))


def test_paddle_radius_is_the_xml_geometry() -> None:
    env = gym.make(ENV_ID).unwrapped
    assert env.model.geom_size[env.model.geom("paddle").id][0] == PADDLE_RADIUS
    assert env.model.geom_size[env.model.geom("ball").id][0] == BALL_RADIUS


def test_flight_is_exact_and_contacts_are_found() -> None:
    obs, _, nxt, _, _, bounces = _juggling()
    st = BallPaddleStructure()
    x, x1 = torch.as_tensor(obs), torch.as_tensor(nxt)
    ball, touch = st.ball_next(x, x1[:, 9:15])
    free = ~touch.numpy()
    # MuJoCo's semi-implicit Euler of a free ball, reproduced to rounding
    np.testing.assert_allclose(ball.numpy()[free], nxt[free, :9], atol=1e-9)
    # every counted bounce starts in a step the structure sees as a contact
    assert bounces.sum() > 30
    assert touch.numpy()[bounces > 0].all()
    # a ball in flight that the paddle never reaches has no contact (a mis-detection would show above)
    assert free.mean() > 0.8
    # the planners' shortcut (the contact model only near the paddle) changes nothing
    full, touch_full = st._step(x, x1[:, 9:15], st.restitution, st.contact_time, st.slip_removed)
    assert torch.equal(touch, touch_full)
    torch.testing.assert_close(ball, full, rtol=0, atol=1e-12)


def test_identified_contacts_predict_the_rebound() -> None:
    arrays = _juggling()
    obs, _, nxt, _, _, _ = arrays
    st = BallPaddleStructure(restitution=0.6, contact_time=0.004, slip_removed=0.1)  # a poor guess
    metrics = st.fit(_transitions(arrays))
    assert metrics["contacts"] > 30
    # the pair's spring-damper: e = 0.85 and pi / omega = 6.3 ms by design; the paddle gives way a little
    assert 0.8 <= st.restitution <= 0.92
    assert 5.0 <= metrics["contact_time_ms"] <= 8.0
    x, x1 = torch.as_tensor(obs), torch.as_tensor(nxt)
    ball, touch = st.ball_next(x, x1[:, 9:15])
    t = touch.numpy()
    err = ball.numpy()[t, 5] - nxt[t, 5]
    ballistic = (obs[t, 5] - GRAVITY * 0.02) - nxt[t, 5]  # what a model without contacts predicts
    rmse, rmse_ballistic = np.sqrt(np.mean(err**2)), np.sqrt(np.mean(ballistic**2))
    assert rmse < 0.2 and rmse < 0.1 * rmse_ballistic, (rmse, rmse_ballistic)
    assert metrics["ball_rmse_vel_contact"] == pytest.approx(
        float(np.sqrt(np.mean((ball.numpy()[t, 3:6] - nxt[t, 3:6]) ** 2))), rel=1e-9)
    # the noise is the spread of those residuals
    assert float(st.noise_contact[5]) == pytest.approx(float(np.std(err)), rel=1e-6)


def test_identification_recovers_known_parameters() -> None:
    obs, _, nxt, _, _, _ = _juggling()
    truth = BallPaddleStructure(restitution=0.7, contact_time=0.005, slip_removed=0.24)
    x, x1 = torch.as_tensor(obs), torch.as_tensor(nxt).clone()
    ball, _ = truth.ball_next(x, x1[:, 9:15])
    x1[:, :9] = ball  # data that follow the structure with these parameters exactly
    fitted = BallPaddleStructure()
    fitted.fit(Transitions(x, torch.zeros(len(x), 3, dtype=torch.float64), x1,
                           torch.zeros(len(x), dtype=torch.float64), torch.zeros(len(x), dtype=torch.bool)))
    assert fitted.restitution == pytest.approx(0.7, abs=1e-9)
    assert fitted.contact_time == pytest.approx(0.005, abs=1e-9)
    assert fitted.slip_removed == pytest.approx(0.24, abs=1e-9)


def _near_rows_reference(st: BallPaddleStructure, x: torch.Tensor,
                         p1: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The planners' path with the compiled kernel switched off (TorchScript on the near rows)."""
    saved = list(bpm._COMPILED)
    bpm._COMPILED[:] = [None]
    try:
        return st.ball_next(x, p1)
    finally:
        bpm._COMPILED[:] = saved


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_planner_step_equals_the_scripted_one(dtype: torch.dtype) -> None:
    obs, _, nxt, _, _, _ = _juggling()
    st = BallPaddleStructure()
    # copies: _juggling is cached
    x, p1 = torch.tensor(obs, dtype=dtype), torch.tensor(nxt[:, 9:15], dtype=dtype)
    x[:40, 2] = x[:40, 11] - 0.2  # balls far below the paddle: terminal, no contact model
    x = x[:1200].reshape(60, 20, 21)  # the planners' (population, particles, dims) layout
    p1 = p1[:1200].reshape(60, 20, 6)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ball, touch = st.ball_next(x, p1)
    if bpm._COMPILED == [None]:  # not a pass by comparing TorchScript with itself
        pytest.skip(f"torch.compile is not available here: {[str(w.message) for w in caught]}")
    ref_ball, ref_touch = _near_rows_reference(st, x, p1)
    assert bool(touch.any()) and not bool(touch.reshape(-1)[:40].any())
    assert torch.equal(touch, ref_touch)
    torch.testing.assert_close(ball, ref_ball, rtol=0, atol=1e-12 if dtype == torch.float64 else 1e-5)


def test_sample_is_complete_plus_the_ball_noise_on_either_path() -> None:
    obs, act, nxt, _, _, _ = _juggling()
    st = BallPaddleStructure()
    st.noise_flight = torch.full((9,), 0.01, dtype=torch.float64)
    st.noise_contact = torch.full((9,), 0.5, dtype=torch.float64)
    st._noise.clear()
    x = torch.tensor(obs[:600]).reshape(30, 20, 21)
    u = torch.tensor(act[:600]).reshape(30, 20, 3)
    learned = torch.tensor(nxt[:600, 9:]).reshape(30, 20, 12)
    mean, std = st.complete(x, u, learned)
    assert bool((std[..., 0] == 0.5).any()) and bool((std[..., 0] == 0.01).any())  # contacts and flight
    draw = st.sample(x, u, learned, torch.Generator().manual_seed(7))
    eps = torch.randn((30, 20, 9), generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    assert torch.equal(draw[..., 9:], learned)  # the learned dims as given
    torch.testing.assert_close(draw[..., :9], mean[..., :9] + std[..., :9] * eps, rtol=0, atol=1e-12)
    saved = list(bpm._COMPILED)
    bpm._COMPILED[:] = [None]  # the scripted path draws the same
    try:
        ref = st.sample(x, u, learned, torch.Generator().manual_seed(7))
    finally:
        bpm._COMPILED[:] = saved
    torch.testing.assert_close(draw, ref, rtol=0, atol=1e-12)


def test_compile_failure_falls_back_with_a_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    obs, _, nxt, _, _, _ = _juggling()
    st = BallPaddleStructure()
    x, p1 = torch.as_tensor(obs[:300]), torch.as_tensor(nxt[:300, 9:15])
    ref = _near_rows_reference(st, x, p1)

    def broken(*args: object) -> None:
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(bpm, "_COMPILED", [broken])
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        ball, touch = st.ball_next(x, p1)
    assert bpm._COMPILED == [None]  # the rest of the process stays on TorchScript
    assert torch.equal(ball, ref[0]) and torch.equal(touch, ref[1])
    # switched off by the environment variable, nothing is compiled
    monkeypatch.setattr(bpm, "_COMPILED", [])
    monkeypatch.setenv(bpm.COMPILE_ENV, "0")
    assert bpm._compiled() is None


def test_gradients_take_the_scripted_path(monkeypatch: pytest.MonkeyPatch) -> None:
    obs, _, nxt, _, _, bounces = _juggling()
    st = BallPaddleStructure()

    def not_for_gradients(*args: object) -> None:
        raise AssertionError("the compiled kernel was called on a tensor that requires grad")

    monkeypatch.setattr(bpm, "_COMPILED", [not_for_gradients])
    rows = np.flatnonzero(bounces > 0)[:20]
    x = torch.as_tensor(obs[rows]).requires_grad_(True)
    p1 = torch.as_tensor(nxt[rows, 9:15])
    ball, touch = st.ball_next(x, p1)
    assert bool(touch.all())
    (grad,) = torch.autograd.grad(ball[:, 5].sum(), x)
    assert torch.isfinite(grad).all() and float(grad[:, 5].abs().sum()) > 0  # vz after depends on vz before
    assert bpm._COMPILED == [not_for_gradients]  # not called, so no fallback either


def test_a_ball_beside_the_paddle_falls_through() -> None:
    st = BallPaddleStructure()
    x = torch.zeros(2, 21, dtype=torch.float64)
    x[:, 11] = 0.5  # the paddle top at z = 0.5, at rest
    x[:, 2] = 0.5 + BALL_RADIUS + 0.01  # the underside 1 cm above its plane, falling at 2 m/s
    x[:, 5] = -2.0
    x[1, 0] = PADDLE_RADIUS + 0.01  # the second ball is beside the paddle
    ball, touch = st.ball_next(x, x[:, 9:15])
    assert touch.tolist() == [True, False]
    assert float(ball[0, 5]) > 0 > float(ball[1, 5])  # rebounds over the paddle, falls on beside it
    assert float(ball[0, 5]) == pytest.approx(st.restitution * (2.0 + GRAVITY * 0.005), rel=0.05)


def test_structured_model_plans_and_round_trips() -> None:
    arrays = _juggling()
    data = _transitions(arrays)
    model = ensemble_model(21, 3, ensemble_config({"members": 2, "hidden": (16,), "epochs": 3}, 0, "cpu"),
                           "ball_paddle")
    assert isinstance(model, StructuredModel) and model.ensemble.n == 12
    metrics = model.fit(data)
    assert {"structure_restitution", "structure_contacts"} <= set(metrics) and "holdout_nll" in str(metrics)
    x, u = data.obs[:10].float(), data.act[:10].float()
    mean, var = model.predict(x, u)
    lm, lv = model.ensemble.predict(x[:, 9:], u)
    torch.testing.assert_close(mean[:, 9:], lm)
    torch.testing.assert_close(var[:, 9:], lv)
    torch.testing.assert_close(mean, model.structure.complete(x, u, lm)[0])
    assert torch.equal(model.predict_mean(x, u)[:, :9], model.structure.complete(
        x, u, model.ensemble.predict_mean(x[:, 9:], u))[0][:, :9])
    # planner batches: (B, K, n) particles, K a multiple of the elites
    xb, ub = x[:4, None].expand(4, 2, 21), u[:4, None].expand(4, 2, 3)
    g = torch.Generator().manual_seed(0)
    assert model.sample_particles(xb, ub, g).shape == (4, 2, 21)
    assert model.sample(x, u, g).shape == (10, 21)
    quiet = model.sample_particles(xb, ub, g, noise=False)
    torch.testing.assert_close(quiet[..., :9], model.structure.complete(
        xb, ub, model.ensemble.sample_particles(xb[..., 9:], ub, g, noise=False))[0][..., :9])
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    copy = ensemble_model(21, 3, ensemble_config({"members": 2, "hidden": (16,)}, 1, "cpu"), "ball_paddle")
    copy.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(copy.predict(x, u)[0], mean)
    assert copy.structure.restitution == model.structure.restitution  # type: ignore[attr-defined]


def test_bad_structures_are_clear_errors() -> None:
    assert "ball_paddle" in STRUCTURES
    with pytest.raises(ValueError, match="unknown model structure 'nope'; valid: ball_paddle"):
        make_structure("nope", 21, 3)
    with pytest.raises(ValueError, match="21-D observations"):
        make_structure("ball_paddle", 3, 1)


def test_pets_with_the_structure_learns_saves_and_loads(tmp_path: object) -> None:
    from mbrl_agents.agents import PETS

    agent = PETS(ENV_ID, structure="ball_paddle", horizon=4, population=16, iterations=1, particles=2,
                 ensemble={"members": 2, "hidden": (16,), "epochs": 2}, learning_starts=20, refit_every=30,
                 seed=0)
    agent.learn(40)
    assert isinstance(agent.policy.world_model.model, StructuredModel) and agent.policy.ready  # fitted at 30
    obs = agent.get_env().reset()  # type: ignore[union-attr]
    act, _ = agent.predict(obs, deterministic=True)
    path = f"{tmp_path}/pets_structured.zip"
    agent.save(path)
    loaded = PETS.load(path)
    assert isinstance(loaded.policy.world_model.model, StructuredModel)
    torch.testing.assert_close(loaded.policy.world_model.model.predict(torch.as_tensor(obs).float(),
                                                                       torch.as_tensor(act).float())[0],
                               agent.policy.world_model.model.predict(torch.as_tensor(obs).float(),
                                                                      torch.as_tensor(act).float())[0])
    with pytest.raises(ValueError, match="21-D observations"):
        PETS("Pendulum-v1", structure="ball_paddle")


def test_mbpo_branches_on_the_structured_model(tmp_path: object) -> None:
    from mbrl_agents.agents.mbpo import MBPO

    agent = MBPO(ENV_ID, structure="ball_paddle", learning_starts=30, model_train_freq=20, gradient_steps=1,
                 batch_size=16, rollouts_per_step=8, ensemble={"members": 2, "hidden": (16,), "epochs": 2},
                 policy_kwargs={"net_arch": [16, 16]}, seed=0)
    agent.learn(60)
    assert isinstance(agent.world_model.model, StructuredModel)
    assert agent.model_buffer.size() > 0  # branched on it
    path = f"{tmp_path}/mbpo_structured.zip"
    agent.save(path)
    assert isinstance(MBPO.load(path).world_model.model, StructuredModel)


def test_ilqr_plans_on_the_structured_model() -> None:
    from mbrl_agents.agents import ILQR

    agent = ILQR(ENV_ID, structure="ball_paddle", horizon=4, max_iterations=1, multi_start=1,
                 ensemble={"members": 2, "hidden": (16,), "epochs": 2}, learning_starts=20, refit_every=30,
                 seed=0)
    agent.learn(40)
    assert isinstance(agent.policy.world_model.model, StructuredModel) and agent.policy.ready  # fitted at 30
    act, _ = agent.predict(agent.get_env().reset(), deterministic=True)  # type: ignore[union-attr]
    assert act.shape == (1, 3) and np.isfinite(act).all()
    with pytest.raises(ValueError, match="a structure completes an ensemble"):
        ILQR(ENV_ID, structure="ball_paddle", model="gp")
