"""PILCO (Deisenroth & Rasmussen 2011) with SB3's API: GP dynamics, moment-matched policy search.

The loop: ``n_random`` episodes of uniformly random actions; then after every episode fit one
SE-ARD GP per state dim on the state changes, propagate the start distribution ``p(x0)`` (a
Gaussian, or a :class:`StartMixture` of them, all components in one batched pass) through
the GP and the policy by moment matching (:func:`mbrl_agents.models.pilco.propagate`) over
``horizon`` steps, and minimise the summed expected saturating cost w.r.t. the policy's parameters
with L-BFGS on the analytic gradient (a time budget, restarts); act with the optimised policy for
the next episode.

PILCO works on a *state* whose angles are explicit: an env's observation is mapped to it by its
:class:`PILCOTask` (e.g. the pendulum's ``[cos phi, sin phi, phi_dot]`` to ``[phi, phi_dot]``),
angles enter the GP and the policy as ``sin``/``cos`` with their moments propagated exactly, and
the cost is the saturating cost of a linear function of those features (the pole tip's distance
to the upright tip, for the pendulums and the cart-pole). :data:`PILCO_TASKS` has the tasks of
the envs shipped here and of ``Pendulum-v1``; for another env pass ``cost=`` (and ``angle_dims=``
if its observation holds raw angles).

The env's reward is not used for learning (PILCO optimises its own cost), only reported.

Notation: ``d`` observation dims, ``n`` state dims, ``F`` feature dims, ``m`` action dims, ``H``
the horizon.
"""

from __future__ import annotations

import functools
import itertools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from torch import Tensor

import envs.cartpole_swingup as cartpole
import envs.pendulum_swingup as pendulum
from mbrl_agents.agents.base import (
    ModelBasedAlgorithm,
    PlannerPolicy,
    PlanningError,
    buffer_transitions,
    check_spaces,
    fit_and_log,
)
from mbrl_agents.configs import build_config
from mbrl_agents.models.data import DataError, Transitions
from mbrl_agents.models.gp import GaussianProcess, GPConfig, GPPosterior
from mbrl_agents.models.pilco import LinearPolicy, RBFPolicy, SaturatingCost, features, propagate, squash

StateMap = Callable[[Tensor], Tensor]
StateDiff = Callable[[Tensor, Tensor], Tensor]

#: Smallest initial RBF length-scale (and linear-policy gain scale) per feature: the spread of sin
#: or cos of an angle uniform on the circle, 1/sqrt(2) (pilco-matlab starts every length-scale at
#: 1). Scaling by the random episode's spread alone gave the swing-up pendulum, whose random episode
#: barely leaves the bottom, length-scales of 0.24 in phi_dot, 0.06 in sin(phi) and 0.002 in
#: cos(phi): a policy that is zero a few degrees from where it started, with no gradient towards a
#: swing-up. A floor of 1 instead raised several of the cart-pole's initial length-scales too (its
#: random episode spreads 0.4-0.8 in x, sin theta and cos theta), and seed 0 then stayed at an
#: expected cost of 23 of 31 (-30.3 after 320 steps instead of -7.9): the policy search is that
#: sensitive to its start (results/pilco/README.md).
MIN_POLICY_SCALE = 2.0**-0.5


def _identity(x: Tensor) -> Tensor:
    return x


def _difference(a: Tensor, b: Tensor) -> Tensor:
    return a - b


@dataclass(frozen=True)
class StartMixture:
    """A start distribution ``p(x0) = sum_k w_k N(mean_k, diag(std_k^2))``, for an env whose starts
    no single Gaussian represents (``Pendulum-v1``: the angle uniform on the whole circle). The
    policy search minimises the expected cost under the mixture: each component is propagated (all
    in one batched pass) and their costs are averaged with the weights.

    Args:
        means: ``(K, n)`` the components' means.
        stds: ``(K, n)`` their stds (> 0).
        weights: ``(K,)`` positive, summing to 1.
    """

    means: tuple[tuple[float, ...], ...]
    stds: tuple[tuple[float, ...], ...]
    weights: tuple[float, ...]

    def __post_init__(self) -> None:
        K = len(self.weights)
        dims = {len(r) for r in (*self.means, *self.stds)}
        if K < 1 or len(self.means) != K or len(self.stds) != K or len(dims) != 1:
            raise ValueError(f"StartMixture: means and stds must be (K, n) and weights (K,), got "
                             f"{len(self.means)}, {len(self.stds)} rows of lengths {sorted(dims)} and {K} "
                             f"weights")
        values = [v for r in (*self.means, *self.stds) for v in r] + list(self.weights)
        if not all(math.isfinite(v) for v in values) or min(min(r) for r in self.stds) <= 0:
            raise ValueError("StartMixture: means, stds and weights must be finite and the stds > 0")
        if min(self.weights) <= 0 or abs(sum(self.weights) - 1.0) > 1e-9:
            raise ValueError(f"StartMixture: weights must be positive and sum to 1, got {self.weights}")

    @property
    def state_dim(self) -> int:
        """n."""
        return len(self.means[0])

    @classmethod
    def uniform(cls, low: tuple[float, ...], high: tuple[float, ...],
                pieces: tuple[int, ...] | None = None) -> StartMixture:
        """A uniform box ``U(low, high)`` as a mixture: dim ``i`` cut into ``pieces[i]`` equal
        intervals (default 1), one equal-weight component per cell of that grid, centred on the
        cell with the std of a uniform on it (``width / sqrt(12)``). The mixture's mean and
        covariance are then the box's exactly (within-cell ``width^2 / 12`` plus the spread of the
        cell centres), and more pieces follow the flat density more closely.

        Args:
            low: ``(n,)``.
            high: ``(n,)`` (each ``> low``).
            pieces: ``(n,)`` intervals per dim (>= 1); ``K = prod(pieces)``.
        """
        n = len(low)
        pieces = tuple(pieces) if pieces is not None else (1,) * n
        if len(high) != n or len(pieces) != n or any(h <= lo for lo, h in zip(low, high)) or min(pieces) < 1:
            raise ValueError(f"StartMixture.uniform: need low < high and pieces >= 1 per dim, got low={low}, "
                             f"high={high}, pieces={pieces}")
        axes = [[lo + (j + 0.5) * (h - lo) / k for j in range(k)] for lo, h, k in zip(low, high, pieces)]
        cell_std = tuple((h - lo) / k / math.sqrt(12.0) for lo, h, k in zip(low, high, pieces))
        grid = tuple(itertools.product(*axes))
        K = len(grid)
        return cls(grid, (cell_std,) * K, (1.0 / K,) * K)

    def tensors(self) -> tuple[Tensor, Tensor, Tensor]:
        """``means (K, n)``, ``covs (K, n, n)`` (diagonal) and ``weights (K,)``, float64."""
        f64 = torch.float64
        std = torch.tensor(self.stds, dtype=f64)
        means, weights = torch.tensor(self.means, dtype=f64), torch.tensor(self.weights, dtype=f64)
        return means, torch.diag_embed(std * std), weights


