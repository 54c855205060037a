"""Probabilistic ensemble of Gaussian MLPs (PETS, Chua et al. 2018), all members in one batched op.

Notation: ``x (..., n)`` states, ``u (..., m)`` actions, ``E`` members, ``d`` the input width of
:class:`~mbrl_agents.models.base.IOTransform`. Every member maps normalised inputs ``z (d,)`` to a
Gaussian ``N(mu, diag(exp(logvar)))`` over the normalised delta target; the weights of layer ``l``
are stacked as ``W_l (E, d_l, d_l+1)`` and evaluated with one :func:`torch.baddbmm` for all members.

The log-variance head is softly bounded by learned ``max_logvar`` / ``min_logvar`` (softplus), and
the loss adds PETS' regulariser ``0.01 (sum max_logvar - sum min_logvar)``. The next-state mean of a
member is ``x + delta``; in angle dims it is not wrapped into ``[-pi, pi)`` (compare states with
:meth:`IOTransform.delta`, which wraps), so it stays smooth for Jacobians.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mbrl_agents.models.base import IOTransform
from mbrl_agents.models.data import DataError, Transitions, warm_refit

Propagation = Literal["ts1", "tsinf", "mean"]
PlanningDtype = Literal["float32", "bfloat16"]
PLANNING_DTYPES: tuple[str, ...] = ("float32", "bfloat16")
PROPAGATIONS: tuple[str, ...] = ("ts1", "tsinf", "mean")
_ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {
    "silu": F.silu, "relu": F.relu, "tanh": torch.tanh, "elu": F.elu}


@dataclass(frozen=True)
class EnsembleConfig:
    """Architecture, training and propagation settings of :class:`GaussianEnsemble`."""

    members: int = 5
    """E, the number of networks."""
    hidden: tuple[int, ...] = (200, 200, 200, 200)
    """Widths of the hidden layers."""
    activation: str = "silu"
    """Hidden activation: ``"silu"``, ``"relu"``, ``"tanh"`` or ``"elu"``."""
    learning_rate: float = 1e-3
    """Adam step size."""
    weight_decay: float = 5e-5
    """L2 weight decay on the layer weights (not on biases or the log-variance bounds)."""
    batch_size: int = 256
    """Transitions per member per gradient step."""
    epochs: int = 100
    """Maximum number of passes over the training data."""
    holdout_fraction: float = 0.1
    """Fraction of the transitions held out for early stopping, elite selection and metrics."""
    patience: int = 5
    """Epochs without held-out improvement of any member before training stops."""
    warm_start: bool = False
    """Refits continue from the last fit's weights (for at most ``warm_steps`` gradient steps)
    instead of training new networks from their initial weights."""
    warm_steps: int = 150
    """Maximum gradient steps (minibatches per member) of a warm-started refit: its cost is then
    bounded whatever the size of the data (150 steps of 32 are ~5 passes over 1,000 transitions)."""
    warm_after: int = 0
    """With ``warm_start``: refits start from scratch until the data hold this many transitions
    (early on, the data's distribution moves fastest and a fit from scratch is cheap)."""
    cold_refit_growth: float = 2.0
    """With ``warm_start``: a refit starts from scratch (``epochs``, early-stopped) when the data
    have grown by this factor since the last fit from scratch. Fits from scratch then happen at
    geometrically spaced sizes, so their total cost stays proportional to the final data, while
    a model fitted on the first few hundred transitions is not merely nudged towards ten times
    as many (warm refits alone lost half the swing-up's return at 600 steps)."""
    max_logvar_init: float = 0.5
    """Initial learned upper soft bound of the log-variance (of normalised delta targets)."""
    min_logvar_init: float = -10.0
    """Initial learned lower soft bound; lower it for (nearly) deterministic systems, whose
    residuals can be far below ``exp(-10)`` times the delta variance."""
    bootstrap: bool = True
    """Each member trains on its own bootstrap resample; else all on the data, shuffled per member."""
    num_elites: int | None = None
    """Members with the lowest held-out MSE used by predict/sample; None for all E."""
    recalibrate: bool = True
    """After training, scale the aleatoric variance per dim so held-out z-scores have variance 1."""
    propagation: Propagation = "ts1"
    """:meth:`GaussianEnsemble.sample`: ``"ts1"`` (random elite per row and call), ``"tsinf"``
    (member fixed per particle) or ``"mean"`` (the moment-matched Gaussian over elites)."""
    angle_dims: tuple[int, ...] = ()
    """State dims that are angles (radians): sin/cos features, wrapped deltas."""
    seed: int = 0
    """Seeds the initial weights, the held-out split, the bootstrap and the shuffling."""
    device: str = "auto"
    """Torch device of the networks; ``"auto"`` picks CUDA when available."""
    planning_dtype: PlanningDtype = "float32"
    """Dtype of the hidden layers in the planners' hot path (:meth:`GaussianEnsemble.sample_particles`):
    ``"float32"`` (the training dtype) or ``"bfloat16"``. The first layer (raw features, the
    input normalisation folded in) and the output's bias (the de-normalisation) stay in float32,
    so only the hidden products round to bfloat16's 8 mantissa bits (a relative error of about
    0.4 % of the predicted change, not of the state). On a CPU with AVX-512 BF16 such a product
    ran 3.4x faster (5 members x 100 rows x 128 x 128: 75 against 257 us) and a BallPaddle
    decision 21 % faster (``make bench``); without hardware support it may gain nothing or run
    slower. Training, the moment-matched predictions and the derivatives stay in float32."""

    def __post_init__(self) -> None:
        if self.members < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(f"members and hidden widths must be >= 1, got {self.members}, {self.hidden}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; valid: {', '.join(_ACTIVATIONS)}")
        if self.planning_dtype not in PLANNING_DTYPES:
            raise ValueError(f"unknown planning_dtype {self.planning_dtype!r}; valid: "
                             f"{', '.join(PLANNING_DTYPES)}")
        if self.propagation not in PROPAGATIONS:
            raise ValueError(f"unknown propagation {self.propagation!r}; valid: {', '.join(PROPAGATIONS)}")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if self.num_elites is not None and not 1 <= self.num_elites <= self.members:
            raise ValueError(f"num_elites must be in [1, members={self.members}], got {self.num_elites}")
        if self.batch_size < 1 or self.epochs < 1 or self.patience < 1 or self.warm_steps < 1:
            raise ValueError("batch_size, epochs, warm_steps and patience must be >= 1")
        if self.warm_after < 0:
            raise ValueError(f"warm_after must be >= 0, got {self.warm_after}")
        if not self.cold_refit_growth > 1.0:
            raise ValueError(f"cold_refit_growth must be > 1, got {self.cold_refit_growth}")
        if not self.min_logvar_init < self.max_logvar_init:
            raise ValueError("min_logvar_init must be below max_logvar_init")
        if self.learning_rate <= 0 or self.weight_decay < 0:
            raise ValueError("learning_rate must be > 0 and weight_decay >= 0")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "angle_dims", tuple(int(d) for d in self.angle_dims))


