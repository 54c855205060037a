"""Gaussian-process regression with an SE-ARD kernel: one independent GP per output dim.

Notation: ``N`` training points, ``D`` input dims, ``E`` output dims, ``M`` support points (the
``N`` training inputs of the exact GP, or the inducing inputs of the sparse one). Output ``a`` has
length-scales ``l_a (D,)``, signal variance ``s_a^2`` and noise variance ``sn_a^2``::

    k_a(x, x') = s_a^2 exp(-1/2 sum_d (x_d - x'_d)^2 / l_ad^2),   y_a = f_a(x) + eps,  eps ~ N(0, sn_a^2)

with a zero prior mean (targets are normalised by :class:`~mbrl_agents.models.base.IOTransform`).

Own Cholesky code rather than GPyTorch: PILCO's moment matching
(:mod:`mbrl_agents.models.moment_matching`) needs the kernel's hyper-parameters and the
Cholesky-based quantities ``beta = (K + sn^2 I)^-1 y`` and ``(K + sn^2 I)^-1`` directly, per output
and differentiable w.r.t. the hyper-parameters. Own code exposes exactly those (as
:class:`GPPosterior`), has no lazy-tensor or likelihood indirection to unwrap, no extra dependency,
and is a few hundred lines. (``scripts/bench.py --only models_gp`` fits and predicts with GPyTorch
side by side, where it is installed: same optimum, predictions equal to ~1e-14 at equal
hyper-parameters.)

Speed: all ``E`` outputs are fitted at once, as ``(E, N, N)`` batches. The kernel is one batched
product of augmented factors and one in-place ``exp`` (:func:`se_kernel`). The exact log marginal
likelihood has an analytic gradient (:class:`_ExactLogML`: one ``cholesky_inverse`` and a few
``(E, N, N)`` passes instead of autograd through the Cholesky and the kernel), so an L-BFGS or Adam
iteration costs about one Cholesky and one inverse of the ``E`` kernel matrices.

Every predictor, exact or sparse, is written in the one form moment matching consumes::

    mean_a(x) = k_a(x, Z)^T beta_a,   var_a(x) = s_a^2 - k_a(x, Z)^T W_a k_a(x, Z) + sn_a^2

Exact: ``Z = X``, ``beta_a = (K_a + sn_a^2 I)^-1 y_a``, ``W_a = (K_a + sn_a^2 I)^-1``.

Sparse (used when ``N > max_points``): the variational free energy (VFE, Titsias 2009) bound is
maximised for the hyper-parameters, with ``M`` inducing inputs ``Z`` fixed at the centroids of a
seeded k-means of the (standardised) inputs; prediction is the matching DTC/VFE predictor,
``Sigma_a = (K_uu + K_uf K_fu / sn^2)^-1``, ``beta_a = Sigma_a K_uf y_a / sn^2``,
``W_a = K_uu^-1 - Sigma_a``. With ``Z = X`` it reduces to the exact GP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from mbrl_agents.models.base import IOTransform
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.moment_matching import moment_match as _moment_match

_LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class GPConfig:
    """Settings of :class:`GaussianProcess`."""

    noise_floor: float = 1e-6
    """Smallest noise variance used (the fitted or set one is clamped to it)."""
    jitter: float = 1e-10
    """First relative diagonal jitter added when a Cholesky fails (times ``mean(diag)``); it grows
    tenfold per retry, up to ``max_jitter_tries`` retries."""
    max_jitter_tries: int = 8
    """Number of jitter retries before a Cholesky failure is reported."""
    optimizer: Literal["lbfgs", "adam"] = "lbfgs"
    """Optimiser of the log hyper-parameters: L-BFGS (strong Wolfe line search) or Adam."""
    iterations: int = 100
    """L-BFGS iterations (``max_iter``) or Adam steps."""
    learning_rate: float = 0.05
    """Adam step size (L-BFGS uses 1 with its line search)."""
    max_points: int = 1000
    """Largest ``N`` fitted exactly; beyond it the sparse (VFE) GP is used."""
    inducing_points: int = 200
    """Number ``M`` of inducing inputs of the sparse GP."""
    kmeans_iterations: int = 15
    """Lloyd iterations choosing the inducing inputs (0: a random subset of the data)."""
    seed: int = 0
    """Seed of the inducing-input choice."""
    max_snr: float | None = None
    """Soft cap on the signal-to-noise ratio ``s_a / sn_a`` (None: none): the fit minimises
    ``-log ML + curb`` with pilco-matlab's ``hypCurb`` penalty ``sum ((log s - log sn) /
    log max_snr)^p``, about 0 below the cap and steep above it. For noise-free data (a simulator)
    the marginal likelihood drives ``sn`` towards the floor, and PILCO's policies then exploit a
    model that is over-confident between the data; PILCO uses 500."""
    max_lengthscale_ratio: float | None = None
    """Soft cap on ``l_ad / std(x_d)`` (None: none), the same penalty as ``max_snr`` (PILCO: 100):
    a length-scale far beyond the data's spread switches an input off for good."""
    curb_power: int = 30
    """The (even) power ``p`` of the penalties."""


