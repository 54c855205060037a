"""Sampling-based trajectory optimisers: CEM, iCEM and MPPI, as pure functions that minimise cost.

Notation (see :mod:`mbrl_agents.types`): ``x0 (..., n)`` initial states of independent problems,
``U0 (..., T, m)`` the initial mean / warm start (e.g. the previous plan shifted by one step),
``P`` the population (samples per iteration), ``K`` the particles per sample, ``E`` the elites.
Samples are ``(..., P, T, m)``; with ``particles > 1`` every sample is rolled out from ``K``
copies of its problem's state, ``(..., P, K, n)``, and its cost is the mean over the particles
(the dynamics may be stochastic, e.g. a probabilistic ensemble). Costs are ``(..., P)``; a NaN
cost (from a NaN state or the cost function) counts as ``+inf``, so such samples are never elites
and get zero MPPI weight.

Every planner is deterministic given its ``torch.Generator`` (all noise is drawn from it, one
draw per iteration, before the first rollout), runs on ``x0``'s device and dtype, needs no gradients (it runs
under ``torch.no_grad``) and returns a :class:`~mbrl_agents.types.PlanResult` whose ``U`` is
clipped into the action bounds and whose ``X``/``cost`` come from a fresh rollout of ``U``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from mbrl_agents.types import Dynamics, FinalCost, PlanResult, StepCost

__all__ = ["CEMConfig", "ICEMConfig", "MPPIConfig", "cem", "coloured_noise", "icem", "mppi"]

#: A scalar for every action dimension, or one value per action dimension.
PerDim = float | Sequence[float]


# --------------------------------------------------------------------------------------------
# Configs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SamplerConfig:
    """Fields every sampling planner shares (they come first in each config's field order)."""

    u_min: PerDim | None = None
    """Lower action bound, scalar or per action dim; None for unbounded."""
    u_max: PerDim | None = None
    """Upper action bound, scalar or per action dim; None for unbounded."""
    particles: int = 1
    """Rollouts per sample (``K``, >= 1); a sample's cost is the mean over its particles."""
    seed: int = 0
    """Seed of the generator created when none is passed."""


@dataclass(frozen=True)
class _CrossEntropyConfig(_SamplerConfig):
    """Fields CEM and iCEM share; each config below sets its own defaults where they differ."""

    population: int = 500
    """Samples per iteration (``P``), >= 2."""
    num_elites: int = 50
    """Lowest-cost samples the distribution is refitted to, in ``[1, population]``."""
    iterations: int = 5
    """Maximum number of sample-refit iterations, >= 1."""
    init_std: PerDim = 1.0
    """Initial standard deviation of the sampling distribution, scalar or per action dim (> 0)."""
    min_std: float = 1e-3
    """Early stop (and ``converged``) once every std of a problem is below this (>= 0)."""
    alpha: float = 0.1
    """Momentum in ``[0, 1)``: ``mean <- alpha mean + (1 - alpha) elite_mean``, same for std."""
    keep_elites_fraction: float = 0.0
    """Fraction of the elites re-evaluated in the next iteration (in ``[0, 1]``); with any kept,
    the best cost per iteration never increases for deterministic dynamics."""
    return_best: bool = False
    """Return the lowest-cost sample seen in any iteration instead of the final mean."""
    fresh_rollout: bool = True
    """Roll the returned plan out once more for its ``X`` and ``cost`` (new particles: an unbiased
    estimate of its cost). False (needs ``return_best``) returns the best sample's own rollout
    and cost from the iteration that found it, the lowest of the sampled costs and so an
    optimistic one, and saves that rollout: about a third of a three-iteration PETS decision on a
    CPU, where a batch of ``particles`` rows costs nearly what ``population x particles`` do."""

    def __post_init__(self) -> None:
        _check_common(self, type(self).__name__)
        _check_elites(self, type(self).__name__)
        if not self.fresh_rollout and not self.return_best:
            raise ValueError(f"{type(self).__name__}.fresh_rollout=False needs return_best=True (the "
                             "final mean has no rollout of its own)")


@dataclass(frozen=True)
class CEMConfig(_CrossEntropyConfig):
    """Cross-entropy method (Rubinstein; as in PETS, Chua et al. 2018) with white Gaussian noise.

    Fields and defaults are those of the shared cross-entropy settings (population 500, 50
    elites, 5 iterations, no kept elites, the final mean returned).
    """


@dataclass(frozen=True)
class ICEMConfig(_CrossEntropyConfig):
    """Improved CEM (Pinneri et al. 2020): coloured noise, population decay, kept elites."""

    population: int = 300
    """Samples in the first iteration (``P``), >= 2; later ones decay by ``population_decay``."""
    num_elites: int = 10
    """Lowest-cost samples the distribution is refitted to, in ``[1, population]``."""
    iterations: int = 3
    """Maximum number of sample-refit iterations, >= 1."""
    keep_elites_fraction: float = 0.3
    """Fraction of the elites (best first) re-evaluated in the next iteration, and of the passed
    ``elites`` in the first one, in ``[0, 1]``."""
    return_best: bool = True
    """Return the lowest-cost sample seen in any iteration (the paper's choice) instead of the
    final mean."""
    beta: float = 2.0
    """Colour of the noise along time: power spectrum ``~ 1/f^beta`` (0 white, 2 red/Brownian)."""
    population_decay: float = 1.25
    """``gamma >= 1``: iteration ``i`` draws ``max(population gamma^-i, 2 num_elites)`` samples
    (at most ``population``)."""
    add_mean: bool = True
    """Add the current mean as a sample in the last iteration."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not math.isfinite(self.beta):
            raise ValueError(f"ICEMConfig.beta must be finite, got {self.beta}")
        if not (math.isfinite(self.population_decay) and self.population_decay >= 1.0):
            raise ValueError(f"ICEMConfig.population_decay must be >= 1, got {self.population_decay}")


@dataclass(frozen=True)
class MPPIConfig(_SamplerConfig):
    """Model predictive path integral control (Williams et al. 2017), without the control-cost term."""

    population: int = 1000
    """Perturbed action sequences per iteration (Williams' ``K``), >= 2."""
    iterations: int = 1
    """Update iterations (1 is classic MPPI), >= 1."""
    noise_sigma: PerDim = 1.0
    """Standard deviation of the Gaussian perturbations, scalar or per action dim (> 0)."""
    lambda_: float = 1.0
    """Temperature (> 0): weights are ``softmax(-(cost - min cost) / lambda_)``."""
    tol: float = 1e-4
    """``converged`` (and early stop) once an update moves no action by more than this (>= 0)."""

    def __post_init__(self) -> None:
        _check_common(self, "MPPIConfig")
        _check_positive(self.noise_sigma, "MPPIConfig.noise_sigma")
        if not (math.isfinite(self.lambda_) and self.lambda_ > 0):
            raise ValueError(f"MPPIConfig.lambda_ must be finite and > 0, got {self.lambda_}")
        if not (math.isfinite(self.tol) and self.tol >= 0):
            raise ValueError(f"MPPIConfig.tol must be finite and >= 0, got {self.tol}")


def _as_list(value: PerDim) -> list[float]:
    return [float(value)] if isinstance(value, int | float) else [float(v) for v in value]


def _check_positive(value: PerDim, name: str) -> None:
    values = _as_list(value)
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{name} must be finite and > 0 (scalar or one per action dim), got {value}")


def _check_common(cfg: _CrossEntropyConfig | MPPIConfig, name: str) -> None:
    if cfg.population < 2:
        raise ValueError(f"{name}.population must be >= 2, got {cfg.population}")
    if cfg.iterations < 1:
        raise ValueError(f"{name}.iterations must be >= 1, got {cfg.iterations}")
    if cfg.particles < 1:
        raise ValueError(f"{name}.particles must be >= 1, got {cfg.particles}")
    for bound in ("u_min", "u_max"):
        value = getattr(cfg, bound)
        if value is not None and (not _as_list(value) or any(math.isnan(v) for v in _as_list(value))):
            raise ValueError(f"{name}.{bound} must be None, a number or a non-empty sequence, got {value}")
    if cfg.u_min is not None and cfg.u_max is not None:
        lo, hi = _as_list(cfg.u_min), _as_list(cfg.u_max)
        if len(lo) != len(hi) and 1 not in (len(lo), len(hi)):
            raise ValueError(f"{name}.u_min and u_max have different lengths: {cfg.u_min} vs {cfg.u_max}")
        if len(lo) == 1:
            lo = lo * len(hi)
        if len(hi) == 1:
            hi = hi * len(lo)
        if any(a > b for a, b in zip(lo, hi)):
            raise ValueError(f"{name}.u_min must be <= u_max, got u_min={cfg.u_min}, u_max={cfg.u_max}")


def _check_elites(cfg: _CrossEntropyConfig, name: str) -> None:
    if not 1 <= cfg.num_elites <= cfg.population:
        raise ValueError(
            f"{name}.num_elites must be in [1, population={cfg.population}], got {cfg.num_elites}"
        )
    _check_positive(cfg.init_std, f"{name}.init_std")
    if not (math.isfinite(cfg.min_std) and cfg.min_std >= 0):
        raise ValueError(f"{name}.min_std must be finite and >= 0, got {cfg.min_std}")
    if not 0.0 <= cfg.alpha < 1.0:
        raise ValueError(f"{name}.alpha must be in [0, 1), got {cfg.alpha}")
    if not 0.0 <= cfg.keep_elites_fraction <= 1.0:
        raise ValueError(f"{name}.keep_elites_fraction must be in [0, 1], got {cfg.keep_elites_fraction}")


# --------------------------------------------------------------------------------------------
# Shared machinery
# --------------------------------------------------------------------------------------------


def _per_dim(value: PerDim, m: int, like: Tensor, name: str) -> Tensor:
    """A config value as an ``(m,)`` tensor on ``like``'s device and dtype."""
    values = _as_list(value)
    if len(values) == 1:
        values = values * m
    if len(values) != m:
        raise ValueError(f"{name} has {len(values)} entries but the action has m={m} dims")
    return torch.tensor(values, dtype=like.dtype, device=like.device)


def _randn(
    shape: Sequence[int], generator: torch.Generator | None, dtype: torch.dtype,
    device: torch.device | str | None = None,
) -> Tensor:
    """Standard normal samples of ``dtype``, drawn in float32 (or the lower) precision.

    The planners' noise needs no more than float32's 24 mantissa bits, and torch's CPU generator
    draws float64 normals 4-5x slower than float32 ones (measured here: 1.06 ms against 0.23 ms
    for 15,000), a visible share of a float64 CEM decision.
    """
    draw = torch.float32 if dtype == torch.float64 else dtype
    return torch.randn(tuple(shape), generator=generator, dtype=draw, device=device).to(dtype)


def _clip(U: Tensor, lo: Tensor | None, hi: Tensor | None) -> Tensor:
    """Clips ``U (..., m)`` into ``[lo (m,), hi (m,)]`` (either may be None)."""
    if lo is None and hi is None:
        return U
    return torch.clamp(U, min=lo, max=hi)


def _prepare(
    x0: Tensor,
    U0: Tensor,
    cfg: CEMConfig | ICEMConfig | MPPIConfig,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None, torch.Generator]:
    """Validates the inputs; returns ``x0``, clipped ``U0`` (x0's device/dtype), bounds, generator."""
    if not isinstance(x0, Tensor) or not isinstance(U0, Tensor):
        raise ValueError("x0 and U0 must be torch tensors")
    if x0.ndim < 1 or U0.ndim < 2:
        raise ValueError(f"x0 must be (..., n) and U0 (..., T, m), got shapes {tuple(x0.shape)}, "
                         f"{tuple(U0.shape)}")
    if not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating point tensor, got dtype {x0.dtype}")
    if U0.shape[:-2] != x0.shape[:-1]:
        raise ValueError(
            f"U0's batch dims {tuple(U0.shape[:-2])} (U0 {tuple(U0.shape)}) must match x0's "
            f"{tuple(x0.shape[:-1])} (x0 {tuple(x0.shape)})"
        )
    if U0.shape[-2] < 1 or U0.shape[-1] < 1 or x0.shape[-1] < 1:
        raise ValueError(f"need T >= 1, m >= 1 and n >= 1, got U0 {tuple(U0.shape)}, x0 {tuple(x0.shape)}")
    if not bool(torch.isfinite(x0).all()):
        raise ValueError("x0 contains NaN or inf")
    U0 = U0.to(device=x0.device, dtype=x0.dtype)
    if not bool(torch.isfinite(U0).all()):
        raise ValueError("U0 contains NaN or inf")
    m = U0.shape[-1]
    lo = None if cfg.u_min is None else _per_dim(cfg.u_min, m, x0, "u_min")
    hi = None if cfg.u_max is None else _per_dim(cfg.u_max, m, x0, "u_max")
    if generator is None:
        generator = torch.Generator(device=x0.device)
        generator.manual_seed(cfg.seed)
    elif generator.device.type != x0.device.type:
        raise ValueError(f"generator is on {generator.device} but x0 on {x0.device}")
    return x0, _clip(U0, lo, hi), lo, hi, generator


def _evaluate(
    dynamics: Dynamics,
    cost: StepCost,
    final_cost: FinalCost | None,
    x0: Tensor,
    U: Tensor,
    particles: int,
) -> tuple[Tensor, Tensor]:
    """Rolls out every sample as one batch and returns its states and total cost.

    Args:
        dynamics: batched dynamics.
        cost: per-step cost.
        final_cost: cost of the last state, or None.
        x0: ``(..., n)`` initial states.
        U: ``(..., P, T, m)`` samples.
        particles: ``K``, rollouts per sample.

    Returns:
        ``X (..., P, T+1, n)`` for ``K = 1`` or ``(..., P, K, T+1, n)``, and ``J (..., P)`` the total
        cost (mean over particles), NaN replaced by ``+inf``.

    Raises:
        ValueError: if the dynamics or a cost returns the wrong shape.
    """
    n = x0.shape[-1]
    P, T, m = U.shape[-3:]
    lead = (*x0.shape[:-1], P) if particles == 1 else (*x0.shape[:-1], P, particles)
    if particles > 1:
        U = U.unsqueeze(-3).expand(*lead, T, m)
        x = x0[..., None, None, :].expand(*lead, n)
    else:
        x = x0.unsqueeze(-2).expand(*lead, n)
    us = U.unbind(dim=-2)
    states = [x]
    x = dynamics(x, us[0])
    if x.shape != states[0].shape:
        raise ValueError(
            f"dynamics returned shape {tuple(x.shape)} for a state batch of shape {tuple(states[0].shape)}"
        )
    states.append(x)
    for u in us[1:]:
        x = dynamics(x, u)
        states.append(x)
    X = torch.stack(states, dim=-2)
    c = cost(X[..., :-1, :], U)
    if c.shape != (*lead, T):
        raise ValueError(
            f"cost(x, u) must return the batch shape of its inputs {(*lead, T)} (one cost per step), "
            f"got {tuple(c.shape)}"
        )
    J = c.sum(dim=-1)
    if final_cost is not None:
        f = final_cost(X[..., -1, :])
        if f.shape != lead:
            raise ValueError(f"final_cost(x) must return the batch shape {lead} of x, got {tuple(f.shape)}")
        J = J + f
    if particles > 1:
        J = J.mean(dim=-1)
    return X, torch.where(torch.isnan(J), torch.full_like(J, math.inf), J)


def _check_some_finite(J: Tensor) -> None:
    """Raises if a problem has no sample with a finite cost; ``J (..., P)``."""
    bad = ~torch.isfinite(J).any(dim=-1)
    if bool(bad.any()):
        idx = bad.nonzero()
        where = idx[:, 0].tolist() if bad.ndim == 1 else [tuple(i) for i in idx.tolist()]
        raise ValueError(
            "cost is NaN (or inf) for every sample" + (f" of problem(s) {where}" if bad.ndim else "")
            + "; check the dynamics, the cost and the action bounds"
        )


def _final(
    dynamics: Dynamics,
    cost: StepCost,
    final_cost: FinalCost | None,
    x0: Tensor,
    U: Tensor,
    particles: int,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Fresh rollout of the plan ``U (..., T, m)``: ``X (..., T+1, n)``, cost ``(...)``, particles' X."""
    X, J = _evaluate(dynamics, cost, final_cost, x0, U.unsqueeze(-3), particles)
    X = X.squeeze(-4 if particles > 1 else -3)
    if particles > 1:
        return X.mean(dim=-3), J.squeeze(-1), X
    return X, J.squeeze(-1), None


@functools.lru_cache(maxsize=64)
def _spectrum_scales(T: int, beta: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Scales of the real and imaginary parts of the ``T // 2 + 1`` rfft bins, for unit variance.

    Bin ``k`` has frequency ``f_k = k / T`` (the DC bin uses ``1 / T``) and amplitude
    ``f_k^(-beta/2)``; the DC bin (and the Nyquist bin for even ``T``) is real, its real part
    scaled by ``sqrt(2)`` so that the series is stationary. The variance of one step is then
    ``(2 a_0^2 + 4 sum_k a_k^2 + 2 a_N^2) / T^2``, divided out here.
    """
    F = T // 2 + 1
    amp = [(max(k, 1) / T) ** (-beta / 2.0) for k in range(F)]
    paired = [k for k in range(1, F) if not (T % 2 == 0 and k == T // 2)]
    real_only = [0] + ([T // 2] if T % 2 == 0 and T > 1 else [])
    var = (sum(2.0 * amp[k] ** 2 for k in real_only) + sum(4.0 * amp[k] ** 2 for k in paired)) / T**2
    norm = math.sqrt(var)
    real = [amp[k] / norm * (math.sqrt(2.0) if k in real_only else 1.0) for k in range(F)]
    imag = [0.0 if k in real_only else amp[k] / norm for k in range(F)]
    return tuple(real), tuple(imag)


def coloured_noise(
    beta: float,
    shape: Sequence[int],
    generator: torch.Generator | None = None,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Gaussian noise with power spectrum ``~ 1/f^beta`` along time, unit variance, by inverse FFT.

    Every time series is drawn in the frequency domain (independent Gaussian real and imaginary
    parts scaled by ``f^(-beta/2)``, the lowest frequency ``1/T`` also used for ``f = 0``) and
    transformed back with ``irfft``. The result is stationary with variance exactly 1 at every
    step and in every dim (the normalisation is analytic, not empirical); ``beta = 0`` gives
    white noise.

    Args:
        beta: spectral exponent (0 white, 1 pink, 2 red/Brownian).
        shape: ``(..., T, m)``; correlated along ``T`` (dim -2), independent across other dims.
        generator: source of randomness; torch's default one if None.
        dtype: floating dtype of the result (torch's default if None).
        device: device of the result.

    Returns:
        ``(..., T, m)`` noise.
    """
    *lead, T, m = shape
    real_scale, imag_scale = _spectrum_scales(int(T), float(beta))
    F = len(real_scale)
    z = _randn((*lead, m, 2, F), generator, dtype=dtype or torch.get_default_dtype(), device=device)
    s_real = torch.tensor(real_scale, dtype=z.dtype, device=z.device)
    s_imag = torch.tensor(imag_scale, dtype=z.dtype, device=z.device)
    spectrum = torch.complex(z[..., 0, :] * s_real, z[..., 1, :] * s_imag)
    return torch.fft.irfft(spectrum, n=T, dim=-1).transpose(-1, -2)


# --------------------------------------------------------------------------------------------
# CEM and iCEM
# --------------------------------------------------------------------------------------------


def _elite_moments(elite_U: Tensor, elite_cost: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and (biased) std over the elites with a finite cost.

    Args:
        elite_U: ``(..., E, T, m)`` elites, sorted by cost.
        elite_cost: ``(..., E)`` their costs, ascending; at least the first is finite.

    Returns:
        ``(..., T, m)`` mean and std; elites of infinite (NaN) cost, which only appear when
        fewer than ``E`` samples are finite, do not count.
    """
    if bool(torch.isfinite(elite_cost[..., -1]).all()):
        return elite_U.mean(dim=-3), elite_U.std(dim=-3, correction=0)
    w = torch.isfinite(elite_cost).to(elite_U.dtype)
    w = (w / w.sum(dim=-1, keepdim=True))[..., None, None]
    mean = (w * elite_U).sum(dim=-3)
    return mean, (w * (elite_U - mean.unsqueeze(-3)) ** 2).sum(dim=-3).sqrt()


def _cross_entropy(
    dynamics: Dynamics,
    cost: StepCost,
    final_cost: FinalCost | None,
    x0: Tensor,
    U0: Tensor,
    cfg: CEMConfig | ICEMConfig,
    generator: torch.Generator | None,
    elites: Tensor | None,
) -> PlanResult:
    """CEM and iCEM in one loop: iCEM adds coloured noise, decay, the mean sample, passed elites."""
    x0, mean, lo, hi, gen = _prepare(x0, U0, cfg, generator)
    batch, (T, m) = x0.shape[:-1], mean.shape[-2:]
    E = cfg.num_elites
    n_keep = 0 if cfg.keep_elites_fraction == 0 else max(1, round(cfg.keep_elites_fraction * E))
    add_mean = isinstance(cfg, ICEMConfig) and cfg.add_mean
    like: dict[str, Any] = {"dtype": x0.dtype, "device": x0.device}
    # One draw per iteration, all before the first rollout: iteration i's noise does not depend on
    # the number of iterations, nor on whatever a (stochastic) dynamics draws from the generator.
    if isinstance(cfg, ICEMConfig):
        sizes = [
            min(cfg.population, max(int(cfg.population * cfg.population_decay**-i), 2 * E))
            for i in range(cfg.iterations)
        ]
        noise = [coloured_noise(cfg.beta, (*batch, N, T, m), gen, **like) for N in sizes]
    else:
        sizes = [cfg.population] * cfg.iterations
        noise = [_randn((*batch, N, T, m), gen, **like) for N in sizes]
    kept: Tensor | None = None
    if elites is not None:
        if not isinstance(elites, Tensor) or elites.ndim != mean.ndim + 1 or elites.shape[:-3] != batch \
                or elites.shape[-2:] != (T, m):
            shape = tuple(elites.shape) if isinstance(elites, Tensor) else type(elites).__name__
            raise ValueError(f"elites must have shape (..., E, T, m) = {(*batch, 'E', T, m)}, got {shape}")
        elites = elites.to(device=x0.device, dtype=x0.dtype)
        if not bool(torch.isfinite(elites).all()):
            raise ValueError("elites contain NaN or inf")
        kept = _clip(elites[..., :n_keep, :, :], lo, hi) if n_keep else None
    std = _per_dim(cfg.init_std, m, x0, "init_std").expand(*batch, T, m)
    best_cost = torch.full(batch, math.inf, dtype=x0.dtype, device=x0.device)
    best_U = mean
    best_X: Tensor | None = None  # the best sample's rollout (..., [K,] T+1, n), without fresh_rollout
    history: list[Tensor] = []
    elite_U = mean.unsqueeze(-3)
    iterations = 0
    with torch.no_grad():
        for i, eps in enumerate(noise):
            iterations = i + 1
            parts = [mean.unsqueeze(-3) + std.unsqueeze(-3) * eps]
            if kept is not None and kept.shape[-3] > 0:
                parts.append(kept)
            if add_mean and i == cfg.iterations - 1:
                parts.append(mean.unsqueeze(-3))
            samples = _clip(torch.cat(parts, dim=-3) if len(parts) > 1 else parts[0], lo, hi)
            Xs, J = _evaluate(dynamics, cost, final_cost, x0, samples, cfg.particles)
            _check_some_finite(J)
            elite_cost, idx = torch.topk(J, E, dim=-1, largest=False, sorted=True)
            elite_U = torch.take_along_dim(samples, idx[..., None, None], dim=-3)
            history.append(elite_cost[..., 0])
            better = elite_cost[..., 0] < best_cost
            best_cost = torch.where(better, elite_cost[..., 0], best_cost)
            best_U = torch.where(better[..., None, None], elite_U[..., 0, :, :], best_U)
            if not cfg.fresh_rollout:  # keep the best sample's rollout: Xs (..., P, [K,] T+1, n)
                extra = Xs.dim() - J.dim()  # the dims after the sample axis
                at = idx[..., :1].reshape(*idx.shape[:-1], 1, *([1] * extra))
                X_new = torch.take_along_dim(Xs, at, dim=J.dim() - 1).squeeze(J.dim() - 1)
                keep = better.reshape(*better.shape, *([1] * extra))
                best_X = X_new if best_X is None else torch.where(keep, X_new, best_X)
            elite_mean, elite_std = _elite_moments(elite_U, elite_cost)
            mean = cfg.alpha * mean + (1.0 - cfg.alpha) * elite_mean
            std = cfg.alpha * std + (1.0 - cfg.alpha) * elite_std
            kept = elite_U[..., :n_keep, :, :] if n_keep else None
            if bool((std.amax(dim=(-2, -1)) < cfg.min_std).all()):
                break
        U = _clip(best_U if cfg.return_best else mean, lo, hi)
        if cfg.fresh_rollout or best_X is None:
            X, J_plan, X_particles = _final(dynamics, cost, final_cost, x0, U, cfg.particles)
        else:  # the best sample's own rollout (its actions were clipped when it was drawn)
            X_particles = best_X if cfg.particles > 1 else None
            X, J_plan = (best_X.mean(dim=-3) if cfg.particles > 1 else best_X), best_cost
    info: dict[str, Any] = {
        "cost_history": torch.stack(history),
        "std": std,
        "mean": mean,
        "elites": elite_U,
        "best_U": best_U,
        "best_cost": best_cost,
        "population_sizes": sizes[:iterations],
    }
    if X_particles is not None:
        info["X_particles"] = X_particles
    converged = std.amax(dim=(-2, -1)) < cfg.min_std
    return PlanResult(X, U, None, None, J_plan, iterations, converged, info)


def cem(
    dynamics: Dynamics,
    cost: StepCost,
    x0: Tensor,
    U0: Tensor,
    config: CEMConfig = CEMConfig(),
    generator: torch.Generator | None = None,
    final_cost: FinalCost | None = None,
) -> PlanResult:
    """Cross-entropy method: refit a diagonal Gaussian over action sequences to the elites.

    Each iteration draws ``population`` samples ``clip(mean + std * eps)`` (plus the kept elites
    of the previous iteration, if ``keep_elites_fraction > 0``), rolls them out as one batch and
    moves ``mean``/``std`` towards the mean/std of the ``num_elites`` cheapest, with momentum
    ``alpha``; it stops early once every std is below ``min_std``. The std restarts at
    ``init_std`` on every call; ``U0`` is the initial mean.

    Args:
        dynamics: batched ``(..., n), (..., m) -> (..., n)``; may be stochastic.
        cost: per-step cost ``(..., n), (..., m) -> (...)``.
        x0: ``(..., n)`` initial states, one per problem.
        U0: ``(..., T, m)`` initial mean (warm start); batch dims equal to ``x0``'s.
        config: solver settings.
        generator: source of all randomness, on ``x0``'s device; one seeded with
            ``config.seed`` if None.
        final_cost: cost of ``x_T`` ``(..., n) -> (...)``, or None.

    Returns:
        ``PlanResult`` with ``U (..., T, m)`` the final mean (or, with ``return_best``, the best
        sample of any iteration), clipped into the bounds; ``X (..., T+1, n)`` its fresh rollout
        (with ``particles > 1`` the mean over ``K`` particles, all of them in
        ``info["X_particles"] (..., K, T+1, n)``); ``cost (...)`` its total cost (mean over
        particles; ``inf`` if NaN); with ``fresh_rollout=False`` both are the best sample's own
        from the iteration that found it; ``K = k = None``; ``iterations`` run; ``converged (...)``
        every std below ``min_std``; ``info``: ``cost_history (iterations, ...)`` the best
        sample cost per iteration, ``std (..., T, m)`` final, ``mean (..., T, m)`` final,
        ``elites (..., E, T, m)`` of the last iteration (best first), ``best_U (..., T, m)`` and
        ``best_cost (...)`` the best sample seen, ``population_sizes`` the noise samples per
        iteration.

    Raises:
        ValueError: on mismatched batch dims, non-finite ``x0``/``U0``, bounds or ``init_std``
            of the wrong length, a dynamics/cost output of the wrong shape, or a problem whose
            every sample has a NaN cost.
    """
    return _cross_entropy(dynamics, cost, final_cost, x0, U0, config, generator, None)


def icem(
    dynamics: Dynamics,
    cost: StepCost,
    x0: Tensor,
    U0: Tensor,
    config: ICEMConfig = ICEMConfig(),
    generator: torch.Generator | None = None,
    final_cost: FinalCost | None = None,
    *,
    elites: Tensor | None = None,
) -> PlanResult:
    """Improved CEM (Pinneri et al. 2020, "Sample-efficient Cross-Entropy Method for Real-time Planning").

    As :func:`cem`, but the noise is coloured along time (:func:`coloured_noise` with
    ``config.beta``), iteration ``i`` draws ``max(population gamma^-i, 2 num_elites)`` samples,
    the best ``keep_elites_fraction`` of the elites are re-evaluated in the next iteration (in
    the first one: of the passed ``elites``), the mean is added as a sample in the last
    iteration, and (by default) the best sample seen is returned.

    Args:
        dynamics: batched ``(..., n), (..., m) -> (..., n)``; may be stochastic.
        cost: per-step cost ``(..., n), (..., m) -> (...)``.
        x0: ``(..., n)`` initial states, one per problem.
        U0: ``(..., T, m)`` initial mean (warm start); batch dims equal to ``x0``'s.
        config: solver settings.
        generator: source of all randomness, on ``x0``'s device; one seeded with
            ``config.seed`` if None.
        final_cost: cost of ``x_T`` ``(..., n) -> (...)``, or None.
        elites: ``(..., E, T, m)`` elites of the previous call, best first, already shifted by the
            caller (e.g. ``info["elites"]`` rolled one step left); None for none.

    Returns:
        ``PlanResult`` with ``U (..., T, m)`` the final mean (or, with ``return_best``, the best
        sample of any iteration), clipped into the bounds; ``X (..., T+1, n)`` its fresh rollout
        (with ``particles > 1`` the mean over ``K`` particles, all of them in
        ``info["X_particles"] (..., K, T+1, n)``); ``cost (...)`` its total cost (mean over
        particles; ``inf`` if NaN); with ``fresh_rollout=False`` both are the best sample's own
        from the iteration that found it; ``K = k = None``; ``iterations`` run; ``converged (...)``
        every std below ``min_std``; ``info``: ``cost_history (iterations, ...)`` the best
        sample cost per iteration, ``std (..., T, m)`` final, ``mean (..., T, m)`` final,
        ``elites (..., E, T, m)`` of the last iteration (best first), ``best_U (..., T, m)`` and
        ``best_cost (...)`` the best sample seen, ``population_sizes`` the noise samples per
        iteration. ``info["elites"]`` is what to shift and pass as ``elites`` in the next call.

    Raises:
        ValueError: as :func:`cem`, and for ``elites`` of the wrong shape or non-finite.
    """
    return _cross_entropy(dynamics, cost, final_cost, x0, U0, config, generator, elites)


def mppi(
    dynamics: Dynamics,
    cost: StepCost,
    x0: Tensor,
    U0: Tensor,
    config: MPPIConfig = MPPIConfig(),
    generator: torch.Generator | None = None,
    final_cost: FinalCost | None = None,
) -> PlanResult:
    """Model predictive path integral control: a cost-weighted average of perturbed plans.

    Each iteration draws ``population`` samples ``clip(U + noise_sigma * eps)``, rolls them out as
    one batch, weights them by ``w = softmax(-(cost - min cost) / lambda_)`` (NaN costs get zero
    weight) and sets ``U = sum_k w_k sample_k``. It stops early once an update moves no action by
    more than ``tol``.

    Args:
        dynamics: batched ``(..., n), (..., m) -> (..., n)``; may be stochastic.
        cost: per-step cost ``(..., n), (..., m) -> (...)``.
        x0: ``(..., n)`` initial states, one per problem.
        U0: ``(..., T, m)`` nominal plan (warm start); batch dims equal to ``x0``'s.
        config: solver settings.
        generator: source of all randomness, on ``x0``'s device; one seeded with
            ``config.seed`` if None.
        final_cost: cost of ``x_T`` ``(..., n) -> (...)``, or None.

    Returns:
        ``PlanResult`` with ``U (..., T, m)`` the weighted mean, clipped into the bounds;
        ``X (..., T+1, n)`` its fresh rollout (with ``particles > 1`` the mean over ``K``
        particles, all of them in ``info["X_particles"] (..., K, T+1, n)``); ``cost (...)`` its
        total cost (mean over particles; ``inf`` if NaN); ``K = k = None``; ``iterations`` run;
        ``converged (...)`` the last update moved no action by more than ``tol``; ``info``:
        ``cost_history (iterations, ...)`` the best sample cost per iteration, ``std (..., T, m)``
        the weighted std of the last samples around ``U``, ``weights (..., P)`` and
        ``ess (...)`` (effective sample size ``1 / sum w^2``) of the last iteration,
        ``noise_sigma (m,)``.

    Raises:
        ValueError: on mismatched batch dims, non-finite ``x0``/``U0``, bounds or
            ``noise_sigma`` of the wrong length, a dynamics/cost output of the wrong shape, or a
            problem whose every sample has a NaN cost.
    """
    x0, U, lo, hi, gen = _prepare(x0, U0, config, generator)
    batch, (T, m) = x0.shape[:-1], U.shape[-2:]
    sigma = _per_dim(config.noise_sigma, m, x0, "noise_sigma")
    P = config.population
    like: dict[str, Any] = {"dtype": x0.dtype, "device": x0.device}
    noise = [_randn((*batch, P, T, m), gen, **like) for _ in range(config.iterations)]
    history: list[Tensor] = []
    weights = torch.full((*batch, P), 1.0 / P, dtype=x0.dtype, device=x0.device)
    samples = U.unsqueeze(-3)
    converged = torch.zeros(batch, dtype=torch.bool, device=x0.device)
    iterations = 0
    with torch.no_grad():
        for i in range(config.iterations):
            iterations = i + 1
            samples = _clip(U.unsqueeze(-3) + sigma * noise[i], lo, hi)
            _, J = _evaluate(dynamics, cost, final_cost, x0, samples, config.particles)
            _check_some_finite(J)
            J_min = J.amin(dim=-1, keepdim=True)
            history.append(J_min.squeeze(-1))
            weights = torch.softmax(-(J - J_min) / config.lambda_, dim=-1)
            U_new = torch.einsum("...p,...ptm->...tm", weights, samples)
            converged = (U_new - U).abs().amax(dim=(-2, -1)) <= config.tol
            U = U_new
            if bool(converged.all()):
                break
        U = _clip(U, lo, hi)
        X, J_plan, X_particles = _final(dynamics, cost, final_cost, x0, U, config.particles)
    var = torch.einsum("...p,...ptm->...tm", weights, (samples - U.unsqueeze(-3)) ** 2)
    info: dict[str, Any] = {
        "cost_history": torch.stack(history),
        "std": var.sqrt(),
        "weights": weights,
        "ess": 1.0 / (weights**2).sum(dim=-1),
        "noise_sigma": sigma,
    }
    if X_particles is not None:
        info["X_particles"] = X_particles
    return PlanResult(X, U, None, None, J_plan, iterations, converged, info)
