"""Moment-matched trajectory propagation: Monte Carlo moments, finite-difference gradients, shapes."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from mbrl_agents.models import GaussianProcess
from mbrl_agents.models.trajectory import (
    expected_quadratic_cost,
    expected_saturating_cost,
    linear_policy,
    propagate,
)

F64 = torch.float64
N_STATE, N_ACTION = 2, 1
SAMPLES = 80_000
"""Monte Carlo samples per moment check."""
Z = 5.0
"""Tolerance in standard errors of the Monte Carlo estimate (per entry; ~1e-6 two-sided per entry)."""


def _gp(seed: int = 0) -> GaussianProcess:
    """A GP of ``delta (2,)`` given ``[x (2,), u (1,)]`` on smooth synthetic data, hyper-parameters set."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(40, N_STATE + N_ACTION, generator=g, dtype=F64) * 4 - 2
    A = torch.randn(N_STATE + N_ACTION, N_STATE, generator=g, dtype=F64)
    Y = 0.3 * torch.sin(X @ A) + 0.01 * torch.randn(40, N_STATE, generator=g, dtype=F64)
    gp = GaussianProcess()
    gp.set_data(X, Y)
    gp.set_hyperparameters(torch.tensor([[0.9, 1.2, 1.5], [1.4, 0.8, 1.1]], dtype=F64),
                           torch.tensor([0.09, 0.05], dtype=F64), torch.tensor([1e-2, 5e-3], dtype=F64))
    return gp


def _start(seed: int = 1) -> tuple[Tensor, Tensor, Tensor]:
    """``K (1, 2)``, ``mu0 (2,)``, ``Sigma0 (2, 2)``."""
    g = torch.Generator().manual_seed(seed)
    K = 0.5 * torch.randn(N_ACTION, N_STATE, generator=g, dtype=F64)
    mu0 = 0.5 * torch.randn(N_STATE, generator=g, dtype=F64)
    L = 0.3 * torch.randn(N_STATE, N_STATE, generator=g, dtype=F64)
    return K, mu0, L @ L.T + 0.02 * torch.eye(N_STATE, dtype=F64)


def _mc_step(gp: GaussianProcess, K: Tensor, mu: Tensor, Sigma: Tensor, g: torch.Generator) -> Tensor:
    """Samples ``x ~ N(mu, Sigma)`` pushed through one step: ``x + m(x, Kx) + sqrt(v(x, Kx)) eps``."""
    x = mu + torch.randn(SAMPLES, N_STATE, generator=g, dtype=F64) @ torch.linalg.cholesky(Sigma).T
    mean, var = gp.predict(torch.cat((x, x @ K.T), -1))  # noise included
    return x + mean + var.sqrt() * torch.randn(SAMPLES, N_STATE, generator=g, dtype=F64)


def _assert_moments(samples: Tensor, mean: Tensor, cov: Tensor) -> None:
    """The Monte Carlo mean and covariance agree with ``mean``, ``cov`` within ``Z`` standard errors
    (each estimated from the samples: ``std(x_a) / sqrt(S)`` and ``std((x_a - m_a)(x_b - m_b)) /
    sqrt(S)``)."""
    S = samples.shape[0]
    centred = samples - samples.mean(0)
    mc_mean, mc_cov = samples.mean(0), centred.T @ centred / (S - 1)
    se_mean = samples.std(0) / math.sqrt(S)
    assert ((mc_mean - mean).abs() <= Z * se_mean).all(), (mc_mean, mean, se_mean)
    products = centred[:, :, None] * centred[:, None, :]  # (S, n, n)
    se_cov = products.std(0) / math.sqrt(S)
    assert ((mc_cov - cov).abs() <= Z * se_cov).all(), (mc_cov, cov, se_cov)


def test_every_step_matches_monte_carlo() -> None:
    """Each propagated step has the exact moments of pushing its Gaussian through the GP (the one
    approximation, re-projecting onto a Gaussian, is made between steps, so a step is checked
    from the propagated Gaussian before it)."""
    gp, (K, mu0, Sigma0) = _gp(), _start()
    steps = 3
    with torch.no_grad():
        traj = propagate(gp, linear_policy(K), mu0, Sigma0, steps)
    assert traj.means.shape == (steps + 1, N_STATE) and traj.covs.shape == (steps + 1, N_STATE, N_STATE)
    torch.testing.assert_close(traj.means[0], mu0)
    torch.testing.assert_close(traj.covs[0], Sigma0)
    torch.testing.assert_close(traj.covs, traj.covs.mT)
    assert (traj.covs.diagonal(dim1=-2, dim2=-1) > 0).all()
    g = torch.Generator().manual_seed(2)
    for t in range(steps):
        samples = _mc_step(gp, K, traj.means[t], traj.covs[t], g)
        _assert_moments(samples, traj.means[t + 1], traj.covs[t + 1])


