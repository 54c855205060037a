"""Moment-matched trajectory propagation through a GP forward model (PILCO's policy evaluation).

Notation: ``x (n,)`` state, ``u (m,)`` action, ``x~ = [x; u] (D,)`` the GP input (``D = n + m``),
``delta = x' - x (E,)`` the GP output (``E = n``), ``T`` steps, ``...`` leading batch dims. A
state distribution is ``N(mu, Sigma)`` with ``mu (..., n)``, ``Sigma (..., n, n)``; a propagated
trajectory is ``means (..., T + 1, n)``, ``covs (..., T + 1, n, n)``, step 0 (the start) first.

One step (Deisenroth & Rasmussen 2011, sec. 3; Deisenroth's thesis, sec. 2.3 and 3.5)::

    policy:   N(mu, Sigma) -> mu_u (..., m), Sigma_u (..., m, m), C_xu = Cov[x, u] (..., n, m)
    joint:    mu~ = [mu; mu_u],   Sigma~ = [[Sigma, C_xu], [C_xu^T, Sigma_u]]        (D, D)
    GP:       moment_match(gp, mu~, Sigma~) -> mu_d (E,), Sigma_d (E, E), Cov[x~, delta] (D, E)
    state:    mu' = mu + mu_d,   Sigma' = Sigma + Sigma_d + C_xd + C_xd^T,   C_xd = Cov[x~, delta][:n]

Each step is exact for a Gaussian state (the mean and covariance of ``x'`` under the GP's
predictive distribution); the trajectory is the usual approximation that projects every step back
onto a Gaussian. Every step is differentiable w.r.t. ``mu``, ``Sigma`` and whatever the policy's
moments depend on (moment matching's analytic reverse pass), so the gradient of an expected cost
of the whole trajectory w.r.t. the policy parameters is one ``backward()``: PILCO's analytic policy
gradient.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

import torch
from torch import Tensor

from mbrl_agents.models.moment_matching import moment_match

if TYPE_CHECKING:
    from mbrl_agents.models.gp import GaussianProcess


class PolicyMoments(Protocol):
    """A policy in moment form: the Gaussian it induces on ``u`` for a Gaussian state."""

    def __call__(self, mu: Tensor, Sigma: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The moments of ``u = pi(x)`` for ``x ~ N(mu, Sigma)``.

        Args:
            mu: ``(..., n)`` state mean.
            Sigma: ``(..., n, n)`` state covariance.

        Returns:
            ``mean (..., m)``, ``cov (..., m, m)`` and ``cross (..., n, m) = Cov[x, u]``.
        """
        ...


class Trajectory(NamedTuple):
    """A moment-matched trajectory: the Gaussian state distribution at every step."""

    means: Tensor
    """``(..., T + 1, n)`` state means, the start first."""
    covs: Tensor
    """``(..., T + 1, n, n)`` state covariances, the start first."""


