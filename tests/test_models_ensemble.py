"""The probabilistic ensemble: accuracy and calibration on the pendulum, batching, sampling modes."""

from __future__ import annotations

import dataclasses
import io
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

import mbrl_agents  # noqa: F401  - registers mbrl/ envs
from envs.pendulum_swingup import observation
from mbrl_agents.control.derivatives import linearize
from mbrl_agents.models import DataError, EnsembleConfig, ForwardModel, GaussianEnsemble, Transitions

F64 = torch.float64
# small and fast; batch 64 gives ~1,700 steps in 60 epochs on 1,800 training transitions
SMALL = EnsembleConfig(members=3, hidden=(64, 64), epochs=60, batch_size=64, patience=10, angle_dims=(0,))
TINY = EnsembleConfig(members=3, hidden=(16, 16), epochs=4, batch_size=64, angle_dims=(0,), seed=3)


def _collect(steps: int, seed: int = 0, episode_len: int = 100) -> Transitions:
    """Random torques on ``obs="angle"``; every episode starts from a uniformly random state."""
    env = gym.make("mbrl/PendulumSwingUp-v0", obs="angle")
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    obs_l, act_l, nxt_l = [], [], []
    while len(obs_l) < steps:
        env.reset()
        env.unwrapped.state = np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-8.0, 8.0)])
        obs = observation(env.unwrapped.state, "angle").astype(np.float32)
        for _ in range(min(episode_len, steps - len(obs_l))):
            a = env.action_space.sample().astype(np.float32)
            nxt, _, _, _, _ = env.step(a)
            obs_l.append(obs), act_l.append(a), nxt_l.append(nxt)
            obs = nxt
    N = len(obs_l)
    return Transitions(np.array(obs_l, dtype=np.float64), np.array(act_l, dtype=np.float64),
                       np.array(nxt_l, dtype=np.float64), np.zeros(N), np.zeros(N, dtype=bool))


@pytest.fixture(scope="module")
def data() -> Transitions:
    return _collect(2000)


@pytest.fixture(scope="module")
def fitted(data: Transitions) -> tuple[GaussianEnsemble, dict[str, float]]:
    model = GaussianEnsemble(2, 1, SMALL)
    return model, model.fit(data)


@pytest.fixture(scope="module")
def tiny(data: Transitions) -> GaussianEnsemble:
    model = GaussianEnsemble(2, 1, TINY)
    model.fit(data.index(torch.arange(400)))
    return model


def test_one_step_accuracy_on_the_pendulum(fitted: tuple[GaussianEnsemble, dict[str, float]]) -> None:
    model, metrics = fitted
    assert isinstance(model, ForwardModel)
    assert 1 <= metrics["epochs"] <= 60 and metrics["n_holdout"] == 200
    for i in range(2):
        # held out: RMSE under 2 % of the std of the *delta* x' - x (much stricter than of x' itself)
        assert metrics[f"holdout_rmse_delta_frac_{i}"] < 0.02, metrics
        assert metrics[f"holdout_rmse_frac_{i}"] < 0.02, metrics
    # and on fresh transitions from other random states
    fresh = _collect(500, seed=11)
    mean, _ = model.predict(fresh.obs, fresh.act)
    t = model.transform
    rmse = t.delta(mean, fresh.next_obs).pow(2).mean(0).sqrt()
    delta_std = t.delta(fresh.obs, fresh.next_obs).std(0)
    assert bool((rmse / delta_std < 0.02).all()), rmse / delta_std


def test_calibration_on_the_noise_free_pendulum(fitted: tuple[GaussianEnsemble, dict[str, float]]) -> None:
    # deterministic data: without the held-out variance recalibration the z-score variance is
    # ~0.04 (the variance heads stay far wider than the residuals); with it, fresh data lands near 1
    model, _ = fitted
    fresh = _collect(500, seed=12)
    mean, var = model.predict(fresh.obs, fresh.act)
    z_var = (model.transform.delta(mean, fresh.next_obs) / var.sqrt()).var(0)
    assert bool(((z_var > 0.5) & (z_var < 2.0)).all()), z_var
    raw = GaussianEnsemble(2, 1, dataclasses.replace(SMALL, recalibrate=False))
    raw.load_state_dict({**model.state_dict(), "var_scale": torch.ones(2)})
    mean, var = raw.predict(fresh.obs, fresh.act)
    assert bool(((raw.transform.delta(mean, fresh.next_obs) / var.sqrt()).var(0) < 0.5).all())