@dataclass(frozen=True)
class PILCOTask:
    """What PILCO needs to know of an env beyond its spaces.

    Args:
        state_dim: n.
        angle_dims: the state dims that are angles (radians; fed to GP and policy as sin, cos).
        cost: the saturating cost on the features ``[x_P, sin x_A, cos x_A]``.
        state_from_obs: ``obs (..., d) -> x (..., n)``.
        state_diff: ``(x', x) -> x' - x`` with angle differences wrapped (the GP's targets).
        start_mean: ``(n,)`` mean of ``p(x0)`` (None: the mean of the episodes' first states).
        start_std: ``(n,)`` its std (None: the first states' std, at least ``min_start_std``).
        min_start_std: a floor on every start std.
        start_mixture: ``p(x0)`` as a :class:`StartMixture` instead (then ``start_mean`` and
            ``start_std`` are unused).
    """

    state_dim: int
    angle_dims: tuple[int, ...]
    cost: SaturatingCost
    state_from_obs: StateMap = _identity
    state_diff: StateDiff = _difference
    start_mean: tuple[float, ...] | None = None
    start_std: tuple[float, ...] | None = None
    min_start_std: float = 1e-2
    start_mixture: StartMixture | None = None

    def __post_init__(self) -> None:
        n = self.state_dim
        if any(not 0 <= a < n for a in self.angle_dims):
            raise ValueError(f"angle_dims {self.angle_dims} outside the state's {n} dims")
        F = n + len(self.angle_dims)
        if self.cost.feature_dim != F:
            raise ValueError(f"the cost's matrix has {self.cost.feature_dim} columns; the features "
                             f"[x_plain, sin x_angle, cos x_angle] have {F}")
        for name in ("start_mean", "start_std"):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise ValueError(f"{name} must have {n} entries, got {v}")
        if self.start_mixture is not None and self.start_mixture.state_dim != n:
            raise ValueError(f"start_mixture has {self.start_mixture.state_dim} state dims, the task {n}")

    @property
    def feature_dim(self) -> int:
        """F = n + number of angles."""
        return self.state_dim + len(self.angle_dims)


def _tip_cost(length: float, width: float, cart: bool) -> SaturatingCost:
    """The tip's distance to the upright tip: pendulum features ``[phi_dot, sin, cos]`` (tip ``(l
    sin phi, l cos phi)``), cart-pole ``[x, x_dot, theta_dot, sin, cos]`` (tip ``(x - l sin theta,
    l cos theta)``); the upright tip is ``(0, l)``."""
    if cart:
        rows = ((1.0, 0.0, 0.0, -length, 0.0), (0.0, 0.0, 0.0, 0.0, length))
        return SaturatingCost(rows, (0.0, length), width)
    return SaturatingCost(((0.0, length, 0.0), (0.0, 0.0, length)), (0.0, length), width)