class _EnsembleMLP(nn.Module):
    """E MLPs with stacked weights ``W_l (E, d_l, d_l+1)``, biases ``b_l (E, 1, d_l+1)``."""

    def __init__(self, members: int, widths: list[int], n_out: int, activation: str,
                 logvar_bounds: tuple[float, float], generator: torch.Generator) -> None:
        super().__init__()
        self.act: Callable[[Tensor], Tensor] = _ACTIVATIONS[activation]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        dims = widths + [2 * n_out]
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            w = torch.empty(members, d_in, d_out)
            # PETS' initialisation: truncated normal with std 1 / (2 sqrt(d_in))
            std = 1.0 / (2.0 * math.sqrt(d_in))
            with torch.no_grad():
                w.normal_(0.0, std, generator=generator)
                w.clamp_(-2 * std, 2 * std)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(members, 1, d_out)))
        self.max_logvar = nn.Parameter(torch.full((members, 1, n_out), float(logvar_bounds[1])))
        self.min_logvar = nn.Parameter(torch.full((members, 1, n_out), float(logvar_bounds[0])))

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised-target mean and bounded log-variance.

        Args:
            z: ``(E, B, d)`` normalised inputs, one batch per member.

        Returns:
            ``mu (E, B, n)`` and ``logvar (E, B, n)``.
        """
        h = z
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self.act(h)
        mu, logvar = h.chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mu, logvar


def _gaussian_nll(mu: Tensor, logvar: Tensor, y: Tensor) -> Tensor:
    """Per-member mean Gaussian NLL (without the constant), ``(E,)``."""
    return 0.5 * ((y - mu).pow(2) * torch.exp(-logvar) + logvar).mean(dim=(1, 2))


class _Folded(NamedTuple):
    """Elite weights with the normalisation folded in (see :meth:`GaussianEnsemble._folded`)."""

    weights: list[Tensor]
    """Per layer ``(E_el, d_l, d_l+1)``."""
    biases: list[Tensor]
    """Per layer ``(E_el, 1, d_l+1)`` (the mixture layout has none for the last layer)."""
    offset: Tensor | None
    """Mixture layout: ``(n,)`` added after the sum over members."""
    max_logvar: Tensor | None = None
    """Member layout: ``(E_el, 1, n)`` soft upper bound of the normalised log-variance."""
    min_logvar: Tensor | None = None
    """Member layout: ``(E_el, 1, n)`` soft lower bound."""
    noise_scale: Tensor | None = None
    """Member layout: ``(n,)`` ``sqrt(var_scale) out_std``: state std per ``exp(logvar / 2)``."""


def _activation_and_slope(name: str, a: Tensor) -> tuple[Tensor, Tensor]:
    """``act(a)`` and its derivative ``act'(a)`` (elementwise, same shape) for the ensemble's activations."""
    if name == "silu":
        sig = torch.sigmoid(a)
        h = a * sig
        return h, sig + h * (1.0 - sig)  # d/da a sigma(a) = sigma + a sigma (1 - sigma)
    if name == "relu":
        return F.relu(a), (a > 0).to(a.dtype)
    if name == "tanh":
        h = torch.tanh(a)
        return h, 1.0 - h * h
    if name == "elu":
        h = F.elu(a)
        return h, torch.where(a > 0, torch.ones_like(a), h + 1.0)
    raise ValueError(f"unknown activation {name!r}; valid: {', '.join(_ACTIVATIONS)}")


class MeanDynamics:
    """The elite mixture's mean ``x' = E[f(x, u)]`` with fixed (folded) weights, and its Jacobians.

    Made by :meth:`GaussianEnsemble.mean_function`. Calling it is :meth:`GaussianEnsemble.predict_mean`;
    :meth:`jacobians` is what :func:`~mbrl_agents.control.derivatives.linearize` uses for it.

    Args:
        folded: the mixture layout of :meth:`GaussianEnsemble._folded`.
        transform: the model's feature map (angle dims as sin/cos).
        activation: the hidden layers' activation name.
        network_dtype: the weights' dtype (inputs are cast to it, the change back by promotion).
    """

    def __init__(self, folded: _Folded, transform: IOTransform, activation: str,
                 network_dtype: torch.dtype) -> None:
        assert folded.offset is not None
        self.hidden = list(zip(folded.weights[:-1], folded.biases, strict=True))
        self.last, self.offset = folded.weights[-1], folded.offset
        self.members = folded.weights[0].shape[0]
        self.transform, self.activation = transform, activation
        self.act = _ACTIVATIONS[activation]
        self.network_dtype = network_dtype
        self.n, self.m = transform.n, transform.m

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        """Mean next state ``(..., n)`` of ``x (..., n)``, ``u (..., m)``; differentiable."""
        z = self.transform.features(x, u)
        batch = z.shape[:-1]
        if z.dtype != self.network_dtype:
            z = z.to(self.network_dtype)
        h = z.reshape(1, -1, z.shape[-1]).expand(self.members, -1, -1)
        for w, b in self.hidden:
            h = self.act(torch.baddbmm(b, h, w))
        # a float32 change added to float64 states promotes to float64: no cast op needed
        return x + (torch.bmm(h, self.last).sum(0) + self.offset).reshape(*batch, self.n)

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``A = dx'/dx (..., n, n)`` and ``B = dx'/du (..., n, m)`` in ``x``'s dtype.

        Forward mode through the network, all points and members in batched products: the
        derivative of every hidden layer with respect to the ``d`` input features is carried as
        ``(E, R, d, width)`` (``R`` points), each layer multiplying it by its weights and by the
        activation's slope. Cheaper than a reverse pass per output at these sizes (no graph).

        Raises:
            ValueError: unless ``x`` and ``u`` have equal batch shapes.
        """
        if x.shape[:-1] != u.shape[:-1]:
            raise ValueError(f"jacobians needs x and u with equal batch shapes, got {tuple(x.shape)} and "
                             f"{tuple(u.shape)}")
        t, n, E = self.transform, self.n, self.members
        with torch.no_grad():
            z = t.features(x, u)
            batch, d = z.shape[:-1], z.shape[-1]
            zf = z.reshape(-1, d).to(self.network_dtype)
            R = zf.shape[0]
            h = zf.expand(E, R, d)
            D: Tensor | None = None  # (E, R, d, width): d(hidden) / d(features)
            for w, b in self.hidden:
                h, slope = _activation_and_slope(self.activation, torch.baddbmm(b, h, w))
                if D is None:  # first layer: d a / d z = W
                    D = w[:, None, :, :] * slope[:, :, None, :]
                else:
                    D = torch.bmm(D.reshape(E, R * d, -1), w).reshape(E, R, d, -1) * slope[:, :, None, :]
            assert D is not None
            G = torch.bmm(D.reshape(E, R * d, -1), self.last).reshape(E, R, d, n).sum(0)  # (R, d, n)
            G = G.transpose(-1, -2).to(x.dtype)  # (R, n, d): d(change) / d(features)
            eye = torch.eye(n, dtype=x.dtype, device=x.device)
            if not t.angle_dims:  # features = (x, u)
                A = eye + G[..., :n]
            else:  # features = (x_plain, sin x_angle, cos x_angle, u)
                xa = x.reshape(-1, n)[:, list(t.angle_dims)]  # (R, k)
                k = len(t.angle_dims)
                p = len(t.plain_dims)
                A = eye.expand(R, n, n).clone()
                A[..., list(t.plain_dims)] += G[..., :p]
                A[..., list(t.angle_dims)] += (G[..., p:p + k] * torch.cos(xa)[:, None, :]
                                               - G[..., p + k:p + 2 * k] * torch.sin(xa)[:, None, :])
            B = G[..., d - self.m:]
        return A.reshape(*batch, n, n), B.reshape(*batch, n, self.m)


