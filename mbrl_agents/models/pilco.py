"""PILCO's moment-matched pieces: angle features, saturation, policies, cost, trajectories.

Notation: ``x (n,)`` the state, with the angle dims ``A`` (radians, unwrapped) and the plain dims
``P``; ``f = [x_P; sin x_A; cos x_A] (F,)`` its features (pilco-matlab's ``gTrig``), what the
policy and the GP see; ``u (m,)`` the action; ``x~ = [f; u] (F + m,)`` the GP's input; ``delta =
x' - x (n,)`` its output. A Gaussian is ``(mean, cov)``; "``V`` of ``y`` w.r.t. ``z``" is
``Cov[z]^-1 Cov[z, y]``, PILCO's way of chaining input-output covariances through a non-linear map:
``Cov[x, y] ~= Cov[x, z] V`` (exact when ``x`` and ``z`` are jointly Gaussian).

One step of :func:`propagate` (Deisenroth & Rasmussen 2011; Deisenroth's thesis, sec. 3.5):

    x ~ N(mu, S) -> f: exact mean, cov, Cov[x, f]                         (:func:`trig_features`)
    f -> u~ = pi(f): mean, cov, V_pi                        (:class:`LinearPolicy`, :class:`RBFPolicy`)
    u~ -> u = mid + half (9 sin u~ + sin 3 u~) / 8: mean, cov, G   (:func:`saturate`, ``gSat``)
    x~ = [f; u] -> delta: moment matching of the GP, its V  (:func:`~.moment_matching.moment_match`)
    mu' = mu + E[delta],  S' = S + Cov[delta] + C + C^T,  C = Cov[x, x~] V_gp

The features and the saturation are exact for a Gaussian input (sums of sines of Gaussians:
``E[sin z] = exp(-var / 2) sin(mean)``); the RBF policy, the GP and the saturating cost are exact
for a Gaussian input too. PILCO's approximations are to treat what each stage passes on (the
features, the actions, the GP's input) as Gaussian with those exact moments, and so the chaining
``Cov[x, y] ~= Cov[x, z] V`` and the projection of every step onto a Gaussian.

Every moment function takes leading batch dims ``...`` (``mu (..., n)``, ``Sigma (..., n, n)``):
a batch of start Gaussians, e.g. the components of a mixture ``p(x0)``, propagates in one pass
with the same number of dispatched ops as one Gaussian.
``tests/test_pilco_moments.py`` checks every piece against 10^5 Monte-Carlo samples, steps against
Monte Carlo that re-fits a Gaussian after every stage, and the trajectory's gradient against
finite differences.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from mbrl_agents.models.gp import GPPosterior, safe_cholesky, se_kernel
from mbrl_agents.models.moment_matching import moment_match
from mbrl_agents.models.trajectory import Trajectory, expected_saturating_cost

# --------------------------------------------------------------------------------------------
# sines of Gaussians: the features and the saturation
# --------------------------------------------------------------------------------------------


def sin_moments(m: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of ``sin z`` for ``z ~ N(m, S)``.

    ``E[sin z_i] = e_i sin m_i`` with ``e_i = exp(-S_ii / 2)``, and (from ``sin a sin b =
    (cos(a - b) - cos(a + b)) / 2``)
    ``Cov[sin z_i, sin z_j] = e_i e_j ((exp(S_ij) - 1) cos(m_i - m_j) - (exp(-S_ij) - 1)
    cos(m_i + m_j)) / 2``.
    By Stein's lemma ``Cov[z, sin z] = S diag(E[cos z])``.

    Args:
        m: ``(..., k)`` mean.
        S: ``(..., k, k)`` covariance.

    Returns:
        ``mean (..., k)``, ``cov (..., k, k)`` and ``E[cos z] (..., k)``.
    """
    e = torch.exp(-0.5 * torch.diagonal(S, dim1=-2, dim2=-1))
    mean = e * torch.sin(m)
    ecos = e * torch.cos(m)
    dm = m[..., :, None] - m[..., None, :]
    sm = m[..., :, None] + m[..., None, :]
    ee = e[..., :, None] * e[..., None, :]
    cov = 0.5 * ee * (torch.expm1(S) * torch.cos(dm) - torch.expm1(-S) * torch.cos(sm))
    return mean, cov, ecos