def _task_for(env_id: str | None, env_kwargs: dict[str, Any]) -> PILCOTask | None:
    """The shipped task of a known env (None for others)."""
    if env_id in ("mbrl/PendulumSwingUp-v0", "Pendulum-v1"):
        sincos = env_kwargs.get("obs", "sincos") == "sincos" or env_id == "Pendulum-v1"
        # mbrl's swing-up: phi = pi + U(-0.05, 0.05), phi_dot = U(-0.05, 0.05) (std 0.05 / sqrt 3).
        noise = float(env_kwargs.get("reset_noise", 0.05)) / math.sqrt(3)
        # Pendulum-v1 observes [cos, sin, theta_dot] as the swing-up does in "sincos" mode
        mode: pendulum.ObsMode = "sincos" if sincos else "angle"
        state = functools.partial(pendulum.state_from_observation, mode=mode)
        cost = _tip_cost(1.0, 0.5, cart=False)
        if env_id == "Pendulum-v1":
            # Pendulum-v1 starts anywhere, theta ~ U(-pi, pi) and theta_dot ~ U(-1, 1), which no one
            # Gaussian represents (results/pilco/README.md: with the data's first states as p(x0), or
            # the reset distribution's moments, no seed learned): p(x0) is that box as a mixture.
            mixture = StartMixture.uniform((-math.pi, -1.0), (math.pi, 1.0), PENDULUM_V1_START_PIECES)
            return PILCOTask(2, (0,), cost, state, pendulum.state_diff, start_mixture=mixture)
        return PILCOTask(2, (0,), cost, state, pendulum.state_diff, (math.pi, 0.0), (noise, noise))
    if env_id == "mbrl/CartPoleSwingUp-v0":
        trig = env_kwargs.get("obs", "state") == "trig"
        noise = float(env_kwargs.get("reset_noise", 0.1))
        width = float(env_kwargs.get("reward_width", 0.25))
        return PILCOTask(4, (2,), _tip_cost(float(env_kwargs.get("pole_length", 0.5)), width, cart=True),
                         functools.partial(cartpole.state_from_observation, mode="trig" if trig else "state"),
                         cartpole.state_diff, (0.0, 0.0, math.pi, 0.0), (noise,) * 4)
    return None


#: Pieces of Pendulum-v1's start box in :class:`StartMixture` (angle, velocity): 8 arcs of 45 degrees
#: (std 0.23 rad each) and the whole velocity range.
PENDULUM_V1_START_PIECES: tuple[int, int] = (8, 1)

#: The env ids with a shipped :class:`PILCOTask` (the cost: the pole tip's distance to upright).
PILCO_TASKS: tuple[str, ...] = ("mbrl/PendulumSwingUp-v0", "mbrl/CartPoleSwingUp-v0", "Pendulum-v1")


