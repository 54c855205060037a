"""The SE-ARD Gaussian process (exact and sparse) and its exact moment matching, against
independent references: a dense numpy GP, Monte Carlo through the same GP, finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbrl_agents.models import DataError, GaussianProcess, GPConfig, moment_match
from mbrl_agents.models.gp import se_kernel

F64 = torch.float64


def _data(N: int, D: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(N, D, generator=g, dtype=F64)
    Y = torch.stack((torch.sin(X[:, 0]) + 0.5 * X[:, 1] * X[:, -1], torch.cos(X.sum(1))), dim=1)
    return X, Y + 0.05 * torch.randn(Y.shape, generator=g, dtype=F64)


def _fixed_gp(N: int = 40, D: int = 3, config: GPConfig | None = None) -> GaussianProcess:
    X, Y = _data(N, D)
    gp = GaussianProcess(config)
    gp.set_data(X, Y)
    ls = torch.tensor([[1.0, 0.7, 1.5, 0.9, 1.1][:D], [0.8, 1.2, 0.9, 1.3, 0.6][:D]], dtype=F64)
    gp.set_hyperparameters(ls, torch.tensor([1.2, 0.6], dtype=F64), torch.tensor([0.01, 0.02], dtype=F64))
    return gp


def _random_gaussian(D: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    mu = 0.5 * torch.randn(D, generator=g, dtype=F64)
    A = torch.randn(D, D, generator=g, dtype=F64)
    return mu, 0.3 * A @ A.T + 0.05 * torch.eye(D, dtype=F64)


def _numpy_gp(X, Y, ls, sf2, sn2, Xs):
    """Dense textbook GP per output: mean k*^T (K + sn^2 I)^-1 y, var s^2 - k*^T (K + sn^2 I)^-1 k* + sn^2."""
    means, vars_, lml = [], [], 0.0
    for a in range(Y.shape[1]):
        def k(A, B, a=a):
            d = (A[:, None, :] - B[None, :, :]) / ls[a]
            return sf2[a] * np.exp(-0.5 * (d ** 2).sum(-1))

        Kn = k(X, X) + sn2[a] * np.eye(len(X))
        ks = k(X, Xs)
        Kinv = np.linalg.inv(Kn)
        means.append(ks.T @ Kinv @ Y[:, a])
        vars_.append(sf2[a] - np.einsum("ij,ik,kj->j", ks, Kinv, ks) + sn2[a])
        lml += (-0.5 * Y[:, a] @ Kinv @ Y[:, a] - 0.5 * np.linalg.slogdet(Kn)[1]
                - 0.5 * len(X) * np.log(2 * np.pi))
    return np.stack(means, -1), np.stack(vars_, -1), lml


def test_predictions_match_a_dense_numpy_gp() -> None:
    gp = _fixed_gp()
    Xs = torch.randn(4, 5, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    mean, var = gp.predict(Xs)
    assert mean.shape == var.shape == (4, 5, 2)
    ref_m, ref_v, ref_lml = _numpy_gp(gp.X.numpy(), gp.Y.numpy(), gp.lengthscales.numpy(),
                                      gp.signal_var.numpy(), gp.noise_var.numpy(), Xs.reshape(-1, 3).numpy())
    np.testing.assert_allclose(mean.reshape(-1, 2).numpy(), ref_m, atol=1e-6, rtol=0)
    np.testing.assert_allclose(var.reshape(-1, 2).numpy(), ref_v, atol=1e-6, rtol=0)
    np.testing.assert_allclose(float(gp.log_marginal_likelihood()), ref_lml, rtol=1e-9)
    _, latent = gp.predict(Xs, include_noise=False)
    torch.testing.assert_close(var - latent, gp.noise_var.expand_as(var))
    post = gp.posterior()  # what moment matching reads
    torch.testing.assert_close(post.inv_kernel @ post.chol @ post.chol.transpose(-1, -2),
                               torch.eye(40, dtype=F64).expand(2, 40, 40), atol=1e-8, rtol=0)
    assert post.inputs.shape == (40, 3) and post.beta.shape == (2, 40)
    # round trip
    other = GaussianProcess()
    other.load_state_dict(gp.state_dict())
    torch.testing.assert_close(other.predict(Xs)[0], mean)


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_fitting_increases_the_log_ml_and_predicts_smooth_functions(optimizer: str) -> None:
    g = torch.Generator().manual_seed(1)
    # 1-D: sin, noisy
    X = torch.linspace(-3, 3, 60, dtype=F64)[:, None]
    Y = torch.sin(2 * X) + 0.05 * torch.randn(60, 1, generator=g, dtype=F64)
    iters = 60 if optimizer == "lbfgs" else 300
    gp = GaussianProcess(GPConfig(optimizer=optimizer, iterations=iters, learning_rate=0.05))  # type: ignore[arg-type]
    info = gp.fit(X, Y)
    assert info["log_ml_after"] > info["log_ml_before"] + 10 and info["sparse"] == 0.0
    Xt = torch.linspace(-2.8, 2.8, 200, dtype=F64)[:, None]
    mean, var = gp.predict(Xt)
    assert float((mean - torch.sin(2 * Xt)).pow(2).mean().sqrt()) < 0.05
    assert float(gp.noise_var.sqrt()) == pytest.approx(0.05, rel=0.5)
    # 2-D, two outputs, the second ignoring input 1 (its length-scale grows)
    X2 = 2 * torch.rand(150, 2, generator=g, dtype=F64) - 1
    Y2 = torch.stack((torch.sin(3 * X2[:, 0]) * X2[:, 1], X2[:, 0] ** 2), 1)
    Y2 = Y2 + 0.01 * torch.randn(Y2.shape, generator=g, dtype=F64)
    info = gp.fit(X2, Y2)
    assert info["log_ml_after"] > info["log_ml_before"]
    Xt2 = 1.8 * torch.rand(300, 2, generator=g, dtype=F64) - 0.9
    truth = torch.stack((torch.sin(3 * Xt2[:, 0]) * Xt2[:, 1], Xt2[:, 0] ** 2), 1)
    assert float((gp.predict(Xt2)[0] - truth).pow(2).mean().sqrt()) < 0.03
    if optimizer == "lbfgs":
        assert float(gp.lengthscales[1, 1]) > 3 * float(gp.lengthscales[1, 0])


def test_sparse_gp() -> None:
    # with every training input as an inducing input, DTC/VFE prediction is the exact GP
    X, Y = _data(30, 3)
    exact = _fixed_gp(30)
    sparse = GaussianProcess(GPConfig(max_points=10, inducing_points=30, kmeans_iterations=0))
    sparse.set_data(X, Y)
    assert sparse.sparse and sparse.Z is not None and sparse.Z.shape == (30, 3)
    sparse.set_hyperparameters(exact.lengthscales, exact.signal_var, exact.noise_var)
    Xs = torch.randn(20, 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    for a, b in zip(sparse.predict(Xs), exact.predict(Xs)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    assert float(sparse.log_marginal_likelihood()) <= float(exact.log_marginal_likelihood()) + 1e-6
    # a large data set: fitted sparsely (k-means inducing inputs), predicts well
    g = torch.Generator().manual_seed(2)
    X = 4 * torch.rand(1500, 2, generator=g, dtype=F64) - 2
    f = torch.sin(X[:, :1]) * torch.cos(X[:, 1:])
    gp = GaussianProcess(GPConfig(max_points=1000, inducing_points=60, iterations=50))
    info = gp.fit(X, f + 0.05 * torch.randn(1500, 1, generator=g, dtype=F64))
    assert info["sparse"] == 1.0 and info["log_ml_after"] > info["log_ml_before"]
    Xt = 3.6 * torch.rand(200, 2, generator=g, dtype=F64) - 1.8
    mean, var = gp.predict(Xt)
    assert float((mean - torch.sin(Xt[:, :1]) * torch.cos(Xt[:, 1:])).pow(2).mean().sqrt()) < 0.03
    assert bool((var > 0).all())


@pytest.mark.parametrize("sparse", [False, True])
def test_moment_matching_against_monte_carlo(sparse: bool) -> None:
    """E[y] = E[m(x)]; Var[y_a] = Var[m_a(x)] + E[v_a(x)]; Cov[y_a, y_b] = Cov[m_a(x), m_b(x)] (a != b,
    the outputs' noises are independent given x); Cov[x, y] = Cov[x, m(x)]. Each within 3 MC standard
    errors, estimated from the samples."""
    cfg = GPConfig(max_points=10, inducing_points=25, seed=1) if sparse else None
    gp = _fixed_gp(40, 3, cfg)
    assert gp.sparse == sparse
    g = torch.Generator().manual_seed(11)
    n = 100_000
    for _ in range(3):
        mu, Sigma = _random_gaussian(3, g)
        mean, cov, io = moment_match(gp, mu, Sigma)
        x = mu + torch.randn(n, 3, generator=g, dtype=F64) @ torch.linalg.cholesky(Sigma).T
        m, v = gp.predict(x)
        mc, xc = m - m.mean(0), x - x.mean(0)
        stats = {"mean": (m, mean), "io": ((xc[:, :, None] * mc[:, None, :]).reshape(n, -1), io.reshape(-1))}
        prod = mc[:, :, None] * mc[:, None, :] + torch.diag_embed(v)  # (n, E, E): per-sample cov terms
        stats["cov"] = (prod.reshape(n, -1), cov.reshape(-1))
        for name, (samples, exact) in stats.items():
            est, se = samples.mean(0), samples.std(0) / n ** 0.5
            z = ((exact - est).abs() / se).max()
            assert float(z) < 3, f"{name}: {exact} vs MC {est} (se {se})"
        _, cov_latent, _ = moment_match(gp, mu, Sigma, include_noise=False)
        torch.testing.assert_close(cov - cov_latent, torch.diag(gp.noise_var))
        torch.testing.assert_close(cov, cov.T)


def test_moment_matching_batched_and_gradients() -> None:
    gp = _fixed_gp(12, 3)
    g = torch.Generator().manual_seed(4)
    pairs = [_random_gaussian(3, g) for _ in range(4)]
    mu = torch.stack([p[0] for p in pairs]).reshape(2, 2, 3)
    Sigma = torch.stack([p[1] for p in pairs]).reshape(2, 2, 3, 3)
    mean, cov, io = moment_match(gp, mu, Sigma)
    assert mean.shape == (2, 2, 2) and cov.shape == (2, 2, 2, 2) and io.shape == (2, 2, 3, 2)
    for k, (m1, S1) in enumerate(pairs):
        for a, b in zip(moment_match(gp, m1, S1), (mean, cov, io)):
            torch.testing.assert_close(a, b.reshape(4, *b.shape[2:])[k])
    assert torch.allclose(gp.moment_match(mu, Sigma)[0], mean)

    # central finite differences (gradcheck) w.r.t. mu, Sigma and the log hyper-parameters
    def f_in(m: torch.Tensor, S: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return moment_match(gp, m, 0.5 * (S + S.transpose(-1, -2)))

    m0, S0 = pairs[0]
    assert torch.autograd.gradcheck(f_in, (m0.clone().requires_grad_(), S0.clone().requires_grad_()))
    params = [p.clone().requires_grad_() for p in gp.parameters()]

    def f_hyp(*p: torch.Tensor) -> tuple[torch.Tensor, ...]:
        gp.log_lengthscales, gp.log_signal_var, gp.log_noise_var = p
        return moment_match(gp, m0, S0)

    assert torch.autograd.gradcheck(f_hyp, tuple(params))


def test_duplicate_inputs_and_tiny_noise_do_not_break_cholesky() -> None:
    X, Y = _data(20, 2)
    X = torch.cat((X, X, X[:5]))
    Y = torch.cat((Y, Y, Y[:5]))
    gp = GaussianProcess(GPConfig(noise_floor=1e-20, iterations=20))
    gp.set_data(X, Y)
    gp.set_hyperparameters(100.0, 1.0, 1e-20)  # K of rank ~1 plus 1e-20: needs jitter
    gp.posterior()  # the plain Cholesky of K + sn^2 I fails:
    K = se_kernel(X, X, gp.lengthscales, gp.signal_var) + 1e-20 * torch.eye(45, dtype=F64)
    assert bool((torch.linalg.cholesky_ex(K).info > 0).all())
    mean, var = gp.predict(X[:7])
    assert bool(torch.isfinite(mean).all() and torch.isfinite(var).all() and (var >= 0).all())
    mu, Sigma = _random_gaussian(2, torch.Generator().manual_seed(0))
    assert all(bool(torch.isfinite(t).all()) for t in moment_match(gp, mu, Sigma))
    info = gp.fit(X, Y)
    assert np.isfinite(info["log_ml_after"])
    assert bool(torch.isfinite(gp.predict(X)[0]).all())


def test_bad_data_is_reported() -> None:
    X, Y = _data(10, 3)
    gp = GaussianProcess()
    with pytest.raises(RuntimeError, match="not fitted"):
        gp.predict(X)
    Xb = X.clone()
    Xb[4, 2] = float("nan")
    with pytest.raises(DataError, match=r"X\[:, 2\] \(1 rows\), first at row 4"):
        gp.fit(Xb, Y)
    Yb = Y.clone()
    Yb[7, 1] = float("inf")
    with pytest.raises(DataError, match=r"Y\[:, 1\]"):
        gp.fit(X, Yb)
    with pytest.raises(DataError, match="at least 2"):
        gp.fit(X[:1], Y[:1])
    with pytest.raises(DataError, match="rows"):
        gp.fit(X, Y[:9])
    with pytest.raises(DataError, match=r"\(N, D\)"):
        gp.fit(X[:, 0], Y)
    gp.fit(X, Y)
    with pytest.raises(ValueError, match="3 columns"):
        gp.predict(X[:, :2])
    with pytest.raises(ValueError, match="Sigma"):
        moment_match(gp, X[0], torch.eye(2, dtype=F64))


def _propagate(gp: GaussianProcess, K: torch.Tensor, m: torch.Tensor, S: torch.Tensor, steps: int):
    """x_{t+1} = x_t + delta, delta ~ GP(x_t, u_t), u_t = K x_t; Gaussian moments throughout."""
    n = m.shape[0]
    J = torch.cat((torch.eye(n, dtype=F64), K))  # x~ = J x
    for _ in range(steps):
        dm, dS, io = moment_match(gp, J @ m, J @ S @ J.T)
        C = io[:n]  # Cov[x, delta]: x is the first block of x~
        m, S = m + dm, S + dS + C + C.T
    return m, S


def test_propagated_trajectory_is_finite_and_differentiable() -> None:
    X, _ = _data(50, 3)
    Y = torch.stack((0.1 * X[:, 1], 0.1 * torch.sin(X[:, 0]) + 0.05 * X[:, 2]), 1)
    gp = GaussianProcess(GPConfig(iterations=30))
    gp.fit(X, Y)
    K = torch.tensor([[-0.5, -0.2]], dtype=F64, requires_grad=True)
    m, S = _propagate(gp, K, torch.tensor([0.5, 0.0], dtype=F64), 0.01 * torch.eye(2, dtype=F64), 40)
    (m.square().sum() + S.trace()).backward()
    assert bool(torch.isfinite(m).all() and torch.isfinite(S).all() and torch.isfinite(K.grad).all())
    assert bool((torch.linalg.eigvalsh(S) > 0).all())


def test_gp_dynamics_is_a_forward_model_of_the_pendulum() -> None:
    from envs.pendulum_swingup import dynamics
    from mbrl_agents.models import ForwardModel, GPDynamics, Transitions

    g = torch.Generator().manual_seed(0)
    x = torch.stack((torch.rand(300, generator=g, dtype=torch.float64) * 6 - 3,
                     torch.rand(300, generator=g, dtype=torch.float64) * 8 - 4), -1)
    u = torch.rand(300, 1, generator=g, dtype=torch.float64) * 6 - 3
    nxt = dynamics(x, u)
    data = Transitions(x, u, nxt, torch.zeros(300, dtype=torch.float64), torch.zeros(300, dtype=torch.bool))
    model = GPDynamics(2, 1, GPConfig(iterations=30))
    assert isinstance(model, ForwardModel)
    metrics = model.fit(data.index(torch.arange(250)))
    assert metrics["log_ml_after"] > metrics["log_ml_before"]
    held = data.index(torch.arange(250, 300))
    mean, var = model.predict(held.obs, held.act)
    delta_std = (held.next_obs - held.obs).std(0)
    rmse = (mean - held.next_obs).pow(2).mean(0).sqrt()
    assert bool((rmse < 0.05 * delta_std).all()), rmse / delta_std
    assert bool((var > 0).all()) and mean.shape == (50, 2)
    clone = GPDynamics(2, 1)
    clone.load_state_dict(model.state_dict())
    torch.testing.assert_close(clone.predict(held.obs, held.act)[0], mean)
    draw = model.sample(held.obs, held.act, torch.Generator().manual_seed(1))
    assert draw.shape == mean.shape and torch.isfinite(draw).all()


def _textbook_moment_match(gp: GaussianProcess, mu: torch.Tensor, Sigma: torch.Tensor,
                           include_noise: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The formulas of Deisenroth's thesis (sec. 2.3.2), one output / pair at a time, with explicit
    inverses and determinants: the independent reference of the fused implementation."""
    post = gp.posterior()
    Z, beta, W = post.inputs, post.beta, post.inv_kernel
    ls, sf2, sn2 = post.lengthscales, post.signal_var, post.noise_var
    E, D = ls.shape
    eye = torch.eye(D, dtype=F64)
    nu = Z - mu
    mean, io, k = [], [], []
    for a in range(E):
        Lam = torch.diag(ls[a] ** 2)
        iSL = torch.linalg.inv(Sigma + Lam)
        q = sf2[a] / torch.linalg.det(Sigma @ torch.linalg.inv(Lam) + eye).sqrt() \
            * torch.exp(-0.5 * ((nu @ iSL) * nu).sum(1))
        mean.append(beta[a] @ q)
        io.append(Sigma @ iSL @ (nu.T @ (beta[a] * q)))
        k.append(sf2[a] * torch.exp(-0.5 * ((nu / ls[a]) ** 2).sum(1)))
    m = torch.stack(mean)
    cov = torch.zeros(E, E, dtype=F64)
    for a in range(E):
        for b in range(E):
            iLa, iLb = torch.diag(ls[a] ** -2), torch.diag(ls[b] ** -2)
            R = Sigma @ (iLa + iLb) + eye
            zeta = (nu @ iLa)[:, None, :] + (nu @ iLb)[None, :, :]  # (M, M, D)
            Q = (k[a][:, None] * k[b][None, :] / torch.linalg.det(R).sqrt()
                 * torch.exp(0.5 * ((zeta @ torch.linalg.inv(R) @ Sigma) * zeta).sum(-1)))
            c = beta[a] @ Q @ beta[b] - m[a] * m[b]
            if a == b:
                c = c + sf2[a] - (W[a] * Q).sum() + (sn2[a] if include_noise else 0.0)
            cov = cov.index_put((torch.tensor([a]), torch.tensor([b])), c.reshape(1))
    return m, cov, torch.stack(io, 1)


@pytest.mark.parametrize("sparse", [False, True])
def test_moment_matching_matches_the_textbook_formulas(sparse: bool) -> None:
    """The fused implementation (one Cholesky for all small matrices, pair sums with Jacobians,
    the hand-written reverse pass) against the thesis' formulas: values, and gradients w.r.t. mu,
    Sigma and the log hyper-parameters (the three code paths: no grad, fused reverse pass,
    autograd)."""
    cfg = GPConfig(max_points=10, inducing_points=12, seed=2) if sparse else None
    gp = _fixed_gp(15, 3, cfg)
    g = torch.Generator().manual_seed(7)
    mu, Sigma = _random_gaussian(3, g)
    for noise in (True, False):
        with torch.no_grad():
            for a, b in zip(moment_match(gp, mu, Sigma, noise), _textbook_moment_match(gp, mu, Sigma, noise)):
                torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)
    weights = [torch.randn(s, generator=g, dtype=F64) for s in ((2,), (2, 2), (3, 2))]

    def loss(fn, m, S):  # a generic scalar of all three outputs
        return sum((o * w).sum() for o, w in zip(fn(gp, m, S), weights))

    m0, S0 = mu.clone().requires_grad_(), Sigma.clone().requires_grad_()
    ours = torch.autograd.grad(loss(moment_match, m0, S0), (m0, S0))
    ref = torch.autograd.grad(loss(_textbook_moment_match, m0, S0), (m0, S0))
    sym = [lambda t: t, lambda t: 0.5 * (t + t.T)]  # only d/dSigma's symmetric part is defined
    for a, b, s in zip(ours, ref, sym):
        torch.testing.assert_close(s(a), s(b), atol=1e-9, rtol=1e-7)
    params = [p.clone().requires_grad_() for p in gp.parameters()]
    gp.log_lengthscales, gp.log_signal_var, gp.log_noise_var = params
    ours = torch.autograd.grad(loss(moment_match, mu, Sigma), params)
    ref = torch.autograd.grad(loss(_textbook_moment_match, mu, Sigma), params)
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-7)