def features(x: Tensor, angle_dims: Sequence[int]) -> Tensor:
    """``f = [x_P, sin x_A, cos x_A] (..., F)`` of states ``x (..., n)``."""
    if not angle_dims:
        return x
    A = list(angle_dims)
    P = [i for i in range(x.shape[-1]) if i not in set(A)]
    xa = x[..., A]
    return torch.cat((x[..., P], torch.sin(xa), torch.cos(xa)), -1)


def trig_features(mu: Tensor, Sigma: Tensor, angle_dims: Sequence[int]) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of the features ``f`` of ``x ~ N(mu, Sigma)`` (pilco-matlab's ``gTrig``).

    ``cos x_a = sin(x_a + pi / 2)``, so all trig features are :func:`sin_moments` of ``z = [x_A;
    x_A + pi / 2]``.

    Args:
        mu: ``(..., n)``.
        Sigma: ``(..., n, n)``.
        angle_dims: the angle dims ``A``.

    Returns:
        ``mean (..., F)``, ``cov (..., F, F)`` and ``Cov[x, f] (..., n, F)``.
    """
    if not angle_dims:
        return mu, Sigma, Sigma
    n = mu.shape[-1]
    A, P = _split(n, tuple(angle_dims), mu.device)
    SA = Sigma.index_select(-1, A)  # (..., n, k)
    mA = mu.index_select(-1, A)
    zm = torch.cat((mA, mA + 0.5 * math.pi), -1)
    SAA = SA.index_select(-2, A)
    SAA2 = torch.cat((SAA, SAA), -1)
    s_mean, s_cov, ecos = sin_moments(zm, torch.cat((SAA2, SAA2), -2))
    C_xs = torch.cat((SA, SA), -1) * ecos[..., None, :]  # (..., n, 2k): Cov[x, z] diag(E cos z)
    C_Ps = C_xs.index_select(-2, P)
    SxP = Sigma.index_select(-1, P)
    mean = torch.cat((mu.index_select(-1, P), s_mean), -1)
    cov = torch.cat((torch.cat((SxP.index_select(-2, P), C_Ps), -1), torch.cat((C_Ps.mT, s_cov), -1)), -2)
    return mean, cov, torch.cat((SxP, C_xs), -1)


_SPLITS: dict[tuple[int, tuple[int, ...], str], tuple[Tensor, Tensor]] = {}


def _split(n: int, angle_dims: tuple[int, ...], device: torch.device) -> tuple[Tensor, Tensor]:
    """Index tensors of the angle dims and the plain dims (memoised)."""
    key = (n, angle_dims, str(device))
    if key not in _SPLITS:
        plain = [i for i in range(n) if i not in set(angle_dims)]
        _SPLITS[key] = (torch.tensor(angle_dims, dtype=torch.long, device=device),
                        torch.tensor(plain, dtype=torch.long, device=device))
    return _SPLITS[key]


def saturate(m: Tensor, S: Tensor, mid: Tensor, half: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``u = mid + half (9 sin u~ + sin 3 u~) / 8`` for ``u~ ~ N(m, S)`` (``gSat``).

    The squashing function is smooth, odd and has range ``[-1, 1]`` (its maximum ``1`` at ``pi /
    2``). With ``z = [u~; 3 u~]`` and ``L = half [9 I, I] / 8``: ``u = mid + L sin z``, so the moments
    are :func:`sin_moments`; for any ``y`` with ``Cov[y, u~] = C``, ``Cov[y, u] = C G`` with
    ``G = [I, 3 I] diag(E[cos z]) L^T`` (Stein).

    Args:
        m: ``(..., m)``.
        S: ``(..., m, m)``.
        mid: ``(m,)`` centre of the action box.
        half: ``(m,)`` half its width.

    Returns:
        ``mean (..., m)``, ``cov (..., m, m)`` and ``G (..., m, m)``.
    """
    k = m.shape[-1]
    eye = torch.eye(k, dtype=m.dtype, device=m.device)
    zm = torch.cat((m, 3.0 * m), -1)
    zS = torch.cat((torch.cat((S, 3.0 * S), -1), torch.cat((3.0 * S, 9.0 * S), -1)), -2)
    s_mean, s_cov, ecos = sin_moments(zm, zS)
    L = torch.cat((9.0 * eye, eye), 1) * (half[:, None] / 8.0)  # (m, 2m)
    lift = torch.cat((eye, 3.0 * eye), 1)  # (m, 2m): z = lift^T u~
    G = (lift * ecos[..., None, :]) @ L.T
    return mid + s_mean @ L.T, L @ s_cov @ L.T, G


def squash(u: Tensor, mid: Tensor, half: Tensor) -> Tensor:
    """The saturation itself, ``mid + half (9 sin u + sin 3u) / 8`` (``(..., m)``)."""
    return mid + half * (9.0 * torch.sin(u) + torch.sin(3.0 * u)) / 8.0


# --------------------------------------------------------------------------------------------
# policies in moment form
# --------------------------------------------------------------------------------------------


class MomentPolicy(Protocol):
    """A deterministic policy ``u~ = pi(f)`` (before the saturation) in moment form."""

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``mean (..., m)``, ``cov (..., m, m)`` and ``V (..., F, m)`` (or ``(F, m)``, the same for every
        batch element) of ``pi(f)`` for ``f ~ N(mean (..., F), cov (..., F, F))``."""
        ...

    def bind(self) -> MomentPolicy:
        """The policy with what its moments need precomputed for one trajectory (or itself)."""
        ...


class LinearPolicy(nn.Module):
    """``pi(f) = W f + b``: exact moments ``W mu + b``, ``W S W^T``, ``V = W^T``.

    Args:
        feature_dim: F.
        action_dim: m.
    """

    def __init__(self, feature_dim: int, action_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(action_dim, feature_dim, dtype=torch.float64))
        self.bias = nn.Parameter(torch.zeros(action_dim, dtype=torch.float64))

    def reset(self, centre: Tensor, scale: Tensor, generator: torch.Generator) -> None:
        """Small random gains ``W_ij ~ N(0, 0.1^2) / scale_j`` and ``b`` cancelling ``W centre``.

        Args:
            centre: ``(F,)`` where the features lie (e.g. their data mean).
            scale: ``(F,)`` their spread.
            generator: the seeded generator.
        """
        with torch.no_grad():
            w = torch.randn(self.weight.shape, generator=generator, dtype=torch.float64) * 0.1
            self.weight.copy_(w / scale.clamp_min(1e-6))
            self.bias.copy_(-(self.weight @ centre))

    def bind(self) -> LinearPolicy:
        """Itself (nothing to precompute per trajectory)."""
        return self

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """See :class:`MomentPolicy`."""
        W = self.weight
        return mean @ W.T + self.bias, W @ cov @ W.T, W.T

    def forward(self, f: Tensor) -> Tensor:
        """``W f + b`` ``(..., m)``."""
        return f @ self.weight.T + self.bias


class RBFPolicy(nn.Module):
    """An RBF network as the posterior mean of a GP on pseudo-data (PILCO's ``congp``).

    ``pi_a(f) = k_a(f, C)^T beta_a``, ``beta_a = (K_a + sn^2 I)^-1 y_a`` with ``M`` centres ``C``,
    pseudo-targets ``y (M, m)`` and SE-ARD length-scales per action dim; ``s^2 = 1`` and ``sn^2 =
    10^-4`` are fixed (pilco-matlab's cart-pole policy). Its moments are moment matching of the
    GP's mean function (pilco-matlab's ``gp2``). Parameters: the centres, the pseudo-targets and the
    log length-scales, all float64.

    Args:
        feature_dim: F.
        action_dim: m.
        n_basis: M.
    """

    signal_var = 1.0
    noise_var = 1e-4

    def __init__(self, feature_dim: int, action_dim: int, n_basis: int = 50) -> None:
        super().__init__()
        if n_basis < 1:
            raise ValueError(f"n_basis must be >= 1, got {n_basis}")
        f64 = torch.float64
        self.centres = nn.Parameter(torch.zeros(n_basis, feature_dim, dtype=f64))
        self.targets = nn.Parameter(torch.zeros(n_basis, action_dim, dtype=f64))
        self.log_lengthscales = nn.Parameter(torch.zeros(action_dim, feature_dim, dtype=f64))

    def reset(self, centres: Tensor, scale: Tensor, generator: torch.Generator) -> None:
        """Centres at given points, pseudo-targets ``N(0, 0.1^2)``, length-scales ``scale``.

        Args:
            centres: ``(M, F)`` e.g. features of visited states.
            scale: ``(F,)`` the features' spread.
            generator: the seeded generator.
        """
        with torch.no_grad():
            self.centres.copy_(centres)
            draw = torch.randn(self.targets.shape, generator=generator, dtype=torch.float64)
            self.targets.copy_(0.1 * draw)
            self.log_lengthscales.copy_(scale.clamp_min(1e-3).log().expand_as(self.log_lengthscales))

    def posterior(self) -> GPPosterior:
        """The network in the GP's support form (``W = 0``: the mean function has no variance)."""
        m, M = self.targets.shape[1], self.centres.shape[0]
        ls = self.log_lengthscales.exp()
        sf2 = self.centres.new_full((m,), self.signal_var)
        sn2 = self.centres.new_full((m,), self.noise_var)
        K = se_kernel(self.centres, self.centres, ls, sf2)
        K = K + sn2[:, None, None] * torch.eye(M, dtype=K.dtype, device=K.device)
        L = safe_cholesky(K)
        beta = torch.cholesky_solve(self.targets.T[..., None], L)[..., 0]  # (m, M)
        zeros = K.new_zeros(m, M, M)
        return GPPosterior(self.centres, beta, zeros, ls, sf2, sn2, None)

    def bind(self) -> BoundRBF:
        """The network with its posterior formed once (one Cholesky for a whole trajectory)."""
        return BoundRBF(self.posterior())

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """See :class:`MomentPolicy`."""
        return self.bind().moments(mean, cov)

    def forward(self, f: Tensor) -> Tensor:
        """``pi(f) (..., m)``."""
        post = self.posterior()
        F = post.inputs.shape[1]
        k = se_kernel(f.reshape(-1, F), post.inputs, post.lengthscales, post.signal_var)  # (m, B, M)
        out = (k * post.beta[:, None, :]).sum(-1).T
        return out.reshape(*f.shape[:-1], -1)


def mean_function_moments(post: GPPosterior, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of a GP's posterior mean ``k(f, Z)^T beta`` for ``f ~ N(mean, cov)`` (``gp2``).

    The same quantities as ``moment_match(..., io="scaled", mean_function=True)``, written for a
    handful of outputs and a small support as ~30 batched, autograd-differentiable ops (all ``E^2``
    output pairs at once, no pair loop): what an RBF policy needs with gradients w.r.t. its centres,
    weights and length-scales, once per step of a trajectory. With ``nu_i = z_i - mean``,
    ``zeta_a = Lambda_a^-1 nu``, ``T_ab = R_ab^-1 cov``::

        log Q_ab,ij = log k_a(z_i, mean) + log k_b(z_j, mean) - log|R_ab| / 2
                      + (zeta_ai + zeta_bj)^T T_ab (zeta_ai + zeta_bj) / 2

    Args:
        post: ``inputs (M, F)``, ``beta (E, M)``, ``lengthscales (E, F)``, ``signal_var (E,)``.
        mean: ``(..., F)``.
        cov: ``(..., F, F)``.

    Returns:
        ``mean (..., E)``, ``cov (..., E, E)`` and ``V (..., F, E)``.
    """
    Z, beta, ls, sf2 = post.inputs, post.beta, post.lengthscales, post.signal_var
    F = Z.shape[1]
    eye = torch.eye(F, dtype=mean.dtype, device=mean.device)
    il = 1.0 / ls  # (E, F)
    nu = Z - mean[..., None, :]  # (..., M, F)
    inn = nu[..., None, :, :] * il[:, None, :]  # (..., E, M, F): Lambda^-1/2 nu
    # mean and V: B = Lambda^-1/2 cov Lambda^-1/2 + I
    LB = torch.linalg.cholesky(il[:, :, None] * cov[..., None, :, :] * il[:, None, :] + eye)  # (..., E, F, F)
    t = torch.cholesky_solve(inn.mT, LB).mT  # (..., E, M, F): B^-1 inn
    half_logdet = torch.diagonal(LB, dim1=-2, dim2=-1).log().sum(-1)  # (..., E)
    # (..., E, M):
    lb = torch.exp(sf2.log()[:, None] - half_logdet[..., None] - 0.5 * (inn * t).sum(-1)) * beta
    m = lb.sum(-1)
    V = ((lb[..., None, :] @ t)[..., 0, :] * il).mT  # (..., F, E)
    # covariance: all pairs (a, b); Rt = P cov P + I, P = (Lambda_a^-1 + Lambda_b^-1)^1/2
    root = (il[:, None, :] ** 2 + il[None, :, :] ** 2).sqrt()  # (E, E, F)
    LR = torch.linalg.cholesky(root[..., :, None] * cov[..., None, None, :, :] * root[..., None, :] + eye)
    T = (eye - torch.cholesky_inverse(LR)) / (root[..., :, None] * root[..., None, :])  # (..., E, E, F, F)
    zeta = nu[..., None, :, :] * (il * il)[:, None, :]  # (..., E, M, F)
    log_k = sf2.log()[:, None] - 0.5 * (inn * inn).sum(-1)  # (..., E, M)
    za, zb = zeta[..., :, None, :, :], zeta[..., None, :, :, :]  # (..., E, 1, M, F), (..., 1, E, M, F)
    zaT = za @ T  # (..., E, E, M, F): zeta_a T_ab
    zbT = zb @ T  # (..., E, E, M, F): zeta_b T_ab (T symmetric)
    u = log_k[..., :, None, :] + 0.5 * (zaT * za).sum(-1) \
        - torch.diagonal(LR, dim1=-2, dim2=-1).log().sum(-1)[..., None]  # (..., E, E, M)
    v = log_k[..., None, :, :] + 0.5 * (zbT * zb).sum(-1)
    Q = torch.exp(zaT @ zb.mT + u[..., :, None] + v[..., None, :])  # (..., E, E, M, M)
    s = ((beta[:, None, :, None] * Q) * beta[None, :, None, :]).sum((-1, -2))  # (..., E, E)
    c = s - m[..., :, None] * m[..., None, :]
    return m, 0.5 * (c + c.mT), V


class BoundRBF:
    """An :class:`RBFPolicy` with its posterior fixed: what :func:`propagate` steps with (the
    moment-matching constants of the posterior are then memoised across the steps too)."""

    def __init__(self, post: GPPosterior) -> None:
        self.post = post

    def posterior(self) -> GPPosterior:
        """The fixed posterior."""
        return self.post

    def bind(self) -> BoundRBF:
        """Itself."""
        return self

    def moments(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """See :class:`MomentPolicy` (:func:`mean_function_moments`)."""
        return mean_function_moments(self.post, mean, cov)


# --------------------------------------------------------------------------------------------
# the cost
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SaturatingCost:
    """``c(x) = 1 - exp(-|C f(x) - t|^2 / (2 w^2))``: PILCO's saturating cost of a linear
    function of the features, e.g. the pole tip's distance to its upright position.

    Args:
        matrix: ``C`` as rows, ``(k, F)``.
        target: ``t (k,)``.
        width: ``w > 0``, in the units of ``C f``.
    """

    matrix: tuple[tuple[float, ...], ...]
    target: tuple[float, ...]
    width: float

    def __post_init__(self) -> None:
        rows = {len(r) for r in self.matrix}
        if len(rows) != 1 or len(self.target) != len(self.matrix):
            raise ValueError(f"SaturatingCost: matrix must be (k, F) and target (k,), got {self.matrix} "
                             f"and {self.target}")
        if not (math.isfinite(self.width) and self.width > 0):
            raise ValueError(f"SaturatingCost: width must be > 0, got {self.width}")

    @property
    def feature_dim(self) -> int:
        """F."""
        return len(self.matrix[0])

    def _tensors(self, like: Tensor) -> tuple[Tensor, Tensor]:
        key = (like.dtype, like.device)
        cache = self.__dict__.setdefault("_cache", {})  # frozen: memoised outside the fields
        if key not in cache:
            cache[key] = (torch.tensor(self.matrix, dtype=like.dtype, device=like.device),
                          torch.tensor(self.target, dtype=like.dtype, device=like.device))
        return cache[key]

    def __call__(self, f: Tensor) -> Tensor:
        """``c (...)`` of features ``f (..., F)``."""
        C, t = self._tensors(f)
        d = f @ C.T - t
        return -torch.expm1(-0.5 * (d * d).sum(-1) / self.width**2)

    def expected(self, mean: Tensor, cov: Tensor) -> Tensor:
        """``E[c]`` for ``f ~ N(mean (..., F), cov (..., F, F))`` (exact), ``(...)``."""
        C, t = self._tensors(mean)
        k = C.shape[0]
        W = torch.eye(k, dtype=mean.dtype, device=mean.device) / self.width**2
        return expected_saturating_cost(mean @ C.T, C @ cov @ C.T, W, t)

    def to_dict(self) -> dict[str, Any]:
        """Plain data."""
        return {"matrix": [list(r) for r in self.matrix], "target": list(self.target), "width": self.width}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SaturatingCost:
        """Inverts :meth:`to_dict`."""
        return cls(tuple(tuple(float(v) for v in r) for r in d["matrix"]),
                   tuple(float(v) for v in d["target"]),
                   float(d["width"]))


# --------------------------------------------------------------------------------------------
# the trajectory
# --------------------------------------------------------------------------------------------


class HasMoments(Protocol):
    """A GP dynamics model in moment form (:class:`~mbrl_agents.models.gp.GaussianProcess`)."""

    def posterior(self) -> GPPosterior:
        """Its support form."""
        ...


def step(gp: HasMoments, policy: MomentPolicy, mu: Tensor, Sigma: Tensor, angle_dims: Sequence[int],
         mid: Tensor, half: Tensor, include_noise: bool = True) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One moment-matched step ``N(mu, Sigma) -> N(mu', Sigma')`` (see the module notes).

    Args:
        gp: GP on inputs ``[f, u] (F + m)`` with outputs ``delta (n)``.
        policy: the policy before saturation.
        mu: ``(..., n)``.
        Sigma: ``(..., n, n)``.
        angle_dims: the angle dims of the state.
        mid: ``(m,)`` the action box's centre.
        half: ``(m,)`` its half width.
        include_noise: add the GP's noise variances to ``Cov[delta]``.

    Returns:
        ``mu' (..., n)``, ``Sigma' (..., n, n)`` and the features' moments of the start state ``mean
        (..., F)``, ``cov (..., F, F)``.
    """
    mf, Sf, Cxf = trig_features(mu, Sigma, angle_dims)
    mp, Sp, Vp = policy.moments(mf, Sf)
    mu_u, Su, G = saturate(mp, Sp, mid, half)
    VpG = Vp @ G  # (..., F, m): V of u w.r.t. f
    Cfu = Sf @ VpG
    m_in = torch.cat((mf, mu_u), -1)
    S_in = torch.cat((torch.cat((Sf, Cfu), -1), torch.cat((Cfu.mT, Su), -1)), -2)
    S_in = 0.5 * (S_in + S_in.mT)
    md, Sd, Vd = moment_match(gp, m_in, S_in, include_noise, io="scaled")
    C_x_in = torch.cat((Cxf, Cxf @ VpG), -1)  # (..., n, F + m): Cov[x, x~]
    C = C_x_in @ Vd  # (..., n, n): Cov[x, delta]
    S_next = Sigma + Sd + C + C.mT
    return mu + md, 0.5 * (S_next + S_next.mT), mf, Sf


def propagate(gp: HasMoments, policy: MomentPolicy, mu0: Tensor, Sigma0: Tensor, steps: int,
              angle_dims: Sequence[int], mid: Tensor, half: Tensor, cost: SaturatingCost,
              include_noise: bool = True) -> tuple[Trajectory, Tensor]:
    """``steps`` moment-matched steps from ``N(mu0, Sigma0)`` and the expected cost of each state.

    Differentiable w.r.t. the policy's parameters (and ``mu0``, ``Sigma0``): the gradient of
    ``costs.sum()`` is PILCO's analytic policy gradient.

    Args:
        mu0: ``(..., n)`` the start mean (leading dims: a batch of starts).
        Sigma0: ``(..., n, n)`` its covariance.

    Returns:
        The :class:`~mbrl_agents.models.trajectory.Trajectory` (``means (..., T + 1, n)``, ``covs
        (..., T + 1, n, n)``) and ``costs (..., T + 1)``, ``E[c(x_t)]`` for ``t = 0 .. T``.
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    mu, Sigma = mu0, Sigma0
    means, covs, costs = [mu], [Sigma], []
    for _ in range(steps):
        mu, Sigma, mf, Sf = step(gp, policy, mu, Sigma, angle_dims, mid, half, include_noise)
        costs.append(cost.expected(mf, Sf))
        means.append(mu)
        covs.append(Sigma)
    mf, Sf, _ = trig_features(mu, Sigma, angle_dims)
    costs.append(cost.expected(mf, Sf))
    return Trajectory(torch.stack(means, -2), torch.stack(covs, -3)), torch.stack(costs, -1)