def linear_policy(K: Tensor, k: Tensor | None = None) -> PolicyMoments:
    """The moments of ``u = K x + k`` (exact: a linear map of a Gaussian).

    Args:
        K: ``(..., m, n)`` gain.
        k: ``(..., m)`` offset; None for zero.

    Returns:
        A :class:`PolicyMoments` giving ``K mu + k``, ``K Sigma K^T`` and ``Sigma K^T``.
    """

    def moments(mu: Tensor, Sigma: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        cross = Sigma @ K.mT  # (..., n, m)
        mean = (K @ mu[..., None])[..., 0]
        if k is not None:
            mean = mean + k
        return mean, K @ cross, cross

    return moments


def propagate(gp: GaussianProcess, policy: PolicyMoments, mu0: Tensor, Sigma0: Tensor, steps: int,
              include_noise: bool = True) -> Trajectory:
    """Propagates ``N(mu0, Sigma0)`` for ``steps`` steps of ``x' = x + delta(x, pi(x))``.

    See the module notes for one step. Differentiable w.r.t. ``mu0``, ``Sigma0`` and the
    policy's parameters (and the GP's log hyper-parameters, when they require grad).

    Args:
        gp: a fitted GP with ``D = n + m`` inputs ``[x, u]`` (unnormalised, as the policy sees
            them) and ``E = n`` outputs, the state change ``x' - x``.
        policy: the policy's moments (e.g. :func:`linear_policy`).
        mu0: ``(..., n)`` start mean.
        Sigma0: ``(..., n, n)`` start covariance (symmetric positive semi-definite).
        steps: T >= 0.
        include_noise: add the GP's noise variances to each step's ``delta`` (the predictive
            distribution of observed next states); False propagates the latent function only.

    Returns:
        :class:`Trajectory` with ``means (..., T + 1, n)`` and ``covs (..., T + 1, n, n)``.

    Raises:
        ValueError: if the shapes do not fit the GP, or ``steps < 0``.
    """
    n = mu0.shape[-1]
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if Sigma0.shape[-2:] != (n, n):
        raise ValueError(f"Sigma0 must be (..., {n}, {n}), got {tuple(Sigma0.shape)}")
    if gp.output_dim != n:
        raise ValueError(f"the GP has {gp.output_dim} outputs; the state has n = {n} dims")
    mu, Sigma = mu0, Sigma0
    means, covs = [mu], [Sigma]
    for _ in range(steps):
        mu_u, Sigma_u, C_xu = policy(mu, Sigma)
        if mu.shape[-1] + mu_u.shape[-1] != gp.input_dim:
            raise ValueError(f"the GP has {gp.input_dim} inputs; n + m = {mu.shape[-1]} + {mu_u.shape[-1]}")
        batch = torch.broadcast_shapes(mu.shape[:-1], Sigma.shape[:-2], mu_u.shape[:-1], Sigma_u.shape[:-2],
                                       C_xu.shape[:-2])
        mu_j = torch.cat((_expand(mu, batch), _expand(mu_u, batch)), -1)
        top = torch.cat((_expand(Sigma, batch, 2), _expand(C_xu, batch, 2)), -1)
        bottom = torch.cat((_expand(C_xu.mT, batch, 2), _expand(Sigma_u, batch, 2)), -1)
        mu_d, Sigma_d, io = moment_match(gp, mu_j, torch.cat((top, bottom), -2), include_noise)
        C_xd = io[..., :n, :]  # Cov[x, delta]
        mu = mu + mu_d
        Sigma = Sigma + Sigma_d + C_xd + C_xd.mT
        means.append(mu)
        covs.append(Sigma)
    batch = torch.broadcast_shapes(*(m.shape[:-1] for m in means), *(S.shape[:-2] for S in covs))
    return Trajectory(torch.stack([_expand(m, batch) for m in means], -2),
                      torch.stack([_expand(S, batch, 2) for S in covs], -3))


def _expand(t: Tensor, batch: torch.Size, core: int = 1) -> Tensor:
    """``t (..., *c)`` broadcast to ``(*batch, *c)``, ``c`` its last ``core`` dims (1: a vector, 2:
    a matrix); ``t`` itself when it has that shape already (no extra autograd node)."""
    c = t.shape[t.dim() - core:]
    return t if t.shape[:t.dim() - core] == batch else t.expand(*batch, *c)


def expected_quadratic_cost(means: Tensor, covs: Tensor, weight: Tensor | None = None,
                            target: Tensor | None = None) -> Tensor:
    """``E[(x - t)^T W (x - t)] = tr(W Sigma) + (mu - t)^T W (mu - t)`` for ``x ~ N(mu, Sigma)``.

    Args:
        means: ``(..., n)``, e.g. a :class:`Trajectory`'s ``means``.
        covs: ``(..., n, n)``.
        weight: ``(n, n)`` symmetric ``W``; None for the identity.
        target: ``(n,)`` ``t``; None for the origin.

    Returns:
        ``(...)`` the expected cost per state distribution (sum over steps for a trajectory's).
    """
    d = means if target is None else means - target
    if weight is None:
        return (d * d).sum(-1) + torch.diagonal(covs, dim1=-2, dim2=-1).sum(-1)
    return (d * (d @ weight)).sum(-1) + (weight * covs).sum((-2, -1))


def expected_saturating_cost(means: Tensor, covs: Tensor, weight: Tensor, target: Tensor | None = None
                             ) -> Tensor:
    """PILCO's saturating cost ``c(x) = 1 - exp(-1/2 (x - t)^T W (x - t))`` in expectation.

    For ``x ~ N(mu, Sigma)``, with ``A = I + Sigma W``:
    ``E[c] = 1 - |A|^-1/2 exp(-1/2 (mu - t)^T W A^-1 (mu - t))`` (Deisenroth's thesis, eq. 3.43).

    Args:
        means: ``(..., n)``.
        covs: ``(..., n, n)``.
        weight: ``(n, n)`` symmetric positive semi-definite ``W`` (e.g. ``diag(1 / width^2)``).
        target: ``(n,)`` ``t``; None for the origin.

    Returns:
        ``(...)`` the expected cost in ``[0, 1)``.
    """
    d = means if target is None else means - target
    n = d.shape[-1]
    A = torch.eye(n, dtype=covs.dtype, device=covs.device) + covs @ weight
    Ainv_d = torch.linalg.solve(A, d[..., None])[..., 0]
    quad = ((d @ weight) * Ainv_d).sum(-1)  # d^T W A^-1 d
    return 1.0 - torch.exp(-0.5 * quad) / torch.linalg.det(A).sqrt()