@dataclass(frozen=True)
class GPPosterior:
    """What prediction and moment matching need, differentiable w.r.t. the hyper-parameters."""

    inputs: Tensor
    """``(M, D)`` support inputs ``Z`` (training inputs, or inducing inputs when sparse)."""
    beta: Tensor
    """``(E, M)`` weights: ``(K + sn^2 I)^-1 y`` per output (exact)."""
    inv_kernel: Tensor
    """``(E, M, M)`` ``W``: ``(K + sn^2 I)^-1`` per output (exact), ``K_uu^-1 - Sigma`` (sparse)."""
    lengthscales: Tensor
    """``(E, D)`` ARD length-scales ``l``."""
    signal_var: Tensor
    """``(E,)`` signal variances ``s^2``."""
    noise_var: Tensor
    """``(E,)`` noise variances ``sn^2`` (floored)."""
    chol: Tensor | None
    """``(E, M, M)`` lower Cholesky factor of ``K + sn^2 I`` (exact GP only, else None)."""
    cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    """Quantities derived from this posterior, memoised by their consumers (e.g. moment matching's
    per-posterior constants, and :meth:`to`'s converted copies); empty on a fresh posterior."""

    def to(self, like: Tensor) -> GPPosterior:
        """This posterior in the dtype and on the device of ``like`` (itself if they match; a
        converted copy, memoised in :attr:`cache`, otherwise)."""
        if self.beta.dtype == like.dtype and self.beta.device == like.device:
            return self
        key = f"to:{like.dtype}:{like.device}"
        if key in self.cache:
            return self.cache[key]

        def c(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.to(dtype=like.dtype, device=like.device)

        def t(x: Tensor) -> Tensor:
            return x.to(dtype=like.dtype, device=like.device)

        out = GPPosterior(t(self.inputs), t(self.beta), t(self.inv_kernel), t(self.lengthscales),
                          t(self.signal_var), t(self.noise_var), c(self.chol))
        self.cache[key] = out
        return out


def se_kernel(x1: Tensor, x2: Tensor, lengthscales: Tensor, signal_var: Tensor) -> Tensor:
    """SE-ARD kernel matrices, one per output.

    The exponent ``log s^2 - |a_i - b_j|^2 / 2`` (``a = x1 / l``, ``b = x2 / l``) is one batched
    matrix product of augmented factors, ``[a, -|a|^2/2, 1] . [b, 1, log s^2 - |b|^2/2]``, followed
    by one in-place ``exp``: two passes over the ``(E, N1, N2)`` result. Differentiable.

    Args:
        x1: ``(N1, D)``.
        x2: ``(N2, D)``.
        lengthscales: ``(E, D)``.
        signal_var: ``(E,)``.

    Returns:
        ``(E, N1, N2)``.
    """
    a = x1[None] / lengthscales[:, None, :]  # (E, N1, D)
    b = x2[None] / lengthscales[:, None, :]  # (E, N2, D)
    left = torch.cat((a, -0.5 * (a * a).sum(-1, keepdim=True), torch.ones_like(a[..., :1])), -1)
    right = torch.cat((b, torch.ones_like(b[..., :1]),
                       signal_var.log()[:, None, None] - 0.5 * (b * b).sum(-1, keepdim=True)), -1)
    return (left @ right.transpose(-1, -2)).exp_()


def safe_cholesky(A: Tensor, jitter: float = 1e-10, tries: int = 8) -> Tensor:
    """Lower Cholesky factor of SPD ``A (..., n, n)``, adding growing diagonal jitter if needed.

    Raises:
        torch.linalg.LinAlgError: if even the largest jitter fails (non-finite ``A``).
    """
    L, info = torch.linalg.cholesky_ex(A)
    if not bool((info > 0).any()):
        return L
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    scale = torch.diagonal(A, dim1=-2, dim2=-1).detach().abs().mean(-1).clamp_min(1e-12)
    eps = jitter
    for _ in range(tries):
        L, info = torch.linalg.cholesky_ex(A + (eps * scale)[..., None, None] * eye)
        if not bool((info > 0).any()):
            return L
        eps *= 10
    raise torch.linalg.LinAlgError(f"Cholesky failed even with relative jitter {eps / 10:g}")


class _ExactLogML(torch.autograd.Function):
    """Exact log marginal likelihood per output with its analytic gradient.

    Forward: one batched Cholesky of ``K_a + sn_a^2 I (E, N, N)``. Backward, with
    ``A_a = alpha_a alpha_a^T - (K_a + sn_a^2 I)^-1`` and ``B_a = A_a o K_a`` (``o``: elementwise)::

        d lml_a / d sn_a^2 = tr(A_a) / 2,       d lml_a / d s_a^2 = sum(B_a) / (2 s_a^2),
        d lml_a / d l_ad   = sum_ij B_a,ij (x_id - x_jd)^2 / (2 l_ad^3)
                           = (2 r_a . x_d^2 - 2 x_d^T B_a x_d) / (2 l_ad^3),   r_a = B_a 1,

    i.e. one ``cholesky_inverse``, a few passes over ``(E, N, N)`` and one ``(E, N, N) @ (N, D)``
    product, instead of autograd through the Cholesky and the kernel's graph.
    """

    @staticmethod
    def forward(ctx: Any, lengthscales: Tensor, signal_var: Tensor, noise_var: Tensor, X: Tensor,
                Y: Tensor, jitter: float, tries: int) -> Tensor:
        """``lml (E,)`` for ``lengthscales (E, D)``, ``signal_var (E,)``, ``noise_var (E,)``, inputs
        ``X (N, D)`` (best centred: the kernel is translation invariant) and targets ``Y (N, E)``."""
        N = X.shape[0]
        K = se_kernel(X, X, lengthscales, signal_var)  # (E, N, N) noise-free
        Kn = K.clone()
        Kn.diagonal(dim1=-2, dim2=-1).add_(noise_var[:, None])
        L = safe_cholesky(Kn, jitter, tries)
        y = Y.T  # (E, N)
        alpha = torch.cholesky_solve(y[..., None], L)[..., 0]
        logdet = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        ctx.save_for_backward(K, L, alpha, lengthscales, signal_var, X)
        return -0.5 * (y * alpha).sum(-1) - logdet - 0.5 * N * _LOG_2PI

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        K, L, alpha, ls, sf2, X = ctx.saved_tensors
        A = torch.baddbmm(torch.cholesky_inverse(L), alpha[:, :, None], alpha[:, None, :], beta=-1.0)
        d_noise = 0.5 * torch.diagonal(A, dim1=-2, dim2=-1).sum(-1)  # (E,)
        B = A.mul_(K)  # (E, N, N), symmetric
        d_signal = 0.5 * B.sum((-1, -2)) / sf2
        r = B.sum(-1)  # (E, N)
        quad = r @ (X * X) - (X[None] * (B @ X)).sum(-2)  # (E, D): sum_ij B_ij (x_i - x_j)^2 / 2
        d_ls = quad / ls ** 3
        return grad[:, None] * d_ls, grad * d_signal, grad * d_noise, None, None, None, None


def _check_finite(name: str, t: Tensor) -> None:
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        cols = bad.any(0).nonzero().flatten().tolist()
        detail = ", ".join(f"{name}[:, {c}] ({int(bad[:, c].sum())} rows)" for c in cols)
        raise DataError(f"non-finite values (NaN/inf) in {detail}, first at row "
                        f"{int(bad.any(1).nonzero()[0])}")


class GaussianProcess:
    """Independent SE-ARD GPs per output dim, exact up to ``max_points`` and sparse (VFE) beyond.

    Hyper-parameters are held as log values ``log_lengthscales (E, D)``, ``log_signal_var (E,)``
    and ``log_noise_var (E,)``; set ``requires_grad`` on them (see :meth:`parameters`) to
    differentiate predictions or moments w.r.t. them.

    Args:
        config: settings.
    """

    def __init__(self, config: GPConfig | None = None) -> None:
        self.config = config or GPConfig()
        c = self.config
        if c.noise_floor <= 0 or c.iterations < 0 or c.inducing_points < 1:
            raise ValueError(f"bad GPConfig {c}")
        if any(v is not None and v <= 1 for v in (c.max_snr, c.max_lengthscale_ratio)) or c.curb_power % 2:
            raise ValueError(f"GPConfig: max_snr and max_lengthscale_ratio must be > 1 and curb_power even, "
                             f"got {c}")
        self.X: Tensor | None = None
        self.Y: Tensor | None = None
        self.Z: Tensor | None = None
        self.log_lengthscales: Tensor | None = None
        self.log_signal_var: Tensor | None = None
        self.log_noise_var: Tensor | None = None
        self._cache: GPPosterior | None = None

    # ----------------------------------------------------------------------------------- state
    @property
    def fitted(self) -> bool:
        """Whether training data and hyper-parameters are set."""
        return self.X is not None and self.log_lengthscales is not None

    @property
    def sparse(self) -> bool:
        """Whether the sparse (VFE) predictor is used (``N > max_points``)."""
        return self.Z is not None

    @property
    def input_dim(self) -> int:
        """D."""
        return self._data()[0].shape[1]

    @property
    def output_dim(self) -> int:
        """E."""
        return self._data()[1].shape[1]

    def parameters(self) -> list[Tensor]:
        """The log hyper-parameters ``[log_lengthscales, log_signal_var, log_noise_var]``."""
        if self.log_lengthscales is None or self.log_signal_var is None or self.log_noise_var is None:
            raise RuntimeError("GaussianProcess is not fitted: call fit(X, Y) first")
        return [self.log_lengthscales, self.log_signal_var, self.log_noise_var]

    @property
    def lengthscales(self) -> Tensor:
        """``(E, D)``."""
        return self.parameters()[0].exp()

    @property
    def signal_var(self) -> Tensor:
        """``(E,)``."""
        return self.parameters()[1].exp()

    @property
    def noise_var(self) -> Tensor:
        """``(E,)``, clamped to the noise floor."""
        return self.parameters()[2].exp().clamp_min(self.config.noise_floor)

    def _data(self) -> tuple[Tensor, Tensor]:
        if self.X is None or self.Y is None:
            raise RuntimeError("GaussianProcess is not fitted: call fit(X, Y) first")
        return self.X, self.Y

    # ------------------------------------------------------------------------------------ data
    def set_data(self, X: Tensor, Y: Tensor) -> None:
        """Checks and stores training data (float64), chooses inducing inputs, initialises
        hyper-parameters if there are none of matching shape.

        Args:
            X: ``(N, D)`` inputs.
            Y: ``(N, E)`` targets.

        Raises:
            DataError: on non-2-D or mismatched shapes, fewer than 2 points, or NaN/inf (naming
                the column).
        """
        X = torch.as_tensor(X).detach().to(torch.float64)
        Y = torch.as_tensor(Y).detach().to(torch.float64)
        if X.dim() != 2 or Y.dim() != 2:
            raise DataError(f"X must be (N, D) and Y (N, E), got {tuple(X.shape)} and {tuple(Y.shape)}")
        if X.shape[0] != Y.shape[0]:
            raise DataError(f"X has {X.shape[0]} rows but Y has {Y.shape[0]}")
        if X.shape[0] < 2:
            raise DataError(f"a GP needs at least 2 training points, got {X.shape[0]}")
        if X.shape[1] < 1 or Y.shape[1] < 1:
            raise DataError(f"X and Y need at least one column, got {tuple(X.shape)} and {tuple(Y.shape)}")
        _check_finite("X", X)
        _check_finite("Y", Y)
        self.X, self.Y = X, Y
        N, D = X.shape
        E = Y.shape[1]
        self.Z = self._inducing(X) if N > self.config.max_points else None
        ll = self.log_lengthscales
        if ll is None or ll.shape != (E, D):
            sx = X.std(0).clamp_min(1e-3)
            vy = Y.var(0).clamp_min(1e-6)
            self.log_lengthscales = sx.log().expand(E, D).clone()
            self.log_signal_var = vy.log()
            self.log_noise_var = (vy / 100).clamp_min(self.config.noise_floor).log()
        self._cache = None

    def _inducing(self, X: Tensor) -> Tensor:
        """``(M, D)`` inducing inputs: k-means centroids (seeded) of the standardised inputs."""
        M = min(self.config.inducing_points, X.shape[0])
        g = torch.Generator().manual_seed(self.config.seed)
        mu, sd = X.mean(0), X.std(0).clamp_min(1e-12)
        Xs = (X - mu) / sd
        C = Xs[torch.randperm(X.shape[0], generator=g)[:M]].clone()
        for _ in range(self.config.kmeans_iterations):
            assign = torch.cdist(Xs, C).argmin(1)
            counts = torch.bincount(assign, minlength=M).to(X.dtype)
            sums = torch.zeros_like(C).index_add_(0, assign, Xs)
            C = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], C)
        return C * sd + mu

    def set_hyperparameters(self, lengthscales: Tensor | float, signal_var: Tensor | float,
                            noise_var: Tensor | float) -> None:
        """Sets hyper-parameters explicitly (broadcast to ``(E, D)``, ``(E,)``, ``(E,)``).

        Needs data (:meth:`set_data` or :meth:`fit`) for ``D`` and ``E``.
        """
        X, Y = self._data()
        E, D = Y.shape[1], X.shape[1]
        f64 = torch.float64
        ls = torch.as_tensor(lengthscales, dtype=f64).expand(E, D)
        sf = torch.as_tensor(signal_var, dtype=f64).expand(E)
        sn = torch.as_tensor(noise_var, dtype=f64).expand(E)
        if bool((ls <= 0).any() or (sf <= 0).any() or (sn <= 0).any()):
            raise ValueError("length-scales and variances must be positive")
        self.log_lengthscales = ls.log().clone()
        self.log_signal_var = sf.log().clone()
        self.log_noise_var = sn.log().clone()
        self._cache = None

    # --------------------------------------------------------------------------------- fitting
    def log_marginal_likelihood(self) -> Tensor:
        """Log marginal likelihood summed over outputs (the VFE lower bound when sparse); scalar,
        differentiable w.r.t. the log hyper-parameters."""
        X, Y = self._data()
        ls, sf2, sn2 = self.lengthscales, self.signal_var, self.noise_var
        N = X.shape[0]
        y = Y.T  # (E, N)
        c = self.config
        if self.Z is None:
            lml = _ExactLogML.apply(ls, sf2, sn2, X - X.mean(0), Y, c.jitter, c.max_jitter_tries)
            return lml.sum()
        Lu, A, LB, cvec = self._sparse_factors()
        logdet_B = torch.log(torch.diagonal(LB, dim1=-2, dim2=-1)).sum(-1)
        lml = (-0.5 * N * (_LOG_2PI + sn2.log()) - logdet_B - 0.5 * (y * y).sum(-1) / sn2
               + 0.5 * (cvec * cvec).sum(-1))
        trace = -0.5 * (N * sf2 / sn2 - (A * A).sum((-1, -2)))
        return (lml + trace).sum()

    def curb(self) -> Tensor:
        """The hyper-parameter penalty of ``max_snr`` / ``max_lengthscale_ratio`` (scalar; 0 without)."""
        c = self.config
        ll, lsf2, lsn2 = self.parameters()
        pen = ll.new_zeros(())
        if c.max_snr is not None:
            pen = pen + ((0.5 * (lsf2 - lsn2)) / math.log(c.max_snr)).pow(c.curb_power).sum()
        if c.max_lengthscale_ratio is not None:
            X, _ = self._data()
            log_sx = X.std(0).clamp_min(1e-6).log()
            pen = pen + ((ll - log_sx) / math.log(c.max_lengthscale_ratio)).pow(c.curb_power).sum()
        return pen

    def _sparse_factors(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``Lu = chol(K_uu)``, ``A = Lu^-1 K_uf / sn``, ``LB = chol(I + A A^T)``, ``c = LB^-1 A y / sn``."""
        X, Y = self._data()
        assert self.Z is not None
        Z, ls, sf2, sn2 = self.Z, self.lengthscales, self.signal_var, self.noise_var
        M = Z.shape[0]
        eye = torch.eye(M, dtype=X.dtype)
        sn = sn2.sqrt()[:, None, None]
        Lu = safe_cholesky(se_kernel(Z, Z, ls, sf2) + 1e-8 * sf2[:, None, None] * eye,
                           self.config.jitter, self.config.max_jitter_tries)
        A = torch.linalg.solve_triangular(Lu, se_kernel(Z, X, ls, sf2), upper=False) / sn
        LB = safe_cholesky(eye + A @ A.transpose(-1, -2), self.config.jitter, self.config.max_jitter_tries)
        cvec = torch.linalg.solve_triangular(LB, A @ Y.T[..., None], upper=False)[..., 0] / sn[..., 0]
        return Lu, A, LB, cvec

    def fit(self, X: Tensor, Y: Tensor) -> dict[str, float]:
        """Stores the data and maximises the log marginal likelihood (VFE bound when sparse) over
        the log hyper-parameters, all outputs at once.

        Args:
            X: ``(N, D)`` inputs.
            Y: ``(N, E)`` targets.

        Returns:
            ``{"log_ml_before", "log_ml_after", "n_points", "sparse", "evaluations"}`` (log ML summed
            over outputs; ``evaluations``: log-ML-and-gradient evaluations the optimiser made).

        Raises:
            DataError: see :meth:`set_data`.
        """
        self.set_data(X, Y)
        params = [p.detach().clone().requires_grad_(True) for p in self.parameters()]
        self.log_lengthscales, self.log_signal_var, self.log_noise_var = params
        N = self._data()[0].shape[0]
        with torch.no_grad():
            before = float(self.log_marginal_likelihood())
            before_objective = before - float(self.curb())
        start = [p.detach().clone() for p in params]
        evaluations = 0

        def loss() -> Tensor:
            nonlocal evaluations
            evaluations += 1
            return (self.curb() - self.log_marginal_likelihood()) / N

        c = self.config
        if c.iterations > 0:
            if c.optimizer == "lbfgs":
                opt: torch.optim.Optimizer = torch.optim.LBFGS(
                    params, lr=1.0, max_iter=c.iterations, line_search_fn="strong_wolfe")

                def closure() -> Tensor:
                    opt.zero_grad()
                    value = loss()
                    value.backward()
                    return value

                try:
                    opt.step(closure)  # type: ignore[arg-type]
                except torch.linalg.LinAlgError:
                    pass  # an extreme line-search trial: keep the best point found below
            elif c.optimizer == "adam":
                opt = torch.optim.Adam(params, lr=c.learning_rate)
                for _ in range(c.iterations):
                    opt.zero_grad()
                    loss().backward()
                    opt.step()
            else:
                raise ValueError(f"unknown optimizer {c.optimizer!r}")
        final = [p.detach().clone() for p in params]
        self.log_lengthscales, self.log_signal_var, self.log_noise_var = final
        try:
            with torch.no_grad():
                after = float(self.log_marginal_likelihood())
                after_objective = after - float(self.curb())
        except torch.linalg.LinAlgError:
            after = after_objective = -math.inf
        if not math.isfinite(after_objective) or after_objective < before_objective:
            self.log_lengthscales, self.log_signal_var, self.log_noise_var = start
            after = before
        self._cache = None
        return {"log_ml_before": before, "log_ml_after": after, "n_points": float(N),
                "sparse": float(self.sparse), "evaluations": float(evaluations)}

    # ------------------------------------------------------------------------------ prediction
    def posterior(self) -> GPPosterior:
        """Support inputs, ``beta``, ``W`` and hyper-parameters (float64); cached unless a
        hyper-parameter requires grad (then rebuilt, differentiably, on every call)."""
        grad = any(p.requires_grad for p in self.parameters())
        if self._cache is not None and not grad:
            return self._cache
        X, Y = self._data()
        ls, sf2, sn2 = self.lengthscales, self.signal_var, self.noise_var
        c = self.config
        if self.Z is None:
            N = X.shape[0]
            K = se_kernel(X, X, ls, sf2) + sn2[:, None, None] * torch.eye(N, dtype=X.dtype)
            L = safe_cholesky(K, c.jitter, c.max_jitter_tries)
            beta = torch.cholesky_solve(Y.T[..., None], L)[..., 0]
            W = torch.cholesky_inverse(L)
            post = GPPosterior(X, beta, W, ls, sf2, sn2, L)
        else:
            Lu, _, LB, cvec = self._sparse_factors()
            M = self.Z.shape[0]
            eye = torch.eye(M, dtype=X.dtype)
            # beta = Lu^-T LB^-T c;  W = Lu^-T (I - B^-1) Lu^-1
            v = torch.linalg.solve_triangular(LB.transpose(-1, -2), cvec[..., None], upper=True)
            beta = torch.linalg.solve_triangular(Lu.transpose(-1, -2), v, upper=True)[..., 0]
            inner = eye - torch.cholesky_inverse(LB)
            iLu = torch.linalg.solve_triangular(Lu, eye.expand_as(Lu), upper=False)
            W = iLu.transpose(-1, -2) @ inner @ iLu
            post = GPPosterior(self.Z, beta, 0.5 * (W + W.transpose(-1, -2)), ls, sf2, sn2, None)
        if not grad:
            self._cache = post
        return post

    def predict(self, X: Tensor, include_noise: bool = True) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance at test inputs; differentiable w.r.t. ``X`` and the
        hyper-parameters.

        Args:
            X: ``(..., D)`` test inputs.
            include_noise: add the noise variance (predict ``y``, not the latent ``f``).

        Returns:
            ``mean (..., E)`` and ``var (..., E)``.
        """
        post = self.posterior().to(X)
        D = post.inputs.shape[1]
        if X.shape[-1] != D:
            raise ValueError(f"X must have {D} columns, got shape {tuple(X.shape)}")
        batch = X.shape[:-1]
        k = se_kernel(X.reshape(-1, D), post.inputs, post.lengthscales, post.signal_var)  # (E, B, M)
        mean = (k * post.beta[:, None, :]).sum(-1)
        if post.chol is not None:
            v = torch.linalg.solve_triangular(post.chol, k.transpose(-1, -2), upper=False)
            reduce = (v * v).sum(-2)
        else:
            reduce = ((k @ post.inv_kernel) * k).sum(-1)
        var = (post.signal_var[:, None] - reduce).clamp_min(0.0)
        if include_noise:
            var = var + post.noise_var[:, None]
        E = mean.shape[0]
        return mean.T.reshape(*batch, E), var.T.reshape(*batch, E)

    def moment_match(
        self, mu: Tensor, Sigma: Tensor, include_noise: bool = True
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments for a Gaussian input; see :func:`mbrl_agents.models.moment_matching.moment_match`."""
        return _moment_match(self, mu, Sigma, include_noise)

    # ------------------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Data, inducing inputs and log hyper-parameters (the config is not included)."""
        return {"X": self.X, "Y": self.Y, "Z": self.Z,
                "log_lengthscales": None if self.log_lengthscales is None else self.log_lengthscales.detach(),
                "log_signal_var": None if self.log_signal_var is None else self.log_signal_var.detach(),
                "log_noise_var": None if self.log_noise_var is None else self.log_noise_var.detach()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.X, self.Y, self.Z = state["X"], state["Y"], state["Z"]
        self.log_lengthscales = state["log_lengthscales"]
        self.log_signal_var = state["log_signal_var"]
        self.log_noise_var = state["log_noise_var"]
        self._cache = None


class GPDynamics:
    """A :class:`GaussianProcess` as a :class:`~mbrl_agents.models.base.ForwardModel` of ``x' | x, u``.

    Inputs and delta targets go through :class:`~mbrl_agents.models.base.IOTransform` (angle
    features, normalisation), so the GP sees ``z = normalise(features(x), u)`` and fits
    ``normalise(x' - x)``, one SE-ARD GP per state dim; predictions are mapped back to states.

    Args:
        state_dim: n.
        action_dim: m.
        config: the GP's settings.
        angle_dims: state dims that are angles (radians).
    """

    def __init__(self, state_dim: int, action_dim: int, config: GPConfig | None = None,
                 angle_dims: tuple[int, ...] = ()) -> None:
        self.n, self.m = int(state_dim), int(action_dim)
        self.transform = IOTransform(self.n, self.m, angle_dims)
        self.gp = GaussianProcess(config)

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` (or :meth:`load_state_dict`) has run."""
        return self.gp.fitted

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits the normalisation, then the GP's hyper-parameters by marginal likelihood.

        Returns:
            The GP's metrics (``log_ml_before``, ``log_ml_after``, ``n_points``, ``sparse``) and
            ``train_rmse_delta_frac`` (RMSE of the predicted delta over its std, all dims).
        """
        if data.state_dim != self.n or data.action_dim != self.m:
            raise DataError(f"data have n = {data.state_dim}, m = {data.action_dim}; the model was built "
                            f"for n = {self.n}, m = {self.m}")
        d = data.to(torch.float64)
        self.transform.fit(d)
        Z = self.transform.inputs(d.obs, d.act)
        Y = self.transform.targets(d.obs, d.next_obs)
        metrics = {k: float(v) for k, v in self.gp.fit(Z, Y).items()}
        with torch.no_grad():
            mean, _ = self.gp.predict(Z)
        metrics["train_rmse_delta_frac"] = float((mean - Y).pow(2).mean().sqrt())
        return metrics

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Next-state mean and variance ``(..., n)`` (noise included); differentiable, batched."""
        if not self.fitted:
            raise RuntimeError("GPDynamics is not fitted: call fit(data) first")
        mean, var = self.gp.predict(self.transform.inputs(x, u))
        return self.transform.next_state(x, mean, var)

    def predict_mean(self, x: Tensor, u: Tensor) -> Tensor:
        """The predictive mean only ``(..., n)``."""
        return self.predict(x, u)[0]

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One draw ``(..., n)`` from the (independent per dim) predictive Gaussian."""
        mean, var = self.predict(x, u)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + var.sqrt() * eps

    def state_dict(self) -> dict[str, Any]:
        """Transform and GP state (tensors and plain data)."""
        return {"transform": self.transform.state_dict(), "gp": self.gp.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.transform = IOTransform.from_state_dict(state["transform"])
        self.gp.load_state_dict(state["gp"])