def test_moment_matching_batched_gradients_and_bad_sigma() -> None:
    # the fused reverse pass over a broadcast batch (mu (2, 3, D) with Sigma (3, D, D)), by
    # central finite differences, for a GP with three outputs (diagonal and off-diagonal pairs)
    X, _ = _data(20, 3)
    Y = torch.stack((torch.sin(X[:, 0]), torch.cos(X[:, 1]), X[:, 2] * X[:, 0]), 1)
    gp = GaussianProcess()
    gp.set_data(X, Y)
    gp.set_hyperparameters(torch.tensor([[1.0, 0.7, 1.5], [0.8, 1.2, 0.9], [1.1, 0.6, 1.3]], dtype=F64),
                           torch.tensor([1.2, 0.6, 0.9], dtype=F64),
                           torch.tensor([0.01, 0.02, 0.03], dtype=F64))
    g = torch.Generator().manual_seed(3)
    mu = 0.5 * torch.randn(2, 3, 3, generator=g, dtype=F64)
    A = torch.randn(3, 3, 3, generator=g, dtype=F64)
    Sigma = 0.2 * A @ A.transpose(-1, -2) + 0.05 * torch.eye(3, dtype=F64)

    def f(m: torch.Tensor, S: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return moment_match(gp, m, 0.5 * (S + S.transpose(-1, -2)))

    assert torch.autograd.gradcheck(f, (mu.clone().requires_grad_(), Sigma.clone().requires_grad_()))
    with torch.no_grad():
        plain = moment_match(gp, mu, Sigma)
    fused = moment_match(gp, mu.clone().requires_grad_(), Sigma)
    for a, b in zip(plain, fused):
        torch.testing.assert_close(a, b.detach(), atol=1e-12, rtol=0)
    # float32 inputs: a converted (memoised) copy of the posterior
    low = moment_match(gp, mu.float(), Sigma.float())
    assert low[0].dtype == torch.float32
    torch.testing.assert_close(low[0].double(), plain[0], atol=1e-4, rtol=1e-4)
    assert gp.posterior().to(mu.float()) is gp.posterior().to(mu.float())
    with pytest.raises(ValueError, match="positive semi-definite"):
        moment_match(gp, mu[0, 0], -10 * torch.eye(3, dtype=F64))


def test_exact_log_ml_gradient_and_kernel() -> None:
    """The analytic gradient of the exact log ML against autograd through a dense Cholesky
    formula and central finite differences; the augmented-product kernel against its definition."""
    X, Y = _data(30, 3)
    gp = GaussianProcess()
    gp.set_data(X, Y)
    gp.set_hyperparameters(torch.tensor([[1.0, 0.7, 1.5], [0.8, 1.2, 0.9]], dtype=F64),
                           torch.tensor([1.2, 0.6], dtype=F64), torch.tensor([0.01, 0.02], dtype=F64))
    params = [p.clone().requires_grad_() for p in gp.parameters()]

    def lml(*p: torch.Tensor) -> torch.Tensor:
        gp.log_lengthscales, gp.log_signal_var, gp.log_noise_var = p
        return gp.log_marginal_likelihood()

    def dense(*p: torch.Tensor) -> torch.Tensor:
        ls, sf2, sn2 = p[0].exp(), p[1].exp(), p[2].exp()
        d = (X[:, None, :] - X[None, :, :])[None] / ls[:, None, None, :]
        K = sf2[:, None, None] * torch.exp(-0.5 * (d * d).sum(-1))
        K = K + sn2[:, None, None] * torch.eye(30, dtype=F64)
        L = torch.linalg.cholesky(K)
        alpha = torch.cholesky_solve(Y.T[..., None], L)[..., 0]
        return (-0.5 * (Y.T * alpha).sum() - torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum()
                - 0.5 * Y.numel() * np.log(2 * np.pi))

    torch.testing.assert_close(lml(*params), dense(*params), atol=1e-9, rtol=1e-12)
    for a, b in zip(torch.autograd.grad(lml(*params), params), torch.autograd.grad(dense(*params), params)):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)
    assert torch.autograd.gradcheck(lml, tuple(params))
    ls, sf2 = gp.lengthscales.detach(), gp.signal_var.detach()
    X2 = X[:7] + 0.3
    d = (X[:, None, :] - X2[None, :, :])[None] / ls[:, None, None, :]
    expected = sf2[:, None, None] * torch.exp(-0.5 * (d * d).sum(-1))
    torch.testing.assert_close(se_kernel(X, X2, ls, sf2), expected, atol=1e-13, rtol=1e-12)
    info = GaussianProcess(GPConfig(iterations=10)).fit(X, Y)
    assert 1 <= info["evaluations"] <= 10 * 1.25 + 1


