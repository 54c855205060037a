"""Linear forward model x' = A x + B u + c + w, w ~ N(0, Sigma), by (ridge) least squares.

Notation: ``x (..., n)``, ``u (..., m)``; ``A (n, n)``, ``B (n, m)``, ``c (n,)``, ``Sigma (n, n)``.
The model works in raw coordinates (no delta targets or angle features), so that ``(A, B, c)``
are the system matrices LQR needs.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from mbrl_agents.models.data import DataError, Transitions


class LinearModel:
    """Least-squares fit of ``x' = A x + B u + c`` with a residual noise covariance.

    Args:
        ridge: Tikhonov weight on ``A`` and ``B`` (not on ``c``) in standardised input
            coordinates, relative to the number of transitions; 0 solves plain least squares (by
            SVD, robust to rank deficiency).
        noise_floor: added to the diagonal of the residual covariance (keeps it positive definite).
    """

    def __init__(self, ridge: float = 0.0, noise_floor: float = 1e-12) -> None:
        if ridge < 0 or noise_floor < 0:
            raise ValueError(f"ridge and noise_floor must be >= 0, got {ridge}, {noise_floor}")
        self.ridge = float(ridge)
        self.noise_floor = float(noise_floor)
        self.A: Tensor | None = None
        self.B: Tensor | None = None
        self.c: Tensor | None = None
        self.Sigma: Tensor | None = None

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return self.A is not None

    def fit(self, data: Transitions) -> dict[str, float]:
        """Solves for ``[A B c]`` and the residual covariance.

        Returns:
            ``{"train_rmse", "train_r2", "n_transitions"}``.

        Raises:
            DataError: with fewer transitions than unknowns per output (``n + m + 1``).
        """
        d = data.to(torch.float64)
        N, n, m = len(d), d.state_dim, d.action_dim
        p = n + m + 1
        if N < p:
            raise DataError(f"the linear model needs at least n + m + 1 = {p} transitions, got {N}")
        # solve on centred, scaled inputs (well conditioned even when states grow large), then map
        # back: x' = W_s^T ((z - mu) / sd) + y_mean  =>  [A B] = (W_s / sd)^T, c = y_mean - [A B] mu
        Z = torch.cat((d.obs, d.act), dim=1)  # (N, n + m)
        Y = d.next_obs
        mu, sd = Z.mean(0), Z.std(0).clamp_min(1e-12)
        y_mean = Y.mean(0)
        Zs, Yc = (Z - mu) / sd, Y - y_mean
        if self.ridge > 0:
            reg = self.ridge * N * torch.eye(n + m, dtype=torch.float64)
            Ws = torch.linalg.solve(Zs.T @ Zs + reg, Zs.T @ Yc)
        else:
            Ws = torch.linalg.lstsq(Zs, Yc, driver="gelsd").solution  # (n + m, n)
        F = (Ws / sd[:, None]).T  # (n, n + m)
        self.A, self.B = F[:, :n].contiguous(), F[:, n:].contiguous()
        self.c = y_mean - F @ mu
        W = torch.cat((F.T, self.c[None]), dim=0)  # (p, n), for the residuals below
        Z = torch.cat((Z, torch.ones(N, 1, dtype=torch.float64)), dim=1)
        R = Y - Z @ W
        dof = max(N - p, 1)
        self.Sigma = R.T @ R / dof + self.noise_floor * torch.eye(n, dtype=torch.float64)
        ss_tot = ((Y - Y.mean(0)) ** 2).sum().clamp_min(1e-300)
        return {"train_rmse": float(R.pow(2).mean().sqrt()), "train_r2": float(1 - R.pow(2).sum() / ss_tot),
                "n_transitions": float(N)}

    def _params(self, like: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if self.A is None or self.B is None or self.c is None or self.Sigma is None:
            raise RuntimeError("LinearModel is not fitted: call fit(data) first")
        return tuple(t.to(dtype=like.dtype, device=like.device)  # type: ignore[return-value]
                     for t in (self.A, self.B, self.c, self.Sigma))

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Mean ``A x + B u + c`` and variance ``diag(Sigma)``, both ``(..., n)``."""
        A, B, c, S = self._params(x)
        mean = x @ A.T + u @ B.T + c
        return mean, torch.diagonal(S).expand_as(mean)

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``A x + B u + c + L eps`` with ``L L^T = Sigma`` (full covariance)."""
        mean, _ = self.predict(x, u)
        _, _, _, S = self._params(x)
        L = torch.linalg.cholesky(S)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + eps @ L.T

    def moment_match(
        self, mu: Tensor, Sigma: Tensor, include_noise: bool = True
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of ``y = F x~ + c (+ w)`` for a Gaussian input ``x~ = (x, u) ~ N(mu, Sigma)``.

        Args:
            mu: ``(..., n + m)`` input mean.
            Sigma: ``(..., n + m, n + m)`` input covariance.
            include_noise: add the residual covariance to ``cov``.

        Returns:
            ``mean (..., n)``, ``cov (..., n, n)`` and ``io_cov (..., n + m, n)`` = Cov[x~, y].
        """
        A, B, c, S = self._params(mu)
        F = torch.cat((A, B), dim=1)  # (n, n + m)
        mean = mu @ F.T + c
        io_cov = Sigma @ F.T
        cov = F @ io_cov
        if include_noise:
            cov = cov + S
        return mean, 0.5 * (cov + cov.transpose(-1, -2)), io_cov

    def state_dict(self) -> dict[str, Any]:
        """Settings and fitted matrices (None before fitting)."""
        return {"ridge": self.ridge, "noise_floor": self.noise_floor, "A": self.A, "B": self.B, "c": self.c,
                "Sigma": self.Sigma}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.ridge, self.noise_floor = float(state["ridge"]), float(state["noise_floor"])
        self.A, self.B, self.c, self.Sigma = state["A"], state["B"], state["c"], state["Sigma"]