class _Training(NamedTuple):
    """What :meth:`GaussianEnsemble._train` reports."""

    train_loss: float
    """The last epoch's mean per-member loss (normalised NLL without the constant)."""
    epochs: int
    """Epochs run."""
    best_mse: Tensor
    """``(E,)`` each member's best held-out MSE (normalised targets), on the CPU."""


class _BestWeights:
    """Early stopping's memory: each member's best held-out MSE and a copy of the weights that reached it.

    Args:
        net: the ensemble network, at its initial weights.
        mse: ``(E,)`` their held-out MSE.
    """

    def __init__(self, net: _EnsembleMLP, mse: Tensor) -> None:
        self.mse = mse
        self.params = [p.detach().clone() for p in net.parameters()]
        self.bad_epochs = 0

    def update(self, net: _EnsembleMLP, mse: Tensor, patience: int) -> bool:
        """Records the members whose held-out MSE ``mse (E,)`` improved by over 0.1 %.

        Returns:
            Whether to stop: no member has improved in ``patience`` epochs.
        """
        improved = mse < self.mse * (1 - 1e-3)
        if bool(improved.any()):
            self.bad_epochs = 0
            self.mse = torch.where(improved, mse, self.mse)
            with torch.no_grad():
                for b, p in zip(self.params, net.parameters(), strict=True):
                    b[improved] = p[improved]
            return False
        self.bad_epochs += 1
        return self.bad_epochs >= patience

    def restore(self, net: _EnsembleMLP) -> None:
        """Sets every member of ``net`` to its best weights."""
        with torch.no_grad():
            for b, p in zip(self.params, net.parameters(), strict=True):
                p.copy_(b)