def test_moment_matching_batch_chunks_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """The pair sums run the batch in cache-sized chunks: one-element chunks give the same
    moments and gradients (w.r.t. mu, Sigma and the hyper-parameters) as one chunk."""
    import mbrl_agents.models.moment_matching as mm

    gp = _fixed_gp(15, 3)
    g = torch.Generator().manual_seed(5)
    pairs = [_random_gaussian(3, g) for _ in range(3)]
    mu = torch.stack([p[0] for p in pairs])
    Sigma = torch.stack([p[1] for p in pairs])

    def run() -> list[torch.Tensor]:
        params = [p.detach().clone().requires_grad_() for p in gp.parameters()]
        gp.log_lengthscales, gp.log_signal_var, gp.log_noise_var = params
        m, S = mu.clone().requires_grad_(), Sigma.clone().requires_grad_()
        out = moment_match(gp, m, S)
        grads = torch.autograd.grad(sum(o.square().sum() for o in out), [m, S, *params])
        for p in gp.parameters():
            p.requires_grad_(False)
        m2, S2 = mu.clone().requires_grad_(), Sigma.clone().requires_grad_()
        fused = torch.autograd.grad(sum(o.square().sum() for o in moment_match(gp, m2, S2)), [m2, S2])
        with torch.no_grad():
            plain = moment_match(gp, mu, Sigma)
        return [*(o.detach() for o in out), *grads, *fused, *plain]

    whole = run()
    monkeypatch.setattr(mm, "_BUFFER_ELEMENTS", 1)
    for a, b in zip(run(), whole):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