def test_expected_costs_match_monte_carlo() -> None:
    """Both cost expectations against the sample mean of the cost of Gaussian samples."""
    _, mu, Sigma = _start()
    W = torch.tensor([[2.0, 0.3], [0.3, 0.5]], dtype=F64)
    t = torch.tensor([0.2, -0.1], dtype=F64)
    g = torch.Generator().manual_seed(3)
    x = mu + torch.randn(SAMPLES, N_STATE, generator=g, dtype=F64) @ torch.linalg.cholesky(Sigma).T
    d = x - t
    quad = (d * (d @ W)).sum(-1)
    for expected, samples in ((expected_quadratic_cost(mu, Sigma, W, t), quad),
                              (expected_saturating_cost(mu, Sigma, W, t), 1 - torch.exp(-0.5 * quad))):
        assert abs(float(expected) - float(samples.mean())) <= Z * float(samples.std()) / math.sqrt(SAMPLES)
    # the identity weight and zero target are the defaults
    torch.testing.assert_close(expected_quadratic_cost(mu, Sigma), (mu @ mu) + Sigma.trace())


def test_trajectory_gradient_matches_finite_differences() -> None:
    """d(expected cost of a 5-step trajectory) / d(K, mu0, Sigma0 factor), by central differences."""
    gp, (K, mu0, Sigma0) = _gp(), _start()
    L0 = torch.linalg.cholesky(Sigma0)
    W = torch.diag(torch.tensor([1.0, 0.5], dtype=F64))

    def cost(K: Tensor, mu0: Tensor, L: Tensor) -> Tensor:
        traj = propagate(gp, linear_policy(K), mu0, L @ L.mT, 5)
        return (expected_quadratic_cost(traj.means[1:], traj.covs[1:]).sum()
                + expected_saturating_cost(traj.means[-1], traj.covs[-1], W))

    inputs = tuple(v.clone().requires_grad_(True) for v in (K, mu0, L0))
    assert torch.autograd.gradcheck(cost, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_batched_start_states_match_one_by_one() -> None:
    """Leading batch dims of the start (and the gain) propagate as independent problems."""
    gp, (K, mu0, Sigma0) = _gp(), _start()
    mus = torch.stack((mu0, -mu0, 0.5 * mu0))
    Ks = torch.stack((K, 0.5 * K, -K))
    with torch.no_grad():
        traj = propagate(gp, linear_policy(Ks, torch.full((3, 1), 0.1, dtype=F64)), mus, Sigma0, 4)
        assert traj.means.shape == (3, 5, N_STATE) and traj.covs.shape == (3, 5, N_STATE, N_STATE)
        for i in range(3):
            one = propagate(gp, linear_policy(Ks[i], torch.tensor([0.1], dtype=F64)), mus[i], Sigma0, 4)
            torch.testing.assert_close(traj.means[i], one.means)
            torch.testing.assert_close(traj.covs[i], one.covs)


def test_shape_errors() -> None:
    gp, (K, mu0, Sigma0) = _gp(), _start()
    with pytest.raises(ValueError, match="outputs"):
        propagate(gp, linear_policy(torch.zeros(1, 3, dtype=F64)), torch.zeros(3, dtype=F64),
                  torch.eye(3, dtype=F64), 1)
    with pytest.raises(ValueError, match="inputs"):
        propagate(gp, linear_policy(torch.zeros(2, 2, dtype=F64)), mu0, Sigma0, 1)
    with pytest.raises(ValueError, match="Sigma0"):
        propagate(gp, linear_policy(K), mu0, torch.eye(3, dtype=F64), 1)
    with pytest.raises(ValueError, match="steps"):
        propagate(gp, linear_policy(K), mu0, Sigma0, -1)
    traj = propagate(gp, linear_policy(K), mu0, Sigma0, 0)
    assert traj.means.shape == (1, N_STATE)