class GaussianEnsemble:
    """PETS' probabilistic ensemble as a :class:`~mbrl_agents.models.base.ForwardModel`.

    Args:
        state_dim: n.
        action_dim: m.
        config: settings; the defaults are PETS' (5 members, 4 x 200 SiLU).
    """

    def __init__(self, state_dim: int, action_dim: int, config: EnsembleConfig = EnsembleConfig()) -> None:
        self.n, self.m = int(state_dim), int(action_dim)
        self.config = config
        if config.device == "auto":
            self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        else:
            self.device = torch.device(config.device)
        self.transform = IOTransform(self.n, self.m, config.angle_dims)
        self.net = self._build()
        self.elites = torch.arange(config.members)
        self.fitted = False
        #: ``(n,)`` post-hoc scale of the aleatoric variance, fitted on the held-out data (1: none)
        self.var_scale = torch.ones(state_dim, dtype=torch.float64)
        self.particle_members: Tensor | None = None
        self._cold_n = 0  # transitions of the last fit from scratch (warm_start's schedule)

    def _build(self) -> _EnsembleMLP:
        c = self.config
        g = torch.Generator().manual_seed(c.seed)
        widths = [self.transform.input_dim, *c.hidden]
        bounds = (c.min_logvar_init, c.max_logvar_init)
        return _EnsembleMLP(c.members, widths, self.n, c.activation, bounds, g).to(self.device)

    @property
    def members(self) -> int:
        """E."""
        return self.config.members

    # ----------------------------------------------------------------------------- training

    def fit(self, data: Transitions) -> dict[str, float]:
        """Refits all members on ``data``: from their initial weights, or (``warm_start``, after a
        first fit, until the data have grown by ``cold_refit_growth``) from the last fit's, for at
        most ``warm_steps`` gradient steps.

        The transform is fitted on all of ``data``; a random ``holdout_fraction`` is held out. Each
        epoch every member takes one pass over its (bootstrapped or shuffled) training indices;
        after each epoch the held-out MSE of every member is measured and its best weights kept.
        Training stops after ``patience`` epochs in which no member improved, or after ``epochs``.

        Returns:
            ``train_loss`` (last epoch's mean loss per member, normalised NLL without constant),
            ``holdout_nll`` (mean over elites, per dim, normalised targets, with the constant),
            ``holdout_mse`` (mean over elites, normalised targets), ``epochs``, ``n_train``,
            ``n_holdout``, and per state dim ``i`` for the moment-matched elite prediction:
            ``holdout_rmse_frac_{i}`` (RMSE over the std of the next state's dim ``i``),
            ``holdout_rmse_delta_frac_{i}`` (RMSE over the std of the delta ``x' - x``) and
            ``holdout_z_var_{i}`` (variance of ``(x' - mean) / sqrt(var)``; 1 if calibrated); dims
            whose change never exceeded the transform's ``min_std`` in ``data`` (e.g. a contact force
            that stayed 0) are left out, their fractions having no spread to be a fraction of.

        Raises:
            DataError: if the state/action dims differ from the model's, or the data are too few
                for a held-out split (at least one held-out and two training transitions).
        """
        c = self.config
        warm = warm_refit(c.warm_start, self.fitted, len(data), self._cold_n, c.cold_refit_growth,
                          c.warm_after)
        if not warm:
            self._cold_n = len(data)
        d64, train, held, g = self._split(data, refit_transform=not warm)
        Z, Y = self._network_io(train)
        Zh, Yh = self._network_io(held)
        if not warm:
            self.net = self._build()
        opt = self._optimizer()
        members = self._member_indices(len(train), g)
        training = self._train(torch.cat((Z, Y), dim=-1), Z.shape[-1], Zh, Yh, members, opt, g,
                               self.config.warm_steps if warm else None)
        self._select_elites(training.best_mse)
        self.fitted = True
        if self.config.recalibrate:
            self._recalibrate(held)
        return self._metrics(held, Zh, Yh, d64, training.train_loss, training.epochs, len(train))

    def _split(self, data: Transitions, refit_transform: bool = True
               ) -> tuple[Transitions, Transitions, Transitions, torch.Generator]:
        """Checks ``data``, fits the transform on all of it and splits off the held-out part.

        A warm-started refit keeps the transform (``refit_transform=False``): the network's
        weights are only meaningful in the normalisation they were trained in.

        Returns:
            ``data`` in float64, its training and held-out parts, and the generator (seeded
            ``seed + 1``) that drew the split and goes on to draw the bootstrap and the shuffles.
            With ``warm_start`` the split is :meth:`~mbrl_agents.models.data.Transitions.split_stable`.

        Raises:
            DataError: as :meth:`fit`.
        """
        c = self.config
        if data.state_dim != self.n or data.action_dim != self.m:
            raise DataError(f"data have n = {data.state_dim}, m = {data.action_dim}; the model was built "
                            f"for n = {self.n}, m = {self.m}")
        N = len(data)
        k = int(round(c.holdout_fraction * N))
        if k < 1 or N - k < 2:
            need = max(3, math.ceil(0.5 / c.holdout_fraction))
            raise DataError(f"the ensemble needs at least {need} transitions for a held-out split with "
                            f"holdout_fraction={c.holdout_fraction}, got {N}")
        d64 = data.to(torch.float64)
        if refit_transform:
            self.transform.fit(d64)
        g = torch.Generator().manual_seed(c.seed + 1)
        if c.warm_start:  # the held-out set must not take in points a warm network trained on
            train, held = d64.split_stable(c.holdout_fraction, c.seed + 1)
        else:
            train, held = d64.split(c.holdout_fraction, generator=g)
        return d64, train, held, g

    def _network_io(self, part: Transitions) -> tuple[Tensor, Tensor]:
        """Normalised float32 inputs ``Z (N, d)`` and delta targets ``Y (N, n)`` on the network's device."""
        Z = self.transform.inputs(part.obs, part.act).to(self.device, torch.float32)
        Y = self.transform.targets(part.obs, part.next_obs).to(self.device, torch.float32)
        return Z, Y

    def _optimizer(self) -> torch.optim.Adam:
        """Adam on the current network, weight decay on the layer weights only."""
        c, net = self.config, self.net
        decay = list(net.weights)
        other = list(net.biases) + [net.max_logvar, net.min_logvar]
        # fused: one kernel for all parameters' updates (CPU and CUDA), not a loop over tensors
        return torch.optim.Adam([{"params": decay, "weight_decay": c.weight_decay},
                                 {"params": other, "weight_decay": 0.0}], lr=c.learning_rate, fused=True)

    def _member_indices(self, n_train: int, g: torch.Generator) -> Tensor:
        """``(E, N_t)`` training indices per member: a bootstrap resample each, or all of them."""
        E = self.config.members
        if self.config.bootstrap:
            base = torch.randint(n_train, (E, n_train), generator=g)
        else:
            base = torch.arange(n_train).expand(E, n_train)
        return base.to(self.device)

    def _train(self, ZY: Tensor, d: int, Zh: Tensor, Yh: Tensor, members: Tensor, opt: torch.optim.Adam,
               g: torch.Generator, max_steps: int | None) -> _Training:
        """Epochs until ``epochs``, ``max_steps`` or early stopping; leaves each member at its best
        held-out weights.

        Args:
            ZY: ``(N_t, d + n)`` training inputs and targets side by side (one gather per batch).
            d: the input width.
            Zh: ``(N_h, d)`` held-out inputs.
            Yh: ``(N_h, n)`` held-out targets.
            members: ``(E, N_t)`` each member's training indices (:meth:`_member_indices`).
            opt: the optimiser of ``self.net``.
            g: the generator of the per-epoch shuffles.
            max_steps: the most gradient steps (None: no bound); the last epoch may be partial.
        """
        c, net = self.config, self.net
        best = _BestWeights(net, self._holdout_mse(Zh, Yh))
        epochs_run, train_loss = 0, float("nan")
        left = max_steps
        for _epoch in range(c.epochs):
            perm = torch.argsort(torch.rand(members.shape, generator=g), dim=1).to(self.device)
            idx = members.gather(1, perm)
            if left is not None:
                idx = idx[:, :left * c.batch_size]
                left -= -(-idx.shape[1] // c.batch_size)
            train_loss = self._train_epoch(ZY, d, idx, opt)
            epochs_run += 1
            if best.update(net, self._holdout_mse(Zh, Yh), c.patience) or left == 0:
                break
        best.restore(net)
        net.eval()
        return _Training(train_loss, epochs_run, best.mse)

    def _train_epoch(self, ZY: Tensor, d: int, idx: Tensor, opt: torch.optim.Adam) -> float:
        """One pass of every member over its indices ``idx (E, N_t)``, in batches of ``batch_size``.

        Returns:
            The epoch's mean per-member loss (normalised NLL without the constant).
        """
        net, batch_size = self.net, self.config.batch_size
        total, steps = torch.zeros((), device=self.device), 0
        net.train()
        for s in range(0, idx.shape[1], batch_size):
            zy = ZY[idx[:, s:s + batch_size]]  # (E, b, d + n): inputs and targets in one gather
            mu, logvar = net(zy[..., :d])
            nll = _gaussian_nll(mu, logvar, zy[..., d:])  # (E,)
            loss = nll.sum() + 0.01 * (net.max_logvar.sum() - net.min_logvar.sum())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += nll.detach().mean()
            steps += 1
        return float(total) / steps

    def _select_elites(self, best_mse: Tensor) -> None:
        """Keeps the ``num_elites`` members of lowest held-out MSE ``best_mse (E,)`` (sorted indices)."""
        n_el = self.config.num_elites or self.config.members
        self.elites = torch.argsort(best_mse.cpu())[:n_el].sort().values

    @torch.no_grad()
    def _recalibrate(self, held: Transitions) -> None:
        """Scales the aleatoric variance per dim so that held-out z-scores have variance 1.

        The NLL-trained variance heads shrink slowly towards residuals far below the data's
        spread (on a deterministic simulator they stay ~20x too wide); one scalar per output dim,
        found by bisection on ``mean(err^2 / (epistemic + c aleatoric)) = 1``, corrects that.
        """
        self.var_scale = torch.ones(self.n, dtype=torch.float64)
        mean, epi, alea = self.predict_decomposed(held.obs, held.act)
        err2 = self.transform.delta(mean, held.next_obs).pow(2).double()
        epi, alea = epi.double(), alea.double().clamp_min(1e-30)
        lo = torch.full((self.n,), -30.0, dtype=torch.float64)
        hi = torch.full((self.n,), 30.0, dtype=torch.float64)
        for _ in range(60):  # log c by bisection: z^2 decreases in c
            mid = 0.5 * (lo + hi)
            z2 = (err2 / (epi + torch.exp(mid) * alea)).mean(0)
            lo, hi = torch.where(z2 > 1, mid, lo), torch.where(z2 > 1, hi, mid)
        self.var_scale = torch.exp(0.5 * (lo + hi))

    @torch.no_grad()
    def _holdout_mse(self, Zh: Tensor, Yh: Tensor) -> Tensor:
        """``(E,)`` held-out MSE of every member (normalised targets), on the CPU.

        Args:
            Zh: ``(N_h, d)`` held-out inputs.
            Yh: ``(N_h, n)`` held-out targets.
        """
        mu, _ = self.net(Zh.expand(self.members, *Zh.shape))
        return (mu - Yh).pow(2).mean(dim=(1, 2)).cpu()

    @torch.no_grad()
    def _metrics(self, held: Transitions, Zh: Tensor, Yh: Tensor, data: Transitions, train_loss: float,
                 epochs: int, n_train: int) -> dict[str, float]:
        """:meth:`fit`'s metrics (see there) on the held-out part ``held``.

        Args:
            held: the held-out transitions.
            Zh: ``(N_h, d)`` their network inputs.
            Yh: ``(N_h, n)`` their normalised targets.
            data: all transitions (float64), for the stds the RMSEs are relative to.
            train_loss: the last epoch's mean training loss.
            epochs: epochs run.
            n_train: training transitions.
        """
        mu, logvar = self.net(Zh.expand(self.members, *Zh.shape))
        el = self.elites.to(self.device)
        mu, logvar = mu[el], logvar[el]
        nll = 0.5 * ((Yh - mu).pow(2) * torch.exp(-logvar) + logvar + math.log(2 * math.pi))
        out: dict[str, float] = {
            "train_loss": train_loss, "holdout_nll": float(nll.mean()),
            "holdout_mse": float((Yh - mu).pow(2).mean()), "epochs": float(epochs),
            "n_train": float(n_train), "n_holdout": float(len(held)),
        }
        mean, var = self.predict(held.obs, held.act)
        err = self.transform.delta(mean, held.next_obs)  # wrapped in angle dims
        rmse = err.pow(2).mean(0).sqrt()
        state_std = data.next_obs.std(0)
        delta_std = self.transform.delta(data.obs, data.next_obs).std(0)
        z_var = (err / var.sqrt()).var(0, correction=0)  # finite for a single held-out row
        for i in range(self.n):
            if float(delta_std[i]) <= self.transform.min_std:  # a dim that never changed: no spread
                continue
            out[f"holdout_rmse_frac_{i}"] = float(rmse[i] / state_std[i])
            out[f"holdout_rmse_delta_frac_{i}"] = float(rmse[i] / delta_std[i])
            out[f"holdout_z_var_{i}"] = float(z_var[i])
        return out

    # ----------------------------------------------------------------------------- prediction

    def _check_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("GaussianEnsemble is not fitted: call fit(data) or load_state_dict first")

    def _inputs(self, x: Tensor, u: Tensor) -> tuple[Tensor, torch.Size]:
        """Flat normalised float32 inputs ``(R, d)`` on the network's device, and the batch shape."""
        z = self.transform.inputs(x, u)
        batch = z.shape[:-1]
        return z.reshape(-1, z.shape[-1]).to(self.device, torch.float32), batch

    def _to_state(self, x: Tensor, mu: Tensor, logvar: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised-target moments (any device, float32) to next-state mean and variance in x's dtype."""
        mu = mu.to(x.device, x.dtype)
        var = torch.exp(logvar).to(x.device, x.dtype) * self.var_scale.to(x.device, x.dtype)
        return self.transform.next_state(x, mu, var)

    def predict_members(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Next-state mean and aleatoric variance of every member (elites or not).

        Args:
            x: ``(..., n)`` states.
            u: ``(..., m)`` actions (broadcast against ``x``'s batch dims).

        Returns:
            ``mean (E, ..., n)`` and ``var (E, ..., n)``, in ``x``'s dtype and device; differentiable.
        """
        self._check_fitted()
        z, batch = self._inputs(x, u)
        mu, logvar = self.net(z.expand(self.members, *z.shape))
        shape = (self.members, *batch, self.n)
        return self._to_state(x, mu.reshape(shape), logvar.reshape(shape))

    def predict_decomposed(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The elite mixture's mean, epistemic and aleatoric variance.

        Returns:
            ``mean (..., n)`` (mean of the elites' means), ``epistemic (..., n)`` (population
            variance of the elites' means) and ``aleatoric (..., n)`` (mean of the elites'
            variances); ``predict``'s variance is their sum.
        """
        means, vars_ = self.predict_members(x, u)
        el = self.elites.to(means.device)
        means, vars_ = means[el], vars_[el]
        mean = means.mean(0)
        return mean, (means - mean).pow(2).mean(0), vars_.mean(0)

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Moment-matched elite mixture: mean ``(..., n)``, variance aleatoric + epistemic ``(..., n)``.

        Differentiable w.r.t. ``x`` and ``u``; batched over any leading dims.
        """
        mean, epi, alea = self.predict_decomposed(x, u)
        return mean, epi + alea

    def predict_mean(self, x: Tensor, u: Tensor) -> Tensor:
        """The elite mixture's mean ``(..., n)`` only: :meth:`predict`'s mean at a fraction of the cost.

        The hot path of planners on the mean model (iLQR). It runs a copy of the elites' weights
        in ``x``'s dtype and device (see :meth:`_folded`) with the output de-normalisation and the
        mean over members folded into the last layer (only the mean half of it): no variance
        heads, no dtype round trips. Differentiable w.r.t. ``x`` and ``u`` (not w.r.t. the
        network's weights: train through :meth:`fit`).
        """
        return self.mean_function(x.dtype, x.device)(x, u)

    def mean_function(self, dtype: torch.dtype, device: torch.device,
                      network_dtype: torch.dtype | None = None) -> MeanDynamics:
        """:meth:`predict_mean` with the current weights bound once, for states in ``dtype`` on ``device``.

        For a solver that calls the mean many times on unchanged weights (one iLQR solve): it
        skips :meth:`predict_mean`'s per-call check that the cached folded weights are current,
        and its :meth:`MeanDynamics.jacobians` gives ``df/dx``, ``df/du`` in one forward-mode pass.
        The function keeps the weights of the moment it was made (a refit does not reach it).

        Args:
            dtype: the states' and actions' dtype (and the result's).
            device: their device.
            network_dtype: run the network in this dtype (default ``dtype``): e.g. float32, the
                dtype it was trained in, for float64 states. Only the predicted change
                ``x' - x`` is computed in it; it is added to ``x`` in ``dtype``. On a CPU,
                float32 halves the time of the network's matrix products and activations.
        """
        self._check_fitted()
        net_dtype = dtype if network_dtype is None else network_dtype
        return MeanDynamics(self._folded(net_dtype, device, mixture=True), self.transform,
                            self.config.activation, net_dtype)

    def _folded(self, dtype: torch.dtype, device: torch.device, mixture: bool) -> _Folded:
        """The elites' weights with the normalisation folded in, in ``dtype`` on ``device`` (cached).

        The first layer acts on raw features: ``((z - m) / s) W + b = z (W / s) + (b - (m / s) W)``.
        ``mixture``: the last layer keeps only its mean half, scaled by ``out_std / E_el`` so that
        the sum over members plus ``offset`` is the de-normalised mixture mean (minus ``x``).
        Otherwise the last layer's mean half is de-normalised per member (``out_mean`` in its
        bias) and ``noise_scale`` turns ``exp(logvar / 2)`` into a standard deviation of the state.
        A copy is rebuilt whenever the weights, the elites, the normalisation or the variance
        scale change (optimiser steps and ``load_state_dict`` bump tensor versions; refits
        assign new tensors).
        """
        t = self.transform
        params = getattr(self, "_folded_params", None)
        if params is None or params[0] is not self.net:  # the parameter list, read once per network
            params = (self.net, list(self.net.parameters()))
            self._folded_params = params
        key = (dtype, device, [p._version for p in params[1]],
               [(id(v), v._version) for v in (self.elites, t.in_mean, t.in_std, t.out_mean, t.out_std,
                                               self.var_scale)])
        cache: dict[bool, tuple[Any, _Folded]] = self.__dict__.setdefault("_folded_cache", {})
        hit = cache.get(mixture)
        if hit is not None and hit[0] == key:
            return hit[1]
        n = self.n
        with torch.no_grad():
            el = self.elites.to(self.device)
            ws = [w[el].to(device, dtype) for w in self.net.weights]
            bs = [b[el].to(device, dtype) for b in self.net.biases]
            mean_in, std_in = t.in_mean.to(ws[0]), t.in_std.to(ws[0])
            bs[0] = bs[0] - ((mean_in / std_in) @ ws[0])[:, None, :]
            ws[0] = ws[0] / std_in[:, None]
            std_out, mean_out = t.out_std.to(ws[0]), t.out_mean.to(ws[0])
            if mixture:
                scale = std_out / len(el)
                ws[-1] = ws[-1][..., :n] * scale
                offset = (bs[-1][..., :n] * scale).sum(0)[0] + mean_out
                folded = _Folded(ws, bs[:-1], offset)
            else:
                ws[-1] = torch.cat((ws[-1][..., :n] * std_out, ws[-1][..., n:]), dim=-1)
                bs[-1] = torch.cat((bs[-1][..., :n] * std_out + mean_out, bs[-1][..., n:]), dim=-1)
                folded = _Folded(ws, bs, None, self.net.max_logvar[el].to(device, dtype),
                                 self.net.min_logvar[el].to(device, dtype),
                                 self.var_scale.to(device, dtype).sqrt() * std_out)
        cache[mixture] = (key, folded)
        return folded

    def _low_precision(self, f: _Folded) -> tuple[list[Tensor], list[Tensor]] | None:
        """bfloat16 copies of what the bfloat16 path multiplies in it: ``f.weights[1:]`` and the
        hidden biases ``f.biases[1:-1]`` (the first layer and the output bias stay float32), or
        None for ``planning_dtype`` float32. Cached per folded copy, so rebuilt exactly when
        :meth:`_folded` rebuilds."""
        if self.config.planning_dtype == "float32":
            return None
        hit = self.__dict__.get("_low_cache")
        if hit is not None and hit[0] is f:
            return hit[1]
        low = ([w.to(torch.bfloat16) for w in f.weights[1:]], [b.to(torch.bfloat16) for b in f.biases[1:-1]])
        self._low_cache = (f, low)
        return low

    def _predict_rows(self, x: Tensor, u: Tensor, member: Tensor) -> tuple[Tensor, Tensor]:
        """Each row through its own member only: ``member (...)`` indices, batch shape of ``x``/``u``.

        Rows are grouped by member into a padded ``(E, C, d)`` batch, ``C`` the largest group, so
        the cost is that of about ``R / E`` rows per member, not ``R``.
        """
        z, batch = self._inputs(x, u)
        idx = member.to(self.device).expand(batch).reshape(-1)
        order = torch.argsort(idx, stable=True)
        sidx = idx[order]
        counts = torch.bincount(idx, minlength=self.members)
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.arange(idx.numel(), device=self.device) - starts[sidx]
        C = int(counts.max()) if idx.numel() else 0
        padded = z.new_zeros(self.members, C, z.shape[-1]).index_put((sidx, pos), z[order])
        mu_p, lv_p = self.net(padded)
        mu = mu_p.new_empty(idx.numel(), self.n).index_put((order,), mu_p[sidx, pos])
        lv = lv_p.new_empty(idx.numel(), self.n).index_put((order,), lv_p[sidx, pos])
        return self._to_state(x, mu.reshape(*batch, self.n), lv.reshape(*batch, self.n))

    def assign_members(self, num_particles: int, generator: torch.Generator | None = None) -> Tensor:
        """Draws and stores a member (an elite, uniformly) per particle for TS-infinity.

        Returns:
            ``(num_particles,)`` member indices, also kept for :meth:`sample`.
        """
        self._check_fitted()
        dev = generator.device if generator is not None else torch.device("cpu")
        pick = torch.randint(len(self.elites), (int(num_particles),), generator=generator, device=dev)
        self.particle_members = self.elites[pick.cpu()]
        return self.particle_members

    def sample(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None,
               member_idx: Tensor | None = None) -> Tensor:
        """One draw ``(..., n)`` of the next state under the configured propagation.

        - ``"ts1"``: a uniformly random elite per row, new every call.
        - ``"tsinf"``: the member of each particle, from ``member_idx`` or else the assignments of
          :meth:`assign_members`; particles are ``x``'s leading dim (``(P, n)`` or ``(P, ..., n)``).
        - ``"mean"``: a draw from :meth:`predict`'s moment-matched Gaussian.

        Args:
            x: ``(..., n)`` states.
            u: ``(..., m)`` actions.
            generator: source of the member choice and the Gaussian noise (any device).
            member_idx: member indices (0..E-1, elite or not) whose shape is a prefix of the batch
                shape, e.g. ``(P,)``; given, it overrides the propagation mode's member choice.

        Raises:
            RuntimeError: for ``"tsinf"`` without ``member_idx`` or assignments matching ``x``.
        """
        self._check_fitted()
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        gdev = generator.device if generator is not None else torch.device("cpu")
        mode = self.config.propagation
        if member_idx is None and mode == "tsinf":
            pm = self.particle_members
            if pm is None or len(batch) == 0 or pm.shape[0] != batch[0]:
                have = None if pm is None else tuple(pm.shape)
                raise RuntimeError(f"tsinf needs member_idx or assign_members(P) with P = x.shape[0] "
                                   f"(assignments {have}, batch {tuple(batch)})")
            member_idx = pm
        if member_idx is not None:
            mi = member_idx.reshape(*member_idx.shape, *([1] * (len(batch) - member_idx.dim())))
            mean, var = self._predict_rows(x, u, mi.long())
        elif mode == "ts1":
            pick = torch.randint(len(self.elites), tuple(batch), generator=generator, device=gdev)
            mean, var = self._predict_rows(x, u, self.elites[pick.cpu()])
        else:
            mean, var = self.predict(x, u)
        eps = torch.randn(mean.shape, generator=generator, device=gdev, dtype=mean.dtype)
        return mean + var.sqrt() * eps.to(mean.device)

    def sample_particles(self, x: Tensor, u: Tensor, generator: torch.Generator | None = None,
                         noise: bool = True) -> Tensor:
        """TS-infinity for a particle axis: particle ``j`` always follows elite ``j mod E_el``.

        The same propagation as :meth:`sample` with ``member_idx = elites[arange(K) % E_el]``, but
        the particles are regrouped by a reshape (no sort or scatter), so each elite's network
        sees only its own ``R / E_el`` rows: this is the planners' hot path.

        Args:
            x: ``(..., K, n)`` states, ``K`` particles last before the state dim, a multiple of
                the number of elites.
            u: ``(..., K, m)`` actions (broadcast against ``x``).
            generator: source of the Gaussian noise (any device).
            noise: add the aleatoric noise (else each particle follows its member's mean).

        Returns:
            ``(..., K, n)`` next states in ``x``'s dtype and device.

        Raises:
            ValueError: if ``K`` is not a multiple of the number of elites.
        """
        self._check_fitted()
        if x.shape[:-1] == u.shape[:-1]:
            batch = x.shape[:-1]
        else:
            batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        K, Ee = batch[-1], len(self.elites)
        if K % Ee:
            raise ValueError(f"sample_particles needs a particle count that is a multiple of the "
                             f"{Ee} elites, got {K}")
        # the network's own dtype (float32), the normalisation folded into the weights
        f = self._folded(torch.float32, self.device, mixture=False)
        assert f.max_logvar is not None and f.min_logvar is not None and f.noise_scale is not None
        z = self.transform.features(x, u).to(self.device, torch.float32)  # (..., K, d)
        d, lead, n = z.shape[-1], batch[:-1], self.n
        h = z.reshape(-1, K // Ee, Ee, d).permute(2, 0, 1, 3).reshape(Ee, -1, d)
        low = self._low_precision(f)
        last = len(f.weights) - 1
        for i, (w, b) in enumerate(zip(f.weights, f.biases, strict=True)):
            if low is None or i == 0:  # float32: everything, or the raw features' layer
                h = torch.baddbmm(b, h, w)
            elif i < last:
                h = torch.baddbmm(low[1][i - 1], h, low[0][i - 1])
            else:  # the de-normalising bias added in float32
                h = torch.bmm(h, low[0][i - 1]).float() + b
            if i < last:
                h = self.net.act(h)
                if low is not None and i == 0:
                    h = h.to(torch.bfloat16)
        delta, logvar = h[..., :n], h[..., n:]
        if noise:
            logvar = f.max_logvar - F.softplus(f.max_logvar - logvar)
            logvar = f.min_logvar + F.softplus(logvar - f.min_logvar)
            delta = torch.cat((delta, torch.exp(0.5 * logvar) * f.noise_scale), dim=-1)
        # back from (member, row, .) to the particles' layout (..., K, .)
        out = delta.reshape(Ee, -1, K // Ee, delta.shape[-1]).permute(1, 2, 0, 3)
        out = out.reshape(*lead, K, delta.shape[-1]).to(x.device, x.dtype)
        mean = x + out[..., :n]
        if not noise:
            return mean
        gdev = generator.device if generator is not None else torch.device("cpu")
        eps = torch.randn(mean.shape, generator=generator, device=gdev, dtype=mean.dtype)
        return torch.addcmul(mean, out[..., n:], eps.to(mean.device))

    # ----------------------------------------------------------------------------- persistence

    def state_dict(self) -> dict[str, Any]:
        """Config, dims, transform, network tensors (on the CPU), elites and the fitted flag."""
        return {"config": asdict(self.config), "n": self.n, "m": self.m,
                "transform": self.transform.state_dict(),
                "net": {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
                "elites": self.elites.clone(), "fitted": self.fitted, "var_scale": self.var_scale.clone(),
                "cold_n": self._cold_n}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict` onto this model's device (its config is replaced)."""
        cfg = dict(state["config"])
        cfg["hidden"], cfg["angle_dims"] = tuple(cfg["hidden"]), tuple(cfg["angle_dims"])
        self.config = EnsembleConfig(**cfg)
        self.n, self.m = int(state["n"]), int(state["m"])
        self.transform = IOTransform.from_state_dict(state["transform"])
        self.net = self._build()
        self.net.load_state_dict(state["net"])
        self.net.eval()
        self.elites = torch.as_tensor(state["elites"]).long().cpu()
        self.fitted = bool(state["fitted"])
        self.var_scale = torch.as_tensor(state.get("var_scale", torch.ones(self.n)), dtype=torch.float64)
        self._cold_n = int(state.get("cold_n", 0))
        self.particle_members = None