def test_calibration_under_process_noise(data: Transitions) -> None:
    # the pendulum is deterministic: add Gaussian noise (5 % of each delta's std) to x' so that the
    # aleatoric variance has a true value; z-scores of held-out x' should then have variance ~ 1
    t = GaussianEnsemble(2, 1, SMALL).transform
    std = 0.05 * t.delta(data.obs, data.next_obs).std(0)
    g = torch.Generator().manual_seed(7)
    noisy = data.next_obs + std * torch.randn(data.next_obs.shape, generator=g, dtype=F64)
    model = GaussianEnsemble(2, 1, SMALL)
    metrics = model.fit(Transitions(data.obs, data.act, noisy, data.reward, data.terminated))
    for i in range(2):
        assert 0.5 <= metrics[f"holdout_z_var_{i}"] <= 2.0, metrics
    fresh = _collect(500, seed=12)
    nxt = fresh.next_obs + std * torch.randn(fresh.next_obs.shape, generator=g, dtype=F64)
    mean, var = model.predict(fresh.obs, fresh.act)
    z = model.transform.delta(mean, nxt) / var.sqrt()
    assert bool(((z.var(0) >= 0.5) & (z.var(0) <= 2.0)).all()), z.var(0)


def test_members_are_one_batched_op(tiny: GaussianEnsemble) -> None:
    x, u = torch.randn(7, 2, dtype=F64), torch.randn(7, 1, dtype=F64)
    means, vars_ = tiny.predict_members(x, u)
    assert means.shape == vars_.shape == (3, 7, 2)
    net, t = tiny.net, tiny.transform
    z = t.inputs(x, u).float()
    for e in range(3):
        h = z
        for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            h = h @ w[e] + b[e, 0]
            if i < len(net.weights) - 1:
                h = F.silu(h)
        mu, lv = h[:, :2], h[:, 2:]
        hi, lo = net.max_logvar[e, 0], net.min_logvar[e, 0]
        lv = lo + F.softplus(hi - F.softplus(hi - lv) - lo)
        m_e, v_e = t.next_state(x, mu.double(), lv.exp().double() * tiny.var_scale)  # + recalibration
        torch.testing.assert_close(means[e], m_e, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(vars_[e], v_e, rtol=1e-5, atol=1e-12)
    mean, epi, alea = tiny.predict_decomposed(x, u)
    el = tiny.elites
    torch.testing.assert_close(mean, means[el].mean(0))
    torch.testing.assert_close(epi, means[el].var(0, unbiased=False))
    torch.testing.assert_close(tiny.predict(x, u)[1], epi + alea)


def test_same_seed_same_model(data: Transitions, tiny: GaussianEnsemble) -> None:
    other = GaussianEnsemble(2, 1, TINY)
    m1 = other.fit(data.index(torch.arange(400)))
    x, u = data.obs[:50], data.act[:50]
    assert torch.equal(other.predict(x, u)[0], tiny.predict(x, u)[0])
    assert torch.equal(other.predict(x, u)[1], tiny.predict(x, u)[1])
    assert m1["epochs"] == 4
    s1 = tiny.sample(x, u, torch.Generator().manual_seed(0))
    s2 = other.sample(x, u, torch.Generator().manual_seed(0))
    assert torch.equal(s1, s2)


def test_shapes_and_gradients(tiny: GaussianEnsemble) -> None:
    P, B = 4, 5
    x = torch.randn(P, B, 2, dtype=F64, requires_grad=True)
    u = torch.randn(B, 1, dtype=F64, requires_grad=True)  # broadcast over particles
    mean, var = tiny.predict(x, u)
    assert mean.shape == var.shape == (P, B, 2) and mean.dtype == F64
    assert tiny.predict_members(x, u)[0].shape == (3, P, B, 2)
    assert tiny.predict(x[0], u)[0].shape == (B, 2)
    assert tiny.sample(x, u, torch.Generator().manual_seed(0)).shape == (P, B, 2)
    gx, gu = torch.autograd.grad(mean[..., 1].sum(), (x, u))
    assert gx.shape == x.shape and gu.shape == u.shape
    assert bool(torch.isfinite(gx).all()) and float(gu.abs().min()) > 0
    # the gradient is the derivative: central differences (float32 network, hence the tolerance)
    x0, u0 = torch.tensor([0.3, -1.0], dtype=F64), torch.tensor([0.5], dtype=F64)
    jac = torch.autograd.functional.jacobian(lambda a, b: tiny.predict(a, b)[0], (x0, u0))
    h = 1e-2
    for k in range(2):
        e = torch.zeros(2, dtype=F64)
        e[k] = h
        fd = (tiny.predict(x0 + e, u0)[0] - tiny.predict(x0 - e, u0)[0]) / (2 * h)
        torch.testing.assert_close(jac[0][:, k], fd, rtol=2e-2, atol=2e-3)


def test_sampling_modes(tiny: GaussianEnsemble) -> None:
    P, B = 6, 4
    x, u = torch.randn(P, B, 2, dtype=F64), torch.randn(P, B, 1, dtype=F64)
    means, vars_ = tiny.predict_members(x, u)
    # TS-infinity: every particle keeps its member, call after call (and for other inputs)
    ts_inf = GaussianEnsemble(2, 1, TINY)
    ts_inf.load_state_dict(tiny.state_dict())
    ts_inf.config = dataclasses.replace(ts_inf.config, propagation="tsinf")
    with pytest.raises(RuntimeError, match="assign_members"):
        ts_inf.sample(x, u)
    pm = ts_inf.assign_members(P, torch.Generator().manual_seed(1))
    assert pm.shape == (P,) and set(pm.tolist()) <= set(tiny.elites.tolist())
    for seed, (xx, uu) in enumerate(((x, u), (x + 0.1, u - 0.2))):
        mm, vv = tiny.predict_members(xx, uu)
        s = ts_inf.sample(xx, uu, torch.Generator().manual_seed(seed))
        eps = torch.randn(P, B, 2, generator=torch.Generator().manual_seed(seed), dtype=F64)
        expect = mm[pm, torch.arange(P)] + vv[pm, torch.arange(P)].sqrt() * eps
        torch.testing.assert_close(s, expect, rtol=1e-5, atol=1e-6)
    # an explicit member_idx overrides the stored assignments
    idx = torch.tensor([2, 0, 1, 1, 0, 2])
    s = ts_inf.sample(x, u, torch.Generator().manual_seed(3), member_idx=idx)
    eps = torch.randn(P, B, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    torch.testing.assert_close(s, means[idx, torch.arange(P)] + vars_[idx, torch.arange(P)].sqrt() * eps,
                               rtol=1e-5, atol=1e-6)
    # TS1: a random elite per row and call
    g = torch.Generator().manual_seed(4)
    s = tiny.sample(x, u, torch.Generator().manual_seed(4))
    pick = tiny.elites[torch.randint(len(tiny.elites), (P, B), generator=g)]
    eps = torch.randn(P, B, 2, generator=g, dtype=F64)
    rows = means.permute(1, 2, 0, 3)[torch.arange(P)[:, None], torch.arange(B), pick]
    sd = vars_.permute(1, 2, 0, 3)[torch.arange(P)[:, None], torch.arange(B), pick].sqrt()
    torch.testing.assert_close(s, rows + sd * eps, rtol=1e-5, atol=1e-6)
    assert not torch.equal(s, tiny.sample(x, u, torch.Generator().manual_seed(5)))
    # mean: the moment-matched Gaussian
    ts_inf.config = dataclasses.replace(ts_inf.config, propagation="mean")
    mean, var = tiny.predict(x, u)
    s = ts_inf.sample(x, u, torch.Generator().manual_seed(6))
    eps = torch.randn(P, B, 2, generator=torch.Generator().manual_seed(6), dtype=F64)
    torch.testing.assert_close(s, mean + var.sqrt() * eps)


def test_state_dict_round_trip(tiny: GaussianEnsemble) -> None:
    buf = io.BytesIO()
    torch.save(tiny.state_dict(), buf)
    buf.seek(0)
    other = GaussianEnsemble(2, 1, EnsembleConfig(members=2, hidden=(8,), device="cpu"))  # replaced
    other.load_state_dict(torch.load(buf, weights_only=False))
    x, u = torch.randn(9, 2, dtype=F64), torch.randn(9, 1, dtype=F64)
    for a, b in zip(tiny.predict(x, u), other.predict(x, u), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(tiny.elites, other.elites) and other.config == tiny.config
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    assert torch.equal(tiny.sample(x, u, g1), other.sample(x, u, g2))


def test_bad_input(data: Transitions) -> None:
    obs = data.obs[:50].clone()
    obs[3, 1] = float("nan")
    with pytest.raises(DataError, match=r"non-finite.*obs\[:, 1\]"):
        Transitions(obs, data.act[:50], data.next_obs[:50], data.reward[:50], data.terminated[:50])
    model = GaussianEnsemble(2, 1, TINY)
    with pytest.raises(DataError, match="held-out split"):
        model.fit(data.index(torch.arange(4)))
    with pytest.raises(DataError, match="n = 2"):
        GaussianEnsemble(3, 1, TINY).fit(data)
    with pytest.raises(RuntimeError, match="not fitted"):
        model.predict(data.obs[:2], data.act[:2])
    with pytest.raises(ValueError, match="propagation"):
        EnsembleConfig(propagation="ts2")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_elites"):
        EnsembleConfig(members=3, num_elites=4)


def test_sample_particles_is_tsinf_by_reshape(tiny: GaussianEnsemble) -> None:
    """Particle j follows member j mod E: equal to the general path with those member indices."""
    E = tiny.members
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 3, 2 * E, 2, generator=g, dtype=torch.float64)
    u = torch.randn(4, 3, 2 * E, 1, generator=g, dtype=torch.float64)
    fast = tiny.sample_particles(x, u, noise=False)
    members = torch.arange(2 * E) % E
    mean, _ = tiny._predict_rows(x, u, members.expand(4, 3, 2 * E))
    torch.testing.assert_close(fast, mean)
    assert fast.dtype == torch.float64 and fast.shape == x.shape
    noisy = tiny.sample_particles(x, u, torch.Generator().manual_seed(1))
    assert not torch.equal(noisy, fast) and torch.isfinite(noisy).all()
    assert E > 1
    with pytest.raises(ValueError, match="multiple"):
        tiny.sample_particles(x[..., :1, :], u[..., :1, :])


def test_predict_mean_equals_predict(tiny: GaussianEnsemble) -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.randn(5, 7, 2, generator=g, dtype=torch.float64, requires_grad=True)
    u = torch.randn(5, 7, 1, generator=g, dtype=torch.float64)
    fast = tiny.predict_mean(x, u)
    torch.testing.assert_close(fast, tiny.predict(x, u)[0])
    (gf,) = torch.autograd.grad(fast.sum(), x)
    (gp,) = torch.autograd.grad(tiny.predict(x, u)[0].sum(), x)
    torch.testing.assert_close(gf, gp)
    saved = tiny.elites
    try:
        tiny.elites = saved[:2]
        torch.testing.assert_close(tiny.predict_mean(x, u), tiny.predict(x, u)[0])
    finally:
        tiny.elites = saved


@pytest.mark.parametrize("activation", ["silu", "relu", "tanh", "elu"])
def test_mean_function_jacobians_match_autograd_of_predict(data: Transitions, activation: str) -> None:
    """The forward-mode Jacobians of the bound mean equal reverse-mode ones of ``predict``'s mean.

    An angle dim (sin/cos features) and a plain one; float64 network (exact) and float32
    (the iLQR agent's, to float32 rounding); the model is trained so the Jacobians are not ~I.
    """
    cfg = dataclasses.replace(TINY, activation=activation, epochs=20, hidden=(16, 16, 16))
    model = GaussianEnsemble(2, 1, cfg)
    model.fit(data.index(torch.arange(600)))
    g = torch.Generator().manual_seed(5)
    x = torch.randn(3, 4, 2, generator=g, dtype=F64) * torch.tensor([2.0, 4.0], dtype=F64)
    u = 2.0 * torch.randn(3, 4, 1, generator=g, dtype=F64)
    xr, ur = x.clone().requires_grad_(True), u.clone().requires_grad_(True)
    mean = model.predict(xr, ur)[0]
    rows = [torch.autograd.grad(mean[..., i].sum(), (xr, ur), retain_graph=True) for i in range(2)]
    A_ref = torch.stack([r[0] for r in rows], dim=-2)  # (3, 4, n, n): row i = d mean_i / dx
    B_ref = torch.stack([r[1] for r in rows], dim=-2)
    assert float((A_ref - torch.eye(2, dtype=F64)).abs().max()) > 0.05  # a non-trivial model
    for net_dtype in (F64, torch.float32):  # predict's network runs in float32: equal to its rounding
        f = model.mean_function(F64, torch.device("cpu"), net_dtype)
        torch.testing.assert_close(f(x, u), mean.detach(), rtol=1e-5, atol=1e-5)
        A, B = f.jacobians(x, u)
        assert A.dtype == F64 and A.shape == (3, 4, 2, 2) and B.shape == (3, 4, 2, 1)
        torch.testing.assert_close(A, A_ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(B, B_ref, rtol=1e-5, atol=1e-5)
        # linearize() uses them; in float64 they equal its reverse pass through the plain function
        lin = linearize(f, x, u)
        ref = linearize(lambda a, b, f=f: f(a, b), x, u)
        tol = 1e-12 if net_dtype == F64 else 1e-5
        torch.testing.assert_close(lin.A, ref.A, rtol=tol, atol=tol)
        torch.testing.assert_close(lin.B, ref.B, rtol=tol, atol=tol)


def test_sample_particles_noise_is_the_members_aleatoric_std(tiny: GaussianEnsemble) -> None:
    """With noise: exactly mean + sqrt(var) * eps of the member's prediction, eps from the generator."""
    E = tiny.members
    g = torch.Generator().manual_seed(3)
    x = torch.randn(6, 2 * E, 2, generator=g, dtype=torch.float64)
    u = torch.randn(6, 2 * E, 1, generator=g, dtype=torch.float64)
    noisy = tiny.sample_particles(x, u, torch.Generator().manual_seed(4))
    eps = torch.randn(noisy.shape, generator=torch.Generator().manual_seed(4), dtype=noisy.dtype)
    mean, var = tiny._predict_rows(x, u, (torch.arange(2 * E) % E).expand(6, 2 * E))
    torch.testing.assert_close(noisy, mean + var.sqrt() * eps)


def test_folded_weights_follow_refits_and_in_place_updates(tiny: GaussianEnsemble) -> None:
    """The cached folded copy is rebuilt when a weight changes in place or the elites change."""
    x = torch.randn(4, 2, dtype=torch.float64)
    u = torch.randn(4, 1, dtype=torch.float64)
    before = tiny.predict_mean(x, u)
    with torch.no_grad():
        tiny.net.weights[-1].mul_(1.5)  # as an optimiser step would
    try:
        after = tiny.predict_mean(x, u)
        assert not torch.allclose(before, after)
        torch.testing.assert_close(after, tiny.predict(x, u)[0])
    finally:
        with torch.no_grad():
            tiny.net.weights[-1].div_(1.5)
    torch.testing.assert_close(tiny.predict_mean(x, u), before)


def test_bfloat16_planning_rounds_only_the_change_and_follows_refits(data: Transitions) -> None:
    """``planning_dtype="bfloat16"``: the particles' predicted change within 2 % of float32's (the
    state itself exact), the same noise draws, and new bfloat16 copies after a refit."""
    cfg = dataclasses.replace(TINY, epochs=20, hidden=(32, 32, 32), planning_dtype="bfloat16")
    model = GaussianEnsemble(2, 1, cfg)
    model.fit(data.index(torch.arange(600)))
    E = model.members
    g = torch.Generator().manual_seed(6)
    x = torch.randn(50, 2 * E, 2, generator=g, dtype=F64) * torch.tensor([2.0, 4.0], dtype=F64)
    u = 2.0 * torch.randn(50, 2 * E, 1, generator=g, dtype=F64)
    f32 = dataclasses.replace(cfg, planning_dtype="float32")

    def both(noise: bool) -> tuple[Tensor, Tensor]:
        out = []
        for c in (f32, cfg):
            model.config = c
            out.append(model.sample_particles(x, u, torch.Generator().manual_seed(7), noise=noise))
        return out[0], out[1]

    for noise in (False, True):
        ref, low = both(noise)
        assert low.dtype == F64 and low.shape == x.shape
        change = (ref - x).abs().mean()
        assert 0 < float((low - ref).abs().max()) < 0.02 * float(change)
    ref, _ = both(False)
    model.fit(data.index(torch.arange(900)))  # new weights: the bfloat16 copies follow
    ref2, low2 = both(False)
    assert not torch.allclose(ref2, ref)
    assert float((low2 - ref2).abs().max()) < 0.02 * float((ref2 - x).abs().mean())
    with pytest.raises(ValueError, match="planning_dtype"):
        EnsembleConfig(planning_dtype="float16")  # type: ignore[arg-type]