class PILCODynamics:
    """The GP of PILCO: inputs ``[f(x), u] (F + m)``, targets ``delta = x' - x (n)``, raw units.

    Unlike :class:`~mbrl_agents.models.gp.GPDynamics` it normalises nothing (the moments are
    propagated in the env's units; ARD length-scales and signal variances carry the scales) and
    works on the task's states: :meth:`fit` maps observations to states, :meth:`predict` takes
    states.

    Args:
        task: the env's task.
        action_dim: m.
        config: the GP's settings.
    """

    def __init__(self, task: PILCOTask, action_dim: int, config: GPConfig) -> None:
        self.task = task
        self.m = int(action_dim)
        self.gp = GaussianProcess(config)

    @property
    def fitted(self) -> bool:
        """Whether the GP has data and hyper-parameters."""
        return self.gp.fitted

    def inputs(self, x: Tensor, u: Tensor) -> Tensor:
        """``[f(x), u] (..., F + m)``."""
        return torch.cat((features(x, self.task.angle_dims), u), -1)

    def fit(self, data: Transitions) -> dict[str, float]:
        """Fits the GP (warm-started from the last hyper-parameters) on every transition.

        Returns:
            The GP's metrics plus ``noise_std_min`` / ``snr_max`` over outputs (over-confident fits
            show here first) and ``train_rmse_delta`` (in the targets' units, all dims).
        """
        d = data.to(torch.float64)
        x = self.task.state_from_obs(d.obs)
        delta = self.task.state_diff(self.task.state_from_obs(d.next_obs), x)
        Z = self.inputs(x, d.act)
        metrics = {k: float(v) for k, v in self.gp.fit(Z, delta).items()}
        with torch.no_grad():
            mean, _ = self.gp.predict(Z)
        sn = self.gp.noise_var.sqrt()
        metrics["noise_std_min"] = float(sn.min())
        metrics["snr_max"] = float((self.gp.signal_var.sqrt() / sn).max())
        metrics["train_rmse_delta"] = float((mean - delta).pow(2).mean().sqrt())
        return metrics

    def posterior(self) -> GPPosterior:
        """The GP's support form (for moment matching)."""
        return self.gp.posterior()

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Next-*state* mean and variance ``(..., n)`` for states ``x (..., n)``, actions ``(..., m)``."""
        mean, var = self.gp.predict(self.inputs(x, u))
        return x + mean, var

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One draw of the next state ``(..., n)`` (independent per dim)."""
        mean, var = self.predict(x, u)
        return mean + var.sqrt() * torch.randn(mean.shape, generator=generator, dtype=mean.dtype)

    def state_dict(self) -> dict[str, Any]:
        """The GP's data and hyper-parameters."""
        return {"gp": self.gp.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.gp.load_state_dict(state["gp"])


class _OutOfBudget(Exception):
    """Raised inside L-BFGS's closure when the evaluations or the time are used up."""


@dataclass
class _Search:
    """Book-keeping of one policy optimisation."""

    evaluations: int = 0
    failures: int = 0
    best: float = math.inf
    restarts: list[float] = field(default_factory=list)


class PILCOPolicy(PlannerPolicy):
    """PILCO's policy: ``u = squash(pi(f(x)))`` with ``pi`` linear or an RBF network, optimised by
    :meth:`improve` on the GP's moment-matched trajectories.

    Args (beyond :class:`~mbrl_agents.agents.base.PlannerPolicy`'s):
        controller: ``"rbf"`` or ``"linear"``.
        n_basis: RBF centres M.
        gp: :class:`~mbrl_agents.models.gp.GPConfig` overrides.
        task: a :class:`PILCOTask` as plain data (``angle_dims``, ``cost``, ``start_mean``,
            ``start_std``, or a uniform start box ``start_low``, ``start_high``, ``start_pieces``)
            for an env without a shipped one (its observation is then the state).
        max_evaluations: cost-and-gradient evaluations per optimisation (over all restarts).
        time_budget_s: wall-clock budget per optimisation.
        restarts: extra optimisations from a fresh random policy (the best result is kept).
        include_noise: propagate the GP's noise variances.
    """

    def __init__(self, *args: Any, controller: str = "rbf", n_basis: int = 50,
                 gp: dict[str, Any] | None = None,
                 task: dict[str, Any] | None = None, max_evaluations: int = 150, time_budget_s: float = 20.0,
                 restarts: int = 1, include_noise: bool = True, **kwargs: Any) -> None:
        observation_space, action_space = args[0], args[1]
        env_id, env_kwargs = kwargs.get("env_id"), kwargs.get("env_kwargs") or {}
        self.task = _resolve_task(env_id, env_kwargs, task, observation_space)
        self.gp_config = build_config(GPConfig, {"max_snr": 500.0, "max_lengthscale_ratio": 100.0,
                                                 "max_points": 600, **(gp or {})}, "gp")
        if controller not in ("rbf", "linear"):
            raise ValueError(f"controller must be 'rbf' or 'linear', got {controller!r}")
        if max_evaluations < 1 or time_budget_s <= 0 or restarts < 0:
            raise ValueError(f"need max_evaluations >= 1, time_budget_s > 0, restarts >= 0; got "
                             f"{max_evaluations}, {time_budget_s}, {restarts}")
        check_spaces(observation_space, action_space, "PILCO")  # also for a policy built on its own
        self.controller_kind, self.n_basis = controller, int(n_basis)
        self.max_evaluations, self.time_budget_s = int(max_evaluations), float(time_budget_s)
        self.restarts, self.include_noise = int(restarts), bool(include_noise)
        super().__init__(*args, **kwargs)
        self.u_mid = 0.5 * (self.u_high + self.u_low)
        self.u_half = 0.5 * (self.u_high - self.u_low)
        self.controller = self._new_controller()
        self.improved = False
        self.last_search: dict[str, float] = {}
        self.predicted_costs: Tensor | None = None  # (H + 1,) of the last optimised policy

    # ------------------------------------------------------------------ the model

    def _build_model(self) -> PILCODynamics:
        return PILCODynamics(self.task, self.act_dim, self.gp_config)

    @property
    def dynamics(self) -> PILCODynamics:
        """The GP dynamics."""
        return self.model_as(PILCODynamics)

    @property
    def ready(self) -> bool:
        """Whether the policy has been optimised once (before that, actions are uniformly random)."""
        return self.improved

    def _new_controller(self) -> LinearPolicy | RBFPolicy:
        F = self.task.feature_dim
        if self.controller_kind == "linear":
            return LinearPolicy(F, self.act_dim)
        return RBFPolicy(F, self.act_dim, self.n_basis)

    # ------------------------------------------------------------------ acting

    def _plan(self, obs: Tensor, starts: Tensor) -> tuple[Tensor, dict[str, float]]:
        x = self.task.state_from_obs(obs)
        f = features(x, self.task.angle_dims)
        u = squash(self.controller(f), self.u_mid.to(f), self.u_half.to(f))
        return u, {}

    # ------------------------------------------------------------------ policy search

    def start_distribution(self, data: Transitions, starts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``p(x0)`` as ``K`` weighted Gaussians: the task's mixture, its Gaussian, or the mean / std
        of the episodes' first states (``K = 1``).

        Args:
            data: every transition.
            starts: bool ``(N,)``: transition ``i`` begins an episode.

        Returns:
            ``means (K, n)``, ``covs (K, n, n)`` (diagonal, every std at least ``min_start_std``) and
            ``weights (K,)``.
        """
        t = self.task
        f64 = torch.float64
        if t.start_mixture is not None:
            mix = t.start_mixture
            means, std, weights = (torch.tensor(v, dtype=f64) for v in (mix.means, mix.stds, mix.weights))
        else:
            if t.start_mean is not None and t.start_std is not None:
                mean, sd = torch.tensor(t.start_mean, dtype=f64), torch.tensor(t.start_std, dtype=f64)
            else:
                x0 = t.state_from_obs(data.obs[starts].to(f64))
                mean = x0.mean(0) if t.start_mean is None else torch.tensor(t.start_mean, dtype=f64)
                sd = (x0.std(0) if x0.shape[0] > 1 else torch.zeros_like(mean)).nan_to_num(0.0)
                if t.start_std is not None:
                    sd = torch.tensor(t.start_std, dtype=f64)
            means, std, weights = mean[None], sd[None], torch.ones(1, dtype=f64)
        std = std.clamp_min(t.min_start_std)
        return means, torch.diag_embed(std * std), weights

    def trajectory_cost(self, mu0: Tensor, Sigma0: Tensor,
                        weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The expected cost of each state of a moment-matched trajectory under the current policy,
        from one start Gaussian or a mixture (:meth:`start_distribution`).

        Args:
            mu0: ``(n,)`` or ``(K, n)`` the start means.
            Sigma0: ``(n, n)`` or ``(K, n, n)``.
            weights: ``(K,)`` the components' weights (None: one Gaussian, or equal weights).

        Returns:
            ``costs (H + 1,)`` (the mixture's: the weighted mean over the components; differentiable
            w.r.t. the policy's parameters) and the means ``(H + 1, n)`` (``(K, H + 1, n)`` for a
            mixture).
        """
        t = self.task
        if mu0.ndim == 2 and mu0.shape[0] == 1:  # one Gaussian: the unbatched pass
            mu0, Sigma0 = mu0[0], Sigma0[0]
        traj, costs = propagate(self.dynamics, self.controller.bind(), mu0, Sigma0, self.horizon,
                                t.angle_dims, self.u_mid, self.u_half, t.cost, self.include_noise)
        if costs.ndim == 2:  # (K, H + 1)
            w = weights if weights is not None else costs.new_full((costs.shape[0],), 1.0 / costs.shape[0])
            costs = w.to(costs) @ costs
        return costs, traj.means

    def _initialise(self, data: Transitions, generator: torch.Generator) -> None:
        """A fresh random policy: RBF centres at visited states, length-scales (and the linear
        policy's gain scales) the visited features' spread, at least :data:`MIN_POLICY_SCALE`."""
        x = self.task.state_from_obs(data.obs.to(torch.float64))
        f = features(x, self.task.angle_dims)
        scale = f.std(0).clamp_min(MIN_POLICY_SCALE)
        if isinstance(self.controller, RBFPolicy):
            idx = torch.randperm(f.shape[0], generator=generator)[: self.n_basis]
            while idx.numel() < self.n_basis:  # fewer states than centres: repeat some
                idx = torch.cat((idx, idx))[: self.n_basis]
            self.controller.reset(f[idx], scale, generator)
        else:
            self.controller.reset(f.mean(0), scale, generator)

    def improve(self, data: Transitions, starts: Tensor) -> dict[str, float]:
        """Optimises the policy on the fitted GP: L-BFGS on the summed expected cost of ``H`` steps.

        The first start is the current policy (a fresh random one the first time), and its search
        may use the whole budget of evaluations and time. Up to ``restarts`` fresh random policies
        are then searched from on what it left, split evenly between them: a search stops early
        once two L-BFGS steps in a row gain nothing, e.g. in a saturated policy (``u = u_max``
        everywhere) whose gradient has vanished. A search that needs the whole budget is never cut
        short for a restart. The best policy found is kept. An evaluation that fails (a non-PSD
        covariance, NaN) counts as an infinite cost.

        Returns:
            ``expected_cost`` (of the kept policy, summed over ``t = 0 .. H``), ``optimisation_s``,
            ``evaluations``, ``failures``, ``starts`` (searches run), ``restart_best`` (index of
            the start that won),
            ``first_start_cost`` (the best loss, ``t = 1 .. H``, from the current policy).

        Raises:
            PlanningError: if no start gave a finite expected cost.
        """
        t0 = time.perf_counter()
        mu0, S0, w0 = self.start_distribution(data, starts)
        generator = torch.Generator().manual_seed(self.seed_value + 7919 * (1 + len(data)))
        if not self.improved:
            self._initialise(data, generator)
        search = _Search()
        best_state: dict[str, Tensor] | None = None
        best_index = -1
        n_starts = 1 + self.restarts
        for start in range(n_starts):
            eval_cap, budget_end = self.max_evaluations, t0 + self.time_budget_s
            if start > 0:  # a fresh start: an even share of what the searches before it left
                remaining = n_starts - start
                eval_cap = search.evaluations + (self.max_evaluations - search.evaluations) // remaining
                now = time.perf_counter()
                budget_end = now + (budget_end - now) / remaining
                if eval_cap <= search.evaluations or budget_end <= now:
                    break
                self._initialise(data, generator)
            value = self._lbfgs(mu0, S0, w0, search, budget_end, eval_cap)
            search.restarts.append(value)
            if value < search.best:
                search.best, best_index = value, start
                best_state = {k: v.detach().clone() for k, v in self.controller.state_dict().items()}
        if best_state is None:
            raise PlanningError(f"PILCO: no policy with a finite expected cost ({search.failures} failed "
                                f"evaluations); the GP may be degenerate (check model/snr_max)")
        self.controller.load_state_dict(best_state)
        with torch.no_grad():
            costs, _ = self.trajectory_cost(mu0, S0, w0)
        self.improved = True
        self.last_search = {
            "expected_cost": float(costs.sum()), "optimisation_s": time.perf_counter() - t0,
            "evaluations": float(search.evaluations), "failures": float(search.failures),
            "starts": float(len(search.restarts)), "restart_best": float(best_index),
            "first_start_cost": float(search.restarts[0]),
        }
        self.predicted_costs = costs.detach().clone()
        return dict(self.last_search)

    def _lbfgs(self, mu0: Tensor, S0: Tensor, w0: Tensor, search: _Search, budget_end: float,
               eval_cap: int) -> float:
        """L-BFGS from the current parameters until the budget ends; leaves the best point found in
        the controller and returns its loss (``inf`` if none was finite)."""
        params = [p for p in self.controller.parameters()]
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=20, history_size=20, line_search_fn="strong_wolfe")
        best = math.inf
        best_params = [p.detach().clone() for p in params]

        def closure() -> Tensor:
            nonlocal best
            if search.evaluations >= eval_cap or time.perf_counter() >= budget_end:
                raise _OutOfBudget
            opt.zero_grad()
            search.evaluations += 1
            try:
                costs, _ = self.trajectory_cost(mu0, S0, w0)
                loss = costs[1:].sum()
                if not bool(torch.isfinite(loss)):
                    raise ValueError("non-finite expected cost")
                loss.backward()
            except (ValueError, torch.linalg.LinAlgError):
                search.failures += 1
                for p in params:
                    p.grad = torch.zeros_like(p)
                return torch.tensor(1e10, dtype=torch.float64)
            value = float(loss.detach())
            if value < best:
                best = value
                for b, p in zip(best_params, params):
                    b.copy_(p.detach())
            return loss.detach()

        stall = 0
        try:
            while True:
                previous = best
                opt.step(closure)  # type: ignore[arg-type]
                stall = stall + 1 if best > previous - 1e-6 * max(1.0, abs(previous)) else 0
                if stall >= 2:  # converged (or stuck): leave the budget to the next start
                    break
        except _OutOfBudget:
            pass
        with torch.no_grad():
            for b, p in zip(best_params, params):
                p.copy_(b)
        return best

    # ------------------------------------------------------------------ persistence

    def _planner_state(self) -> dict[str, Any]:
        # the prediction too: a resumed run records the realised cost of the episode under way
        return {"improved": self.improved, "predicted_costs": self.predicted_costs}

    def _load_planner_state(self, state: dict[str, Any]) -> None:
        self.improved = bool(state.get("improved", False))
        predicted = state.get("predicted_costs")
        self.predicted_costs = None if predicted is None else predicted.to(torch.float64)


def _resolve_task(env_id: str | None, env_kwargs: dict[str, Any], task: dict[str, Any] | None,
                  observation_space: spaces.Space[Any]) -> PILCOTask:
    """The shipped task of ``env_id`` with ``task`` overrides, or one built from ``task`` alone."""
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise ValueError(f"PILCO needs a flat Box observation space, got {observation_space}")
    known = _task_for(env_id, env_kwargs)
    task = dict(task or {})
    valid = ("angle_dims", "cost", "cost_width", "start_mean", "start_std", "min_start_std", "start_low",
             "start_high", "start_pieces")
    unknown = sorted(set(task) - set(valid))
    if unknown:
        raise ValueError(f"unknown PILCO task settings {unknown}; valid: {', '.join(valid)}")
    cost = task.get("cost")
    if isinstance(cost, dict):
        cost = SaturatingCost.from_dict(cost)
    if "cost_width" in task:  # the shipped (or given) cost with another width
        base_cost = cost if cost is not None else (known.cost if known is not None else None)
        if base_cost is None:
            raise ValueError("task['cost_width'] needs a cost: pass task['cost'] for this env")
        cost = SaturatingCost(base_cost.matrix, base_cost.target, float(task["cost_width"]))
    if known is not None and not task:
        return known
    if known is None and cost is None:
        raise ValueError(
            f"PILCO needs a saturating cost for {env_id or 'this env'}: pass task={{'cost': {{'matrix': "
            f"[[...]], 'target': [...], 'width': w}}}} (a cost on the features [obs_plain, sin, cos of "
            f"task['angle_dims']]); shipped tasks: {', '.join(PILCO_TASKS)}")
    n = int(observation_space.shape[0]) if known is None else known.state_dim

    def floats(v: Any) -> tuple[float, ...] | None:
        return None if v is None else tuple(float(a) for a in v)

    base = known or PILCOTask(n, tuple(int(a) for a in task.get("angle_dims", ())), cost)  # type: ignore[arg-type]
    # p(x0): a uniform box given as start_low / start_high (a mixture); else a Gaussian given as
    # start_mean / start_std (None: from the data) replaces the shipped one, mixture or not
    mixture = base.start_mixture
    if "start_low" in task or "start_high" in task:
        if "start_low" not in task or "start_high" not in task:
            raise ValueError("task['start_low'] and task['start_high'] go together (a uniform start box)")
        pieces = task.get("start_pieces")
        mixture = StartMixture.uniform(floats(task["start_low"]) or (), floats(task["start_high"]) or (),
                                       None if pieces is None else tuple(int(k) for k in pieces))
    elif "start_pieces" in task:
        raise ValueError("task['start_pieces'] needs task['start_low'] and task['start_high']")
    elif "start_mean" in task or "start_std" in task:
        mixture = None
    return PILCOTask(
        base.state_dim, tuple(int(a) for a in task.get("angle_dims", base.angle_dims)),
        cost if cost is not None else base.cost, base.state_from_obs, base.state_diff,
        floats(task.get("start_mean", base.start_mean)), floats(task.get("start_std", base.start_std)),
        float(task.get("min_start_std", base.min_start_std)), mixture)


class TrialLimit(VecEnvWrapper):
    """Ends every training episode after ``steps`` steps, as a time-limit truncation (PILCO's trials).

    PILCO learns from trials as long as its planning horizon (pilco-matlab: ``T / dt`` steps), not
    from the env's own, longer episodes: with the same budget of env steps that is more episodes,
    so more fits and policy optimisations, each with data from the start distribution. A sub-env
    that reaches ``steps`` without ending is reset at once; its info gets
    ``terminal_observation``, ``TimeLimit.truncated = True`` and (as SB3's ``Monitor`` would write)
    ``episode = {"r", "l", "t"}``. Episodes that end earlier are left alone.

    Args:
        venv: the training VecEnv (flat Box observations).
        steps: the trial length, ``>= 1``.
    """

    def __init__(self, venv: VecEnv, steps: int) -> None:
        if steps < 1:
            raise ValueError(f"trial_steps must be >= 1, got {steps}")
        super().__init__(venv)
        self.steps = int(steps)
        self._lengths = np.zeros(venv.num_envs, dtype=np.int64)
        self._returns = np.zeros(venv.num_envs, dtype=np.float64)
        self._t0 = time.time()

    def reset(self) -> VecEnvObs:
        """Resets every sub-env and the counters."""
        self._lengths[:] = 0
        self._returns[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        """The wrapped step; a sub-env at ``steps`` steps is truncated and reset."""
        obs, rewards, dones, infos = self.venv.step_wait()
        self._lengths += 1
        self._returns += rewards
        for i in np.flatnonzero(~dones & (self._lengths >= self.steps)):
            assert isinstance(obs, np.ndarray)  # PILCO takes flat Box observations only
            info = infos[i]
            info["terminal_observation"] = obs[i].copy()
            info["TimeLimit.truncated"] = True
            info["episode"] = {"r": float(self._returns[i]), "l": int(self._lengths[i]),
                               "t": round(time.time() - self._t0, 6)}
            first, _ = self.venv.env_method("reset", indices=[int(i)])[0]
            obs[i] = first
            dones[i] = True
        self._lengths[dones] = 0
        self._returns[dones] = 0.0
        return obs, rewards, dones, infos


class PILCO(ModelBasedAlgorithm):
    """PILCO: GP dynamics, moment matching, analytic policy gradients (``--algo pilco``).

    Episodic: ``n_random`` random episodes, then after each episode refit the GP and re-optimise
    the policy; the policy acts deterministically for the whole next episode. Logs ``model/*``
    (the GP fit), ``pilco/expected_cost`` (the optimised policy's predicted summed cost),
    ``pilco/optimisation_s``, ``pilco/evaluations``, and after every episode run with an optimised
    policy ``pilco/realised_cost`` beside ``pilco/predicted_cost`` (the same sum over the
    episode's first ``H + 1`` real states); :attr:`cost_history` keeps those pairs.

    Args:
        env: env id, env or VecEnv (flat Box observations, bounded Box actions).
        horizon: H, the steps of each moment-matched trajectory (PILCO's ``T / dt``).
        controller: ``"rbf"`` (PILCO's RBF network, default) or ``"linear"``.
        n_basis: RBF centres.
        n_random: random episodes before the first fit.
        trial_steps: end every training episode after this many steps (:class:`TrialLimit`;
            PILCO's trials of the horizon's length, pilco-matlab's ``T / dt``); None: the env's own
            episodes. Evaluation episodes (``evaluate_policy``, ``train.py``'s) are not affected.
        gp: :class:`~mbrl_agents.models.gp.GPConfig` overrides (defaults here: ``max_snr=500``,
            ``max_lengthscale_ratio=100``, ``max_points=600``).
        task: :class:`PILCOTask` settings as plain data for envs without a shipped task
            (``cost``, ``angle_dims``, ``start_mean``, ``start_std``; ``start_low``, ``start_high`` and
            ``start_pieces`` for a uniform start box as a :class:`StartMixture`) or to override one.
        max_evaluations: cost-and-gradient evaluations per policy optimisation (all restarts).
        time_budget_s: wall-clock budget of a policy optimisation.
        restarts: at most this many extra searches per episode from fresh random policies, on
            the evaluations the current policy's search leaves (see :meth:`PILCOPolicy.improve`).
        include_noise: propagate the GP's noise variances.
        buffer_size, tensorboard_log, verbose, device, seed, threads: as in the other agents.
    """

    policy_class_default = PILCOPolicy
    policy: PILCOPolicy

    def __init__(self, env: Any, horizon: int = 40, controller: str = "rbf", n_basis: int = 50,
                 n_random: int = 1, trial_steps: int | None = None, gp: dict[str, Any] | None = None,
                 task: dict[str, Any] | None = None,
                 max_evaluations: int = 150, time_budget_s: float = 20.0, restarts: int = 1,
                 include_noise: bool = True, buffer_size: int = 1_000_000, tensorboard_log: str | None = None,
                 verbose: int = 0, device: torch.device | str = "auto", seed: int | None = None,
                 policy: Any = None, threads: int | str | None = "auto",
                 _init_setup_model: bool = True) -> None:
        if n_random < 1:
            raise ValueError(f"n_random must be >= 1 (the GP needs data), got {n_random}")
        policy_kwargs = {"horizon": int(horizon), "controller": controller, "n_basis": int(n_basis),
                         "gp": dict(gp or {}), "task": None if task is None else dict(task),
                         "max_evaluations": int(max_evaluations), "time_budget_s": float(time_budget_s),
                         "restarts": int(restarts), "include_noise": bool(include_noise)}
        self.n_random = int(n_random)
        if trial_steps is not None and trial_steps < 1:
            raise ValueError(f"trial_steps must be >= 1 (or None), got {trial_steps}")
        self.trial_steps = None if trial_steps is None else int(trial_steps)
        self.cost_history: list[dict[str, float]] = []
        self.search_history: list[dict[str, float]] = []
        self.trained_at_episode = -1
        super().__init__(env, policy_kwargs=policy_kwargs, learning_starts=0, refit_every=1,
                         buffer_size=buffer_size, tensorboard_log=tensorboard_log, verbose=verbose,
                         device=device,
                         seed=seed, policy=policy, threads=threads, _init_setup_model=_init_setup_model)
        self._episode_states: list[np.ndarray] = []

    # ------------------------------------------------------------------ the loop

    def _setup_learn(self, total_timesteps: int, callback: Any = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, Any]:
        if reset_num_timesteps:  # SB3 restarts its episode count
            self.trained_at_episode = -1
        # wrapped here rather than in __init__: SB3's load builds the agent before it sets the saved
        # trial_steps, and a checkpointed run resumes at an episode start (the counters at 0)
        if self.trial_steps is not None and self.env is not None and not isinstance(self.env, TrialLimit):
            self.env = TrialLimit(self.env, self.trial_steps)
        with warnings.catch_warnings():
            # SB3's EvalCallback compares the VecEnv types; the trials' wrapper differs by design
            # (evaluation runs the env's own episodes)
            warnings.filterwarnings("ignore", message="Training and eval env are not of the same type")
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name,
                                        progress_bar)

    def _sample_action(self, learning_starts: int, action_noise: Any = None,
                       n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        return super()._sample_action(0, action_noise, n_envs)

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        assert self._last_obs is not None
        first = self._last_episode_starts is None or bool(np.asarray(self._last_episode_starts)[0])
        if first:
            self._episode_states = []
        self._episode_states.append(np.asarray(self._last_obs)[0].copy())
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if bool(np.asarray(dones)[0]) and self.policy.predicted_costs is not None:
            self._record_realised(infos[0])

    def _record_realised(self, info: dict[str, Any]) -> None:
        """The finished episode's summed cost of its first ``H + 1`` states beside the prediction."""
        obs = list(self._episode_states)
        final = info.get("terminal_observation")
        if final is not None:
            obs.append(np.asarray(final))
        p = self.policy
        H = p.horizon
        states = p.task.state_from_obs(torch.as_tensor(np.stack(obs[: H + 1]), dtype=torch.float64))
        realised = float(p.task.cost(features(states, p.task.angle_dims)).sum())
        assert p.predicted_costs is not None
        predicted = float(p.predicted_costs[: states.shape[0]].sum())
        self.cost_history.append({"timesteps": float(self.num_timesteps), "predicted_cost": predicted,
                                  "realised_cost": realised, "states": float(states.shape[0])})
        self.logger.record("pilco/predicted_cost", predicted)
        self.logger.record("pilco/realised_cost", realised)

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """After every episode (once ``n_random`` are done): refit the GP, re-optimise the policy.

        SB3 calls it after every step (``train_freq`` of 1 step keeps ``learn``'s step counts exact);
        it works only when an episode has ended since the last time.
        """
        if self._episode_num < self.n_random or self._episode_num == self.trained_at_episode:
            return
        self.trained_at_episode = self._episode_num
        assert self.replay_buffer is not None and isinstance(self.action_space, spaces.Box)
        data = buffer_transitions(self.replay_buffer, self.action_space)
        starts = self._buffer_starts(len(data))
        if fit_and_log(self.policy.fit, data, self.logger, "PILCO", self.num_timesteps, self) is None:
            return
        try:
            metrics = self.policy.improve(data, starts)
        except DataError as err:
            warnings.warn(f"PILCO: policy optimisation skipped at {self.num_timesteps} steps: {err}",
                          stacklevel=2)
            return
        for key, value in metrics.items():
            self.logger.record(f"pilco/{key}", value)
        self.search_history.append({"timesteps": float(self.num_timesteps), **metrics})
        self._n_updates += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _buffer_starts(self, n: int) -> Tensor:
        """Bool ``(n,)``: which buffer transitions (in :func:`buffer_transitions` order, step-major
        over the parallel envs) begin an episode: the first step, and every step after a done."""
        assert self.replay_buffer is not None
        dones = np.asarray(self.replay_buffer.dones[: n // self.n_envs], dtype=bool)  # (steps, n_envs)
        starts = np.ones_like(dones)
        starts[1:] = dones[:-1]
        return torch.as_tensor(starts.reshape(-1)[:n])

    def summary_extras(self) -> dict[str, Any]:
        """For ``train.py --json-summary``: the predicted vs realised cost per episode and the last
        optimisation's figures."""
        return {"pilco_cost_history": list(self.cost_history), "pilco_searches": list(self.search_history)}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_episode_states"]


__all__ = ["PILCO", "PILCODynamics", "PILCOPolicy", "PILCOTask", "PILCO_TASKS", "StartMixture", "TrialLimit"]
