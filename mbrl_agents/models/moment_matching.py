"""Exact moment matching of an SE-ARD GP at a Gaussian input (PILCO, "gp0").

For ``x~ ~ N(mu, Sigma)`` and the GP of :class:`~mbrl_agents.models.gp.GaussianProcess` in its
support form ``mean_a(x) = k_a(x, Z)^T beta_a``, ``var_a(x) = s_a^2 - k_a^T W_a k_a + sn_a^2``, this
computes the exact mean, covariance and input-output covariance of the predictive distribution
``p(y) = int p(y | x~) N(x~ | mu, Sigma) dx~`` (Deisenroth & Rasmussen 2011; Deisenroth's thesis,
sec. 2.3.2). With ``nu_i = z_i - mu`` and ``Lambda_a = diag(l_a^2)``:

* mean: ``m_a = beta_a^T q_a``, ``q_ai = s_a^2 |Sigma Lambda_a^-1 + I|^-1/2
  exp(-1/2 nu_i^T (Sigma + Lambda_a)^-1 nu_i)``;
* input-output covariance: ``Cov[x~, y_a] = Sigma (Sigma + Lambda_a)^-1 sum_i beta_ai q_ai nu_i``;
* covariance: ``C_ab = beta_a^T Q_ab beta_b - m_a m_b + delta_ab (s_a^2 - tr(W_a Q_aa) [+ sn_a^2])``
  with ``Q_ab,ij = k_a(z_i, mu) k_b(z_j, mu) |R|^-1/2 exp(1/2 z_ij^T R^-1 Sigma z_ij)``,
  ``R = Sigma (Lambda_a^-1 + Lambda_b^-1) + I``, ``z_ij = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j``.

Shapes: ``D`` inputs, ``E`` outputs, ``M`` support points, leading dims ``...`` batch dims.
Everything is pure (out-of-place) torch, so it is differentiable w.r.t. ``mu``, ``Sigma`` and the
GP's log hyper-parameters (when they require grad).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mbrl_agents.models.gp import GaussianProcess


def moment_match(
    gp: GaussianProcess, mu: Tensor, Sigma: Tensor, include_noise: bool = True
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact predictive moments of the GP for a Gaussian input ``x~ ~ N(mu, Sigma)``.

    Args:
        gp: a fitted GP (exact or sparse).
        mu: ``(..., D)`` input mean.
        Sigma: ``(..., D, D)`` input covariance (positive semi-definite).
        include_noise: add the noise variances ``sn_a^2`` to the diagonal of ``cov``.

    Returns:
        ``mean (..., E)``, ``cov (..., E, E)`` (symmetric, cross-covariances included) and
        ``io_cov (..., D, E)`` = Cov[x~, y].
    """
    post = gp.posterior().to(mu)
    Z, beta, W = post.inputs, post.beta, post.inv_kernel
    ls, sf2, sn2 = post.lengthscales, post.signal_var, post.noise_var
    D = Z.shape[1]
    if mu.shape[-1] != D or Sigma.shape[-2:] != (D, D):
        raise ValueError(f"mu must be (..., {D}) and Sigma (..., {D}, {D}), got {tuple(mu.shape)} and "
                         f"{tuple(Sigma.shape)}")
    batch = torch.broadcast_shapes(mu.shape[:-1], Sigma.shape[:-2])
    mu = mu.expand(*batch, D)
    Sigma = Sigma.expand(*batch, D, D)
    eye = torch.eye(D, dtype=mu.dtype, device=mu.device)
    S = Sigma[..., None, :, :]  # (..., 1, D, D), broadcast over outputs

    nu = Z - mu[..., None, :]  # (..., M, D)
    iell = 1.0 / ls  # (E, D)

    # ---- mean and input-output covariance
    inn = nu[..., None, :, :] * iell[:, None, :]  # (..., E, M, D): Lambda^-1/2 nu
    B = iell[:, :, None] * S * iell[:, None, :] + eye  # (..., E, D, D), SPD
    LB = torch.linalg.cholesky(B)
    t = torch.cholesky_solve(inn.transpose(-1, -2), LB).transpose(-1, -2)  # inn B^-1
    log_c = sf2.log() - torch.log(torch.diagonal(LB, dim1=-2, dim2=-1)).sum(-1)  # (..., E)
    lb = torch.exp(-0.5 * (inn * t).sum(-1) + log_c[..., None]) * beta  # (..., E, M)
    mean = lb.sum(-1)  # (..., E)
    tL = t * iell[:, None, :]  # (..., E, M, D): (Sigma + Lambda)^-1 nu
    V = (tL * lb[..., None]).sum(-2)  # (..., E, D)
    io_cov = Sigma @ V.transpose(-1, -2)  # (..., D, E)

    # ---- covariance, over the output pairs a <= b only (Q_ba = Q_ab^T)
    E = beta.shape[0]
    ia, ib = torch.triu_indices(E, E, device=mu.device)  # (Pn,) pairs
    pair = torch.zeros(E, E, dtype=torch.long, device=mu.device)
    pair[ia, ib] = torch.arange(ia.numel(), device=mu.device)
    pair = torch.maximum(pair, pair.T)  # (E, E): index of the pair {a, b}
    prec = iell * iell  # (E, D): Lambda^-1
    zeta = nu[..., None, :, :] * prec[:, None, :]  # (..., E, M, D): Lambda^-1 nu
    log_k = sf2.log()[:, None] - 0.5 * (nu[..., None, :, :] * zeta).sum(-1)  # (..., E, M): log k(z_i, mu)
    P = (prec[ia] + prec[ib]).sqrt()  # (Pn, D): (Lambda_a^-1 + Lambda_b^-1)^1/2
    # R~ = P Sigma P + I is SPD with det R~ = det R, and R^-1 Sigma = P^-1 (I - R~^-1) P^-1
    Rt = P[:, :, None] * S * P[:, None, :] + eye  # (..., Pn, D, D)
    LR = torch.linalg.cholesky(Rt)
    half_logdet = torch.log(torch.diagonal(LR, dim1=-2, dim2=-1)).sum(-1)  # (..., Pn)
    iP = 1.0 / P
    T = iP[:, :, None] * (eye - torch.cholesky_inverse(LR)) * iP[:, None, :]  # (..., Pn, D, D)
    za, zb = zeta[..., ia, :, :], zeta[..., ib, :, :]  # (..., Pn, M, D)
    zaT, zbT = za @ T, zb @ T
    u = log_k[..., ia, :] + 0.5 * (zaT * za).sum(-1) - half_logdet[..., None]  # (..., Pn, M)
    v = log_k[..., ib, :] + 0.5 * (zbT * zb).sum(-1)
    ones = torch.ones_like(u)[..., None]
    # log Q_ij = u_i + v_j + zaT_i . zb_j, as one matrix product of augmented factors
    left = torch.cat((zaT, u[..., None], ones), dim=-1)  # (..., Pn, M, D + 2)
    right = torch.cat((zb, ones, v[..., None]), dim=-1)
    Q = torch.exp(left @ right.transpose(-1, -2))  # (..., Pn, M, M)
    EQ = ((Q @ beta[ib][..., None])[..., 0] * beta[ia]).sum(-1)  # (..., Pn): beta_a^T Q_ab beta_b
    cov = EQ[..., pair] - mean[..., :, None] * mean[..., None, :]  # (..., E, E)
    Qaa = Q[..., pair.diagonal(), :, :]  # (..., E, M, M)
    extra = sf2 - (W * Qaa).sum((-1, -2))  # (..., E): expected latent variance
    if include_noise:
        extra = extra + sn2
    cov = cov + torch.diag_embed(extra)
    return mean, 0.5 * (cov + cov.transpose(-1, -2)), io_cov
