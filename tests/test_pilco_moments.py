"""PILCO's moment-matched pieces against Monte Carlo (10^5 samples) and finite differences.

Every exact piece (sines of Gaussians: angle features, saturation, the saturating cost; the RBF
policy's and the GP's moment matching) is compared entry by entry with 10^5 samples, within 3
standard errors of the sample estimate. A step and a 20-step trajectory are compared with a Monte
Carlo recursion that re-fits a joint Gaussian after every stage (features, policy, saturation,
GP), which is exactly the approximation PILCO makes; plain Monte Carlo of the true non-Gaussian
distribution is only reported (``scripts/bench.py --only pilco``). Seeds are fixed, so each test is
deterministic.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from mbrl_agents.models.gp import GaussianProcess
from mbrl_agents.models.moment_matching import moment_match
from mbrl_agents.models.pilco import (
    LinearPolicy,
    RBFPolicy,
    SaturatingCost,
    features,
    mean_function_moments,
    propagate,
    saturate,
    sin_moments,
    squash,
    step,
    trig_features,
)

F64 = torch.float64
N_MC = 100_000
Z_MAX = 3.0


def _spd(n: int, scale: float, g: torch.Generator) -> Tensor:
    L = torch.randn(n, n, generator=g, dtype=F64) * scale
    return L @ L.T + 0.05 * scale**2 * torch.eye(n, dtype=F64)


def _draw(mean: Tensor, cov: Tensor, g: torch.Generator, n: int = N_MC) -> Tensor:
    L = torch.linalg.cholesky(cov + 1e-12 * torch.eye(cov.shape[0], dtype=F64))
    return mean + torch.randn(n, mean.shape[0], generator=g, dtype=F64) @ L.T


def max_z(y: Tensor, mean: Tensor, cov: Tensor, x: Tensor | None = None,
          cross: Tensor | None = None) -> float:
    """Largest |analytic - sample estimate| / standard error over the mean, covariance and
    (optionally) cross-covariance entries; entries with a negligible standard error must agree
    to 1e-9."""
    N = y.shape[0]
    yc = y - y.mean(0)
    terms = [(y, mean)]
    terms.append(((yc[:, :, None] * yc[:, None, :]).reshape(N, -1), cov.reshape(-1)))
    if x is not None and cross is not None:
        xc = x - x.mean(0)
        terms.append(((xc[:, :, None] * yc[:, None, :]).reshape(N, -1), cross.reshape(-1)))
    worst = 0.0
    for samples, analytic in terms:
        est = samples.mean(0)
        se = samples.std(0) / math.sqrt(N)
        diff = (est - analytic).abs()
        tiny = se < 1e-12
        assert bool((diff[tiny] < 1e-9).all())
        if bool((~tiny).any()):
            worst = max(worst, float((diff[~tiny] / se[~tiny]).max()))
    return worst


def _gp(D: int, E: int, g: torch.Generator, N: int = 40) -> GaussianProcess:
    X = torch.randn(N, D, generator=g, dtype=F64)
    Y = torch.sin(X @ torch.randn(D, E, generator=g, dtype=F64)) * 0.3
    gp = GaussianProcess()
    gp.set_data(X, Y)
    ls = torch.rand(E, D, generator=g, dtype=F64) + 0.8
    gp.set_hyperparameters(ls, torch.rand(E, generator=g, dtype=F64) * 0.1 + 0.05, 1e-3)
    return gp


def _gp_sample(gp: GaussianProcess, x: Tensor, g: torch.Generator) -> Tensor:
    with torch.no_grad():
        mean, var = gp.predict(x)
    return mean + var.sqrt() * torch.randn(mean.shape, generator=g, dtype=F64)


def test_sin_moments_match_monte_carlo() -> None:
    g = torch.Generator().manual_seed(0)
    m = torch.tensor([0.3, -1.2, 2.0], dtype=F64)
    S = _spd(3, 0.6, g)
    mean, cov, ecos = sin_moments(m, S)
    z = _draw(m, S, g)
    assert max_z(torch.sin(z), mean, cov, z, S * ecos) < Z_MAX
    assert max_z(torch.cos(z), ecos, torch.cov(torch.cos(z).T)) < Z_MAX  # E[cos z]


@pytest.mark.parametrize("n,angles", [(4, (2,)), (3, (0, 2)), (2, ())])
def test_trig_features_match_monte_carlo(n: int, angles: tuple[int, ...]) -> None:
    g = torch.Generator().manual_seed(1)
    mu = torch.randn(n, generator=g, dtype=F64)
    Sigma = _spd(n, 0.5, g)
    mean, cov, cross = trig_features(mu, Sigma, angles)
    x = _draw(mu, Sigma, g)
    assert max_z(features(x, angles), mean, cov, x, cross) < Z_MAX


def test_saturation_matches_monte_carlo() -> None:
    g = torch.Generator().manual_seed(2)
    # a joint Gaussian of (y, u~): Cov[y, u] = Cov[y, u~] G
    joint = _spd(4, 0.7, g)
    jm = torch.tensor([0.2, -0.5, 0.4, -0.9], dtype=F64)
    mid, half = torch.tensor([0.0, 1.0], dtype=F64), torch.tensor([2.0, 3.0], dtype=F64)
    mean, cov, G = saturate(jm[2:], joint[2:, 2:], mid, half)
    s = _draw(jm, joint, g)
    u = squash(s[:, 2:], mid, half)
    assert max_z(u, mean, cov, s[:, :2], joint[:2, 2:] @ G) < Z_MAX
    assert float(u.abs().max()) <= 4.0 + 1e-12  # |u - mid| <= half


def test_rbf_policy_moments_match_monte_carlo_and_moment_matching() -> None:
    g = torch.Generator().manual_seed(3)
    F = 3
    pol = RBFPolicy(F, 2, n_basis=8)
    pol.reset(torch.randn(8, F, generator=g, dtype=F64), torch.full((F,), 0.9, dtype=F64), g)
    with torch.no_grad():
        pol.targets.mul_(10.0)
    mf = torch.randn(F, generator=g, dtype=F64) * 0.5
    Sf = _spd(F, 0.5, g)
    with torch.no_grad():
        mean, cov, V = pol.moments(mf, Sf)
        ref = moment_match(pol, mf, Sf, io="scaled", mean_function=True)
        f = _draw(mf, Sf, g)
        u = pol(f)
    for a, b in zip((mean, cov, V), ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert max_z(u, mean, cov, f, Sf @ V) < Z_MAX


def test_gp_scaled_io_is_sigma_inverse_times_the_covariance() -> None:
    g = torch.Generator().manual_seed(4)
    gp = _gp(4, 2, g)
    mu = torch.randn(4, generator=g, dtype=F64) * 0.3
    Sigma = _spd(4, 0.4, g)
    _, _, io = moment_match(gp, mu, Sigma)
    _, _, V = moment_match(gp, mu, Sigma, io="scaled")
    torch.testing.assert_close(Sigma @ V, io, rtol=1e-10, atol=1e-12)
    m0 = mu.clone().requires_grad_(True)
    S0 = Sigma.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m, S: moment_match(gp, m, 0.5 * (S + S.T), io="scaled"), (m0, S0))


def _pieces(seed: int) -> tuple[GaussianProcess, RBFPolicy, Tensor, Tensor, Tensor, Tensor, SaturatingCost]:
    """A cart-pole-shaped problem: state (4,), angle dim 2, features (5,), action (1,)."""
    g = torch.Generator().manual_seed(seed)
    gp = _gp(6, 4, g)
    pol = RBFPolicy(5, 1, n_basis=10)
    pol.reset(torch.randn(10, 5, generator=g, dtype=F64), torch.ones(5, dtype=F64), g)
    with torch.no_grad():
        pol.targets.mul_(5.0)
    mu = torch.tensor([0.1, -0.2, 2.8, 0.3], dtype=F64)
    Sigma = _spd(4, 0.15, g)
    cost = SaturatingCost(((1.0, 0.0, 0.0, -0.5, 0.0), (0.0, 0.0, 0.0, 0.0, 0.5)), (0.0, 0.5), 0.25)
    return gp, pol, mu, Sigma, torch.zeros(1, dtype=F64), torch.full((1,), 10.0, dtype=F64), cost


def refitted_step(gp: GaussianProcess, pol: RBFPolicy, mu: Tensor, Sigma: Tensor, mid: Tensor, half: Tensor,
                  g: torch.Generator, n: int = N_MC) -> tuple[Tensor, Tensor]:
    """One step by Monte Carlo, a joint Gaussian re-fitted after every stage (PILCO's approximation)."""

    def refit(s: Tensor) -> Tensor:
        return _draw(s.mean(0), torch.cov(s.T), g, n)

    x = _draw(mu, Sigma, g, n)
    xf = refit(torch.cat((x, features(x, (2,))), 1))  # (x, f)
    with torch.no_grad():
        xfu = refit(torch.cat((xf, pol(xf[:, 4:])), 1))  # (x, f, u~)
    xfs = refit(torch.cat((xfu[:, :9], squash(xfu[:, 9:], mid, half)), 1))  # (x, f, u)
    return xfs[:, :4] + _gp_sample(gp, xfs[:, 4:], g), xfs


def replicated_z(gp: GaussianProcess, pol: RBFPolicy, mu: Tensor, Sigma: Tensor, mid: Tensor, half: Tensor,
                 mean: Tensor, cov: Tensor, g: torch.Generator, reps: int = 25) -> Tensor:
    """|analytic - Monte Carlo| / standard error of a step's mean and covariance entries ``(n + n^2,)``.

    ``reps`` independent re-fitted recursions of ``N_MC / reps`` samples each; the standard error
    is their spread over ``sqrt(reps)``: a stage's re-fitted Gaussian carries sampling error into
    the next stage, which the samples of the last stage alone would not show.
    """
    est = []
    for _ in range(reps):
        x, _ = refitted_step(gp, pol, mu, Sigma, mid, half, g, N_MC // reps)
        est.append(torch.cat((x.mean(0), torch.cov(x.T).reshape(-1))))
    E = torch.stack(est)
    se = E.std(0) / math.sqrt(reps)
    return (E.mean(0) - torch.cat((mean, cov.reshape(-1)))).abs() / se


def test_one_step_and_the_expected_cost_match_monte_carlo() -> None:
    gp, pol, mu, Sigma, mid, half, cost = _pieces(5)
    g = torch.Generator().manual_seed(6)
    with torch.no_grad():
        mu1, S1, mf, Sf = step(gp, pol.bind(), mu, Sigma, (2,), mid, half)
    assert float(replicated_z(gp, pol, mu, Sigma, mid, half, mu1, S1, g).max()) < Z_MAX
    # the expected saturating cost is exact for Gaussian features (PILCO's approximation is that
    # the features of a Gaussian state are Gaussian; plain Monte Carlo differs by ~5e-5 here)
    c = cost(_draw(mf, Sf, g))
    expected = cost.expected(mf, Sf)
    assert abs(float(c.mean() - expected)) < Z_MAX * float(c.std()) / math.sqrt(N_MC)


def test_twenty_step_propagation_matches_monte_carlo_at_every_step() -> None:
    """Each of 20 steps against 10^5 samples from the step's start Gaussian, re-fitted after every
    stage, standard errors from 25 replications (:func:`replicated_z`). (A recursion from its own
    samples drifts by its accumulated sampling error: ``scripts/bench.py --only pilco`` reports it,
    and plain Monte Carlo.) The means' 80 entries must lie within 3 standard errors, all 400
    entries within 4 (a false alarm under 4 has a chance of about 2 %)."""
    gp, pol, mu, Sigma, mid, half, cost = _pieces(7)
    g = torch.Generator().manual_seed(8)
    with torch.no_grad():
        traj, _ = propagate(gp, pol.bind(), mu, Sigma, 20, (2,), mid, half, cost)
    z = torch.stack([replicated_z(gp, pol, traj.means[t], traj.covs[t], mid, half, traj.means[t + 1],
                                  traj.covs[t + 1], g) for t in range(20)])  # (20, 4 + 16)
    assert float(z[:, :4].max()) < Z_MAX, z[:, :4].max(1).values
    assert float(z.max()) < 4.0, z.max(1).values
    assert float(traj.covs[-1].trace()) > 2 * float(Sigma.trace())  # the test can fail: the spread grows


def _policy(kind: str, rbf: RBFPolicy, seed: int) -> RBFPolicy | LinearPolicy:
    """The RBF policy of :func:`_pieces`, or a linear one with gains large enough to matter."""
    if kind == "rbf":
        return rbf
    policy = LinearPolicy(5, 1)
    policy.reset(torch.zeros(5, dtype=F64), torch.ones(5, dtype=F64), torch.Generator().manual_seed(seed))
    with torch.no_grad():
        policy.weight.mul_(20.0)
    return policy


@pytest.mark.parametrize("kind", ["rbf", "linear"])
def test_trajectory_gradient_matches_central_differences(kind: str) -> None:
    gp, pol, mu, Sigma, mid, half, cost = _pieces(9)
    policy = _policy(kind, pol, 0)
    params = list(policy.parameters())

    def total() -> Tensor:
        return propagate(gp, policy.bind(), mu, Sigma, 15, (2,), mid, half, cost)[1].sum()

    loss = total()
    grads = torch.autograd.grad(loss, params)
    analytic = torch.cat([gr.reshape(-1) for gr in grads])
    numeric = []
    eps = 1e-6
    with torch.no_grad():
        for p in params:
            flat = p.view(-1)
            for i in range(flat.numel()):
                old = float(flat[i])
                flat[i] = old + eps
                up = float(total())
                flat[i] = old - eps
                down = float(total())
                flat[i] = old
                numeric.append((up - down) / (2 * eps))
    fd = torch.tensor(numeric, dtype=F64)
    assert float(fd.norm()) > 1e-3  # the test can fail: the cost depends on the policy
    assert float((analytic - fd).norm() / fd.norm()) < 1e-5


def test_mean_function_moments_agree_with_moment_matching_for_several_outputs() -> None:
    g = torch.Generator().manual_seed(10)
    pol = RBFPolicy(4, 3, n_basis=6)
    pol.reset(torch.randn(6, 4, generator=g, dtype=F64), torch.rand(4, generator=g, dtype=F64) + 0.5, g)
    with torch.no_grad():
        pol.log_lengthscales.add_(0.3 * torch.randn(3, 4, generator=g, dtype=F64))
    m = torch.randn(4, generator=g, dtype=F64)
    S = _spd(4, 0.4, g)
    for a, b in zip(mean_function_moments(pol.posterior(), m, S),
                    moment_match(pol, m, S, io="scaled", mean_function=True), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)


def test_saturating_cost_is_checked() -> None:
    with pytest.raises(ValueError, match="width"):
        SaturatingCost(((1.0,),), (0.0,), 0.0)
    with pytest.raises(ValueError, match="matrix"):
        SaturatingCost(((1.0, 0.0), (1.0,)), (0.0, 0.0), 1.0)
    c = SaturatingCost(((1.0, 0.0),), (0.5,), 2.0)
    assert SaturatingCost.from_dict(c.to_dict()) == c


@pytest.mark.parametrize("kind", ["rbf", "linear"])
def test_a_batch_of_starts_propagates_as_each_start_alone(kind: str) -> None:
    """Leading batch dims (a mixture p(x0)'s components): the batched pass gives every start's
    trajectory, costs and policy gradient as propagating that start alone does."""
    gp, pol, mu, Sigma, mid, half, cost = _pieces(11)
    policy = _policy(kind, pol, 1)
    g = torch.Generator().manual_seed(12)
    mus = torch.stack((mu, mu + 0.3 * torch.randn(4, generator=g, dtype=F64), -mu))  # (3, 4)
    Sigmas = torch.stack((Sigma, _spd(4, 0.05, g), _spd(4, 0.3, g)))  # (3, 4, 4)
    weights = torch.tensor([0.2, 0.5, 0.3], dtype=F64)
    params = list(policy.parameters())
    traj, costs = propagate(gp, policy.bind(), mus, Sigmas, 8, (2,), mid, half, cost)
    assert traj.means.shape == (3, 9, 4) and traj.covs.shape == (3, 9, 4, 4) and costs.shape == (3, 9)
    batched_grad = torch.autograd.grad((costs.sum(-1) * weights).sum(), params)
    alone_grad = [torch.zeros_like(p) for p in params]
    for k in range(3):
        t_k, c_k = propagate(gp, policy.bind(), mus[k], Sigmas[k], 8, (2,), mid, half, cost)
        torch.testing.assert_close(traj.means[k], t_k.means, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(traj.covs[k], t_k.covs, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(costs[k], c_k, rtol=1e-10, atol=1e-12)
        for acc, gr in zip(alone_grad, torch.autograd.grad(weights[k] * c_k.sum(), params), strict=True):
            acc.add_(gr)
    assert float(costs.detach().std(0).max()) > 1e-3  # the starts differ, so the test can fail
    for a, b in zip(batched_grad, alone_grad, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
