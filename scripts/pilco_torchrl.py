#!/usr/bin/env python
"""Side-by-side check of our PILCO moment matching against TorchRL's (``GPWorldModel``).

Runs in a scratch venv that has TorchRL, BoTorch and GPyTorch (not project dependencies), e.g.::

    python3 -m venv /tmp/trl_venv
    /tmp/trl_venv/bin/pip install torch==2.13.0
    echo 'torch==2.13.0' > /tmp/trl_constraints.txt
    /tmp/trl_venv/bin/pip install -c /tmp/trl_constraints.txt torchrl==0.14.1 botorch gpytorch
    OMP_NUM_THREADS=1 PYTHONPATH=. /tmp/trl_venv/bin/python scripts/pilco_torchrl.py \
        --out results/pilco/torchrl/torchrl.json

What it does (all float64, one thread):

1. Seeded data: ``N`` inputs ``x~ = [x, u]`` (``n`` state dims, ``m`` action dims, ``D = n + m``)
   and ``E = n`` targets ``delta = f(x~) + noise`` (a smooth non-linear ``f``).
2. Fixed, non-trivial ARD hyper-parameters (length-scales ``l (E, D)``, signal variances ``s^2``,
   noise variances ``sn^2``), set in our :class:`GaussianProcess` and in TorchRL's
   ``GPWorldModel`` (BoTorch ``SingleTaskGP`` per output, ``outcome_transform=None``, then
   TorchRL's own ``_extract_and_cache_parameters``: the code ``GPWorldModel.fit`` runs after its
   optimiser).
3. One-step moment matching at several random Gaussian inputs: mean, covariance and Cov[x~, delta].
4. A ``T``-step trajectory under ``u = K x + k``, its summed expected saturating cost and the
   gradient of that cost w.r.t. ``K`` and ``k``; TorchRL's chain is its ``GPWorldModel.forward``
   called ``T`` times (it has no multi-step API) and ``ExponentialQuadraticCost``.
5. Timings: one trajectory + cost, forward, and forward + backward (median of ``--repeats``).

Two comparisons are reported, because TorchRL hard-codes three numerical jitters that our code
does not add: ``+1e-6`` on the noise in ``K + sn^2 I`` (its beta and ``(K + sn^2 I)^-1``; the
predictive covariance then adds ``sn^2`` without it), ``+1e-8 I`` on every propagated state
covariance, and ``+1e-5 I`` inside the saturating cost's ``I + W^1/2 S W^1/2``.

* ``as_is``: both libraries called as a user would, same hyper-parameters.
* ``matched``: our pieces with TorchRL's jitters reproduced on our side (noise ``sn^2 + 1e-6`` in our
  GP, ``include_noise=False`` plus ``sn^2``; ``+1e-8 I`` per step; the cost's ``1e-5`` via an exact
  rewrite of our cost). This isolates the arithmetic.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

torch.set_num_threads(1)
torch.set_default_dtype(torch.float64)

import botorch  # noqa: E402
import gpytorch  # noqa: E402
import tensordict  # noqa: E402
import torchrl  # noqa: E402
from botorch.models import ModelListGP, SingleTaskGP  # noqa: E402
from gpytorch.kernels import RBFKernel, ScaleKernel  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.modules import GPWorldModel  # noqa: E402
from torchrl.objectives.pilco import ExponentialQuadraticCost  # noqa: E402

import mbrl_agents.models.gp as _gp_mod  # noqa: E402
import mbrl_agents.models.moment_matching as _mm_mod  # noqa: E402
import mbrl_agents.models.trajectory as _tr_mod  # noqa: E402
from mbrl_agents.models.gp import GaussianProcess  # noqa: E402
from mbrl_agents.models.moment_matching import moment_match  # noqa: E402
from mbrl_agents.models.trajectory import expected_saturating_cost, linear_policy, propagate  # noqa: E402

# the exact source of our three modules as imported (the work tree may hold uncommitted changes)
MODULE_SHA256 = {Path(mod.__file__).name: hashlib.sha256(Path(mod.__file__).read_bytes()).hexdigest()
                 for mod in (_gp_mod, _mm_mod, _tr_mod)}

F64 = torch.float64
TRL_NOISE_JITTER = 1e-6  # GPWorldModel._extract_and_cache_parameters: K + (sn^2 + 1e-6) I
TRL_STATE_JITTER = 1e-8  # GPWorldModel.uncertain_forward: Sigma_t + 1e-8 I
TRL_COST_JITTER = 1e-5  # ExponentialQuadraticCost: I + U S U + 1e-5 I


# ------------------------------------------------------------------------------------- data
def make_problem(N: int, n: int, m: int, seed: int) -> dict[str, Tensor]:
    """Seeded data, hyper-parameters, test inputs, policy and cost."""
    g = torch.Generator().manual_seed(seed)
    D, E = n + m, n

    def U(*shape: int, lo: float = -1.0, hi: float = 1.0) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=F64)

    x = U(N, n, lo=-2.0, hi=2.0)
    u = U(N, m)
    # a smooth, mildly contracting non-linear map (every state dim is coupled to another one)
    i = torch.arange(n)
    delta = (0.15 * torch.sin(x[:, (i + 1) % n]) - 0.08 * x
             + 0.05 * torch.cos(x[:, (i + 2) % n]) * x[:, (i + 3) % n].tanh())
    delta = delta + 0.1 * u[:, i % m] * torch.cos(0.5 * x[:, (i + 1) % n])
    Y = delta + 0.01 * torch.randn(N, E, generator=g, dtype=F64)
    X = torch.cat((x, u), 1)

    # non-trivial ARD hyper-parameters: length-scales 0.6 .. 4 (log-uniform), per output and input
    ls = torch.exp(U(E, D, lo=math.log(0.6), hi=math.log(4.0)))
    sf2 = Y.var(0) * (1.0 + U(E, lo=0.0, hi=1.0))
    sn2 = 1e-4 * (2.0 + U(E, lo=0.0, hi=6.0))  # 2e-4 .. 8e-4 (BoTorch's floor is 1e-4)

    # one-step test inputs: means inside the data, full random covariances of several sizes
    n_test = 8
    scales = torch.tensor([1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 2.0])[:n_test]
    mus = torch.cat((U(n_test, n, lo=-1.5, hi=1.5), U(n_test, m, lo=-0.8, hi=0.8)), 1)
    Sigmas = []
    for s in scales:
        A = torch.randn(D, D, generator=g, dtype=F64)
        Sigmas.append(float(s) * (A @ A.T / D + 0.1 * torch.eye(D, dtype=F64)))
    Sigmas_t = torch.stack(Sigmas)

    # trajectory: start, linear policy, saturating cost
    mu0 = U(n, lo=-1.0, hi=1.0)
    S0 = 1e-2 * torch.eye(n, dtype=F64)
    K = 0.3 * torch.randn(m, n, generator=g, dtype=F64)
    k = 0.1 * torch.randn(m, generator=g, dtype=F64)
    width = 2.0  # the trajectory drifts to |x_i| ~ 1.5 .. 1.9: a cost that is not saturated there
    W = torch.eye(n, dtype=F64) / width**2
    target = torch.zeros(n, dtype=F64)
    return {"X": X, "Y": Y, "ls": ls, "sf2": sf2, "sn2": sn2, "mus": mus, "Sigmas": Sigmas_t,
            "scales": scales, "mu0": mu0, "S0": S0, "K": K, "k": k, "W": W, "target": target}


# ---------------------------------------------------------------------------------- our side
def our_gp(X: Tensor, Y: Tensor, ls: Tensor, sf2: Tensor, sn2: Tensor) -> GaussianProcess:
    gp = GaussianProcess()
    gp.set_data(X, Y)
    gp.set_hyperparameters(ls, sf2, sn2)
    return gp


def ours_traj_cost(gp: GaussianProcess, K: Tensor, k: Tensor, mu0: Tensor, S0: Tensor, T: int,
                   W: Tensor, target: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Our code as a user calls it: ``propagate`` + ``expected_saturating_cost`` over steps 1..T."""
    tr = propagate(gp, linear_policy(K, k), mu0, S0, T)
    cost = expected_saturating_cost(tr.means[1:], tr.covs[1:], W, target).sum()
    return tr.means, tr.covs, cost


def ours_matched_traj_cost(gp_m: GaussianProcess, sn2: Tensor, K: Tensor, k: Tensor, mu0: Tensor,
                           S0: Tensor, T: int, W: Tensor, target: Tensor,
                           state_jitter: float = TRL_STATE_JITTER,
                           cost_jitter: float = TRL_COST_JITTER) -> tuple[Tensor, Tensor, Tensor]:
    """Our ``moment_match`` chained as ``propagate`` does, with TorchRL's jitters reproduced:
    ``gp_m`` has noise ``sn^2 + 1e-6`` (TorchRL's beta, W), the predictive covariance adds
    ``sn^2`` only, ``+1e-8 I`` per step, and the cost's ``+1e-5 I``. (With the plain GP and both
    jitters 0 it is :func:`ours_traj_cost`.)"""
    n = mu0.shape[0]
    eye = torch.eye(n, dtype=F64)
    policy = linear_policy(K, k)
    mu, S = mu0, S0
    means, covs = [mu], [S]
    for _ in range(T):
        mu_u, S_u, C = policy(mu, S)
        mj = torch.cat((mu, mu_u))
        Sj = torch.cat((torch.cat((S, C), 1), torch.cat((C.T, S_u), 1)), 0)
        md, Sd, io = moment_match(gp_m, mj, Sj, include_noise=False)
        Sd = Sd + torch.diag(sn2)
        Cxd = io[:n]
        mu = mu + md
        S = S + Sd + Cxd + Cxd.T + state_jitter * eye
        means.append(mu)
        covs.append(S)
    means_t, covs_t = torch.stack(means), torch.stack(covs)
    cost = saturating_cost_with_jitter(means_t[1:], covs_t[1:], W, target, cost_jitter).sum()
    return means_t, covs_t, cost


def saturating_cost_with_jitter(means: Tensor, covs: Tensor, W: Tensor, target: Tensor,
                                eps: float) -> Tensor:
    """TorchRL's cost ``1 - |I + U S U + eps I|^-1/2 exp(-v^T (I + U S U + eps I)^-1 v / 2)``
    (``U = W^1/2``, ``v = U (m - t)``) written with our :func:`expected_saturating_cost`:
    ``I + U S U + eps I = (1 + eps)(I + U S' U)`` with ``S' = S / (1 + eps)``, so it is
    ``1 - (1 + eps)^(-n/2) (1 - c(t + (m - t) / sqrt(1 + eps), S'))`` exactly."""
    n = means.shape[-1]
    a = 1.0 + eps
    c = expected_saturating_cost(target + (means - target) / math.sqrt(a), covs / a, W, target)
    return 1.0 - a ** (-n / 2) * (1.0 - c)


# ------------------------------------------------------------------------------ TorchRL side
def torchrl_model(X: Tensor, Y: Tensor, n: int, m: int, ls: Tensor, sf2: Tensor,
                  sn2: Tensor) -> GPWorldModel:
    """A ``GPWorldModel`` with the given hyper-parameters: the per-output BoTorch GPs that
    ``GPWorldModel.fit`` builds (ScaleKernel(RBFKernel(ARD))), but with ``outcome_transform=None``
    (fit's default ``Standardize`` would put ``s^2`` and ``sn^2`` in standardised units, which
    TorchRL's moment matching then applies to raw targets: see :func:`fit_consistency`), the
    hyper-parameters set instead of optimised, then TorchRL's own extraction and caching."""
    model = GPWorldModel(obs_dim=n, action_dim=m)
    model.X_tilde_train = X
    gps = []
    for a in range(n):
        gp_a = SingleTaskGP(X, Y[:, a:a + 1], covar_module=ScaleKernel(RBFKernel(ard_num_dims=n + m)),
                            outcome_transform=None)
        gp_a = gp_a.to(F64)
        gp_a.covar_module.base_kernel.lengthscale = ls[a][None]
        gp_a.covar_module.outputscale = sf2[a]
        gp_a.likelihood.noise = sn2[a].reshape(1)
        gp_a.mean_module.constant = torch.zeros((), dtype=F64)  # zero prior mean, as ours (and as
        # TorchRL's moment matching assumes: it ignores the GP's mean module)
        gps.append(gp_a)
    model.model_list = ModelListGP(*gps)
    model._extract_and_cache_parameters(Y)
    return model


def torchrl_one_step_internals(model: GPWorldModel, mu: Tensor, Sigma: Tensor, n: int
                               ) -> dict[str, Tensor]:
    """One call of TorchRL's public ``forward`` for the joint input ``N(mu, Sigma)``, expressed in
    its keys (``cross_covariance`` is the policy's ``Sigma_x^-1 Cov[x, u]``), with the locals of
    ``uncertain_forward`` read at its return (``sys.setprofile``; TorchRL's code is not changed):
    ``mu_Delta``, ``Sigma_Delta`` and ``cov_xtilde_Delta = Sigma~^-1 Cov[x~, delta]``."""
    Sx, Sxu, Su = Sigma[:n, :n], Sigma[:n, n:], Sigma[n:, n:]
    td = TensorDict({("observation", "mean"): mu[:n], ("observation", "var"): Sx,
                     ("action", "mean"): mu[n:], ("action", "var"): Su,
                     ("action", "cross_covariance"): torch.linalg.solve(Sx, Sxu)}, batch_size=[])
    code = GPWorldModel.uncertain_forward.__code__
    names = ("mu_Delta", "Sigma_Delta", "cov_xtilde_Delta", "Sigma_tilde", "cov_x_Delta")
    got: dict[str, Tensor] = {}

    def prof(frame: Any, event: str, arg: Any) -> None:
        if event == "return" and frame.f_code is code:
            for name in names:
                got[name] = frame.f_locals[name]

    old = sys.getprofile()
    sys.setprofile(prof)
    try:
        out = model(td)
    finally:
        sys.setprofile(old)
    if not got:
        raise RuntimeError("GPWorldModel.forward did not take the moment-matching branch")
    got = {k: v[0] for k, v in got.items()}  # its batch of one
    got["next_mean"] = out[("next", "observation", "mean")]
    got["next_cov"] = out[("next", "observation", "var")]
    return got


def torchrl_traj_cost(model: GPWorldModel, cost_fn: ExponentialQuadraticCost, K: Tensor, k: Tensor,
                      mu0: Tensor, S0: Tensor, T: int) -> tuple[Tensor, Tensor, Tensor]:
    """``T`` calls of ``GPWorldModel.forward`` (TorchRL has no multi-step propagation), the
    linear policy's moments in its keys (``cross_covariance`` = d mu_u / d mu_x = ``K^T``),
    then ``ExponentialQuadraticCost(reduction='sum')`` over steps 1..T."""
    mu, S = mu0, S0
    means, covs = [mu], [S]
    for _ in range(T):
        td = TensorDict({("observation", "mean"): mu, ("observation", "var"): S,
                         ("action", "mean"): K @ mu + k, ("action", "var"): K @ S @ K.T,
                         ("action", "cross_covariance"): K.T}, batch_size=[])
        td = model(td)
        mu, S = td[("next", "observation", "mean")], td[("next", "observation", "var")]
        means.append(mu)
        covs.append(S)
    means_t, covs_t = torch.stack(means), torch.stack(covs)
    cost = cost_fn(TensorDict({("observation", "mean"): means_t[1:],
                               ("observation", "var"): covs_t[1:]}, batch_size=[T]))["loss_cost"]
    return means_t, covs_t, cost


# -------------------------------------------------------------------------------- reporting
def diff(a: Tensor, b: Tensor) -> dict[str, float]:
    """``max |a - b|``, that over ``max |b|`` (norm-wise relative) and the largest element-wise
    relative difference ``|a - b| / max(|b|, 1e-300)``."""
    a, b = a.detach(), b.detach()
    d = (a - b).abs()
    return {"max_abs": float(d.max()), "rel": float(d.max() / b.abs().max().clamp_min(1e-300)),
            "max_elem_rel": float((d / b.abs().clamp_min(1e-300)).max())}


def worst(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: max(r[k] for r in rows) for k in rows[0]}


def timed(fn: Callable[[], Any], repeats: int) -> dict[str, Any]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "times_s": times}


def fit_consistency(X: Tensor, Y: Tensor, n: int, m: int, seed: int) -> dict[str, Any]:
    """``GPWorldModel.fit`` as shipped (BoTorch's default ``Standardize`` outcome transform), then
    its two predictors at the same deterministic inputs: ``deterministic_forward`` (BoTorch's
    posterior: un-standardised, latent variance without noise) and ``uncertain_forward`` at a
    zero input covariance (the moment-matching path: the extracted hyper-parameters applied to the
    raw targets). Also our GP with the hyper-parameters TorchRL extracted, at the same inputs."""
    torch.manual_seed(seed)
    model = GPWorldModel(obs_dim=n, action_dim=m)
    obs, act = X[:, :n], X[:, n:]
    dataset = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + Y},
                         batch_size=[X.shape[0]])
    t0 = time.perf_counter()
    model.fit(dataset)
    fit_s = time.perf_counter() - t0
    Xt = X[:5]
    det = model.deterministic_forward(TensorDict({("observation", "mean"): Xt[:, :n],
                                                  ("action", "mean"): Xt[:, n:]}, batch_size=[5]))
    det_delta = det[("next", "observation", "mean")] - Xt[:, :n]
    det_var = torch.diagonal(det[("next", "observation", "var")], dim1=-2, dim2=-1)
    zero_n, zero_m = torch.zeros(5, n, n), torch.zeros(5, m, m)
    unc = model.uncertain_forward(TensorDict({
        ("observation", "mean"): Xt[:, :n], ("observation", "var"): zero_n,
        ("action", "mean"): Xt[:, n:], ("action", "var"): zero_m,
        ("action", "cross_covariance"): torch.zeros(5, n, m)}, batch_size=[5]))
    unc_delta = unc[("next", "observation", "mean")] - Xt[:, :n]
    unc_var = torch.diagonal(unc[("next", "observation", "var")], dim1=-2, dim2=-1) - TRL_STATE_JITTER
    ell, alpha_sq, sn2 = model._gather_gp_hyperparams()
    ours = our_gp(X, Y, ell, alpha_sq[:, 0], sn2 + TRL_NOISE_JITTER)
    o_mean, o_var = ours.predict(Xt, include_noise=False)
    o_var = o_var + sn2
    with torch.no_grad():  # BoTorch's predictive variance of an observed target (latent + noise), raw units
        post_var = torch.stack([g.posterior(Xt, observation_noise=True).variance[:, 0]
                                for g in model.model_list.models], 1)
    ystd = Y.std(0)
    return {
        "fit_s": fit_s,
        "target_std": ystd.tolist(),
        "extracted_signal_var": alpha_sq[:, 0].tolist(),
        "extracted_noise_var": sn2.tolist(),
        "outcome_transform": type(model.model_list.models[0].outcome_transform).__name__
        if hasattr(model.model_list.models[0], "outcome_transform") else None,
        "deterministic_vs_uncertain_mean": diff(unc_delta, det_delta),
        "deterministic_vs_uncertain_var": diff(unc_var, det_var),
        "botorch_predictive_var_with_noise_vs_uncertain": diff(unc_var, post_var),
        "uncertain_over_botorch_predictive_var_median": (unc_var / post_var).median(0).values.tolist(),
        "one_over_target_var": (1.0 / ystd**2).tolist(),
        "deterministic_var_example": det_var[0].tolist(),
        "botorch_predictive_var_example": post_var[0].tolist(),
        "uncertain_var_example": unc_var[0].tolist(),
        "ours_same_extracted_hyper_vs_uncertain_mean": diff(o_mean, unc_delta),
        "ours_same_extracted_hyper_vs_uncertain_var": diff(o_var, unc_var),
    }


def git_rev() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent.parent, check=True).stdout.strip()
    except Exception:
        return None


def git_dirty_modules() -> list[str] | None:
    """Which of our three modules differ from ``HEAD`` in the work tree (None: no git)."""
    files = [f"mbrl_agents/models/{name}" for name in MODULE_SHA256]
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--", *files], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent.parent, check=True).stdout
    except Exception:
        return None
    return [line[3:] for line in out.splitlines()]


# -------------------------------------------------------------------------------------- main
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="results/pilco/torchrl/torchrl.json")
    p.add_argument("--N", type=int, default=300)
    p.add_argument("--state-dim", type=int, default=4, help="n (= E, the GP's outputs)")
    p.add_argument("--action-dim", type=int, default=2, help="m (D = n + m)")
    p.add_argument("--T", type=int, default=40)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-fit-check", action="store_true")
    args = p.parse_args()
    n, m, N, T = args.state_dim, args.action_dim, args.N, args.T
    D, E = n + m, n
    P = make_problem(N, n, m, args.seed)
    X, Y, ls, sf2, sn2 = P["X"], P["Y"], P["ls"], P["sf2"], P["sn2"]
    res: dict[str, Any] = {
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
                     "botorch": botorch.__version__, "gpytorch": gpytorch.__version__,
                     "mbrl_agents_git": git_rev(), "mbrl_agents_modules_changed_vs_git": git_dirty_modules(),
                     "mbrl_agents_module_sha256": MODULE_SHA256},
        "threads": {"torch_num_threads": torch.get_num_threads(),
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"), "cpu_count": os.cpu_count(),
                    "cpu": platform.processor() or platform.machine()},
        "sizes": {"N": N, "D": D, "E": E, "n_state": n, "m_action": m, "T": T, "repeats": args.repeats,
                  "seed": args.seed},
        "dtype": "float64",
        "hyperparameters": {"lengthscales": ls.tolist(), "signal_var": sf2.tolist(),
                            "noise_var": sn2.tolist()},
        "torchrl_jitters": {"noise_in_K": TRL_NOISE_JITTER, "state_cov_per_step": TRL_STATE_JITTER,
                            "saturating_cost_A": TRL_COST_JITTER},
    }

    gp = our_gp(X, Y, ls, sf2, sn2)
    gp_m = our_gp(X, Y, ls, sf2, sn2 + TRL_NOISE_JITTER)  # TorchRL's effective noise in beta and W
    model = torchrl_model(X, Y, n, m, ls, sf2, sn2)

    # --- hyper-parameters as TorchRL holds them, and its cached posterior vs ours
    ell, alpha_sq, sig = model._gather_gp_hyperparams()
    inv_K, beta = model.compute_factorizations()
    post_m = gp_m.posterior()
    Xq = P["mus"]
    gmean, gvar = [], []
    with torch.no_grad():
        for gp_a in model.model_list.models:
            pa = gp_a.posterior(Xq, observation_noise=True)
            gmean.append(pa.mean[:, 0])
            gvar.append(pa.variance[:, 0])
    o_mean, o_var = gp.predict(Xq, include_noise=True)
    res["gp"] = {
        "hyper_roundtrip_lengthscales": diff(ell, ls),
        "hyper_roundtrip_signal_var": diff(alpha_sq[:, 0], sf2),
        "hyper_roundtrip_noise_var": diff(sig, sn2),
        "beta_vs_ours_matched": diff(post_m.beta, beta),
        "inv_K_vs_ours_matched": diff(post_m.inv_kernel, inv_K),
        "beta_vs_ours_as_is": diff(gp.posterior().beta, beta),
        "gpytorch_posterior_mean_vs_ours": diff(o_mean, torch.stack(gmean, 1)),
        "gpytorch_posterior_var_vs_ours": diff(o_var, torch.stack(gvar, 1)),
    }

    # --- one step
    rows: dict[str, list[dict[str, float]]] = {}
    per_input = []
    for i in range(Xq.shape[0]):
        mu, Sigma = P["mus"][i], P["Sigmas"][i]
        t = torchrl_one_step_internals(model, mu, Sigma, n)
        St = t["Sigma_tilde"]  # the joint covariance TorchRL rebuilt from its keys: use it on our side too
        t_io = St @ t["cov_xtilde_Delta"]  # Cov[x~, delta]
        entry = {"input_cov_scale": float(P["scales"][i]), "joint_cov_rebuild": diff(St, Sigma)["max_abs"]}
        for label, g_, noise in (("as_is", gp, True), ("matched", gp_m, False)):
            om, oc, oio = moment_match(g_, mu, St, include_noise=noise)
            if not noise:
                oc = oc + torch.diag(sn2)
            # next state as TorchRL's forward returns it (mu + mu_d, Sigma + Sigma_d + C + C^T + 1e-8 I)
            Cxd = oio[:n]
            on_mean = mu[:n] + om
            on_cov = St[:n, :n] + oc + Cxd + Cxd.T + TRL_STATE_JITTER * torch.eye(n)
            d = {"mean": diff(om, t["mu_Delta"]), "cov": diff(oc, t["Sigma_Delta"]),
                 "io_cov": diff(oio, t_io),
                 "io_cov_V_convention": diff(torch.linalg.solve(St, oio), t["cov_xtilde_Delta"]),
                 "next_state_mean": diff(on_mean, t["next_mean"]),
                 "next_state_cov": diff(on_cov, t["next_cov"])}
            entry[label] = d
            for key, v in d.items():
                rows.setdefault(f"{label}/{key}", []).append(v)
        per_input.append(entry)
    res["one_step"] = {
        "noise_convention": ("predictive covariance of delta = Cov over x~ of the GP prediction of an "
                             "observed target, i.e. with sn^2 on its diagonal (TorchRL always adds it; "
                             "ours: include_noise=True). as_is: our GP with sn^2; TorchRL's beta and "
                             "(K+sn^2 I)^-1 use sn^2 + 1e-6. matched: our GP with sn^2 + 1e-6, "
                             "include_noise=False, then + sn^2 on the diagonal."),
        "io_cov_convention": ("ours returns Cov[x~, delta] (D, E); TorchRL keeps Sigma~^-1 Cov[x~, delta] "
                              "(cov_xtilde_Delta, internal) and returns only the next state "
                              "(uses Sigma~[:n] @ it = Cov[x, delta]); io_cov compares Sigma~ @ TorchRL's "
                              "with ours, io_cov_V_convention Sigma~^-1 @ ours with TorchRL's."),
        "worst": {k: worst(v) for k, v in rows.items()},
        "per_input": per_input,
    }

    # --- trajectory, cost, gradient
    K, k, mu0, S0, W, target = P["K"], P["k"], P["mu0"], P["S0"], P["W"], P["target"]
    cost_fn = ExponentialQuadraticCost(target=target, weights=W, reduction="sum")

    def with_grad(f: Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        Kg, kg = K.clone().requires_grad_(True), k.clone().requires_grad_(True)
        means, covs, cost = f(Kg, kg)
        cost.backward()
        return means.detach(), covs.detach(), cost.detach(), Kg.grad, kg.grad

    f_ours = lambda K_, k_: ours_traj_cost(gp, K_, k_, mu0, S0, T, W, target)  # noqa: E731
    f_ours_m = lambda K_, k_: ours_matched_traj_cost(gp_m, sn2, K_, k_, mu0, S0, T, W, target)  # noqa: E731
    f_trl = lambda K_, k_: torchrl_traj_cost(model, cost_fn, K_, k_, mu0, S0, T)  # noqa: E731
    o = with_grad(f_ours)
    om_ = with_grad(f_ours_m)
    r = with_grad(f_trl)

    # finite-difference check of our gradient (central, one entry of K and of k)
    h = 1e-6
    fd = {}
    with torch.no_grad():
        for name, idx in (("K[0,0]", (0, 0)), ("k[0]", (0,))):
            Kp, kp, Km, km = K.clone(), k.clone(), K.clone(), k.clone()
            (Kp if name[0] == "K" else kp)[idx] += h
            (Km if name[0] == "K" else km)[idx] -= h
            fdv = (float(f_ours(Kp, kp)[2]) - float(f_ours(Km, km)[2])) / (2 * h)
            an = float((o[3] if name[0] == "K" else o[4])[idx])
            fd[name] = {"finite_difference": fdv, "ours_analytic": an,
                        "torchrl_autograd": float((r[3] if name[0] == "K" else r[4])[idx])}

    def traj_cmp(a: tuple[Tensor, ...], b: tuple[Tensor, ...]) -> dict[str, Any]:
        return {"means": diff(a[0], b[0]), "covs": diff(a[1], b[1]), "final_mean": diff(a[0][-1], b[0][-1]),
                "final_cov": diff(a[1][-1], b[1][-1]), "cost": diff(a[2], b[2]),
                "grad_K": diff(a[3], b[3]), "grad_k": diff(a[4], b[4])}

    # which of TorchRL's jitters makes which part of the as_is difference: each one alone added to
    # our code, against our code as is (our fully matched code equals TorchRL's to ~1e-13)
    attribution = {}
    for label, g_, sj, cj in (("noise_1e-6_in_K_only", gp_m, 0.0, 0.0),
                              ("state_1e-8_per_step_only", gp, TRL_STATE_JITTER, 0.0),
                              ("cost_1e-5_only", gp, 0.0, TRL_COST_JITTER),
                              ("all_three", gp_m, TRL_STATE_JITTER, TRL_COST_JITTER)):
        a = with_grad(lambda K_, k_: ours_matched_traj_cost(g_, sn2, K_, k_, mu0, S0, T, W, target, sj, cj))  # noqa: B023
        attribution[label] = {key: v["max_abs"] for key, v in traj_cmp(a, o).items()}

    res["trajectory"] = {
        "policy": "u = K x + k (linear; moments exact), K (m, n), k (m,)",
        "cost": "sum over steps 1..T of the expected saturating cost, W = I / 2^2, target 0",
        "cost_ours": float(o[2]), "cost_ours_matched": float(om_[2]), "cost_torchrl": float(r[2]),
        "final_state_var_trace_ours": float(torch.diagonal(o[1][-1]).sum()),
        "as_is": traj_cmp(o, r),
        "matched": traj_cmp(om_, r),
        "grad_K_ours": o[3].tolist(), "grad_K_torchrl": r[3].tolist(),
        "grad_k_ours": o[4].tolist(), "grad_k_torchrl": r[4].tolist(),
        "finite_difference_check": fd,
        "jitter_attribution_max_abs_vs_ours_as_is": attribution,
    }

    # --- timings (one thread): one trajectory + its cost, forward; forward + backward
    def fwd(f: Callable[..., Any]) -> Callable[[], Any]:
        def run() -> None:
            with torch.no_grad():
                f(K, k)
        return run

    def fwd_bwd(f: Callable[..., Any]) -> Callable[[], Any]:
        def run() -> None:
            Kg, kg = K.clone().requires_grad_(True), k.clone().requires_grad_(True)
            f(Kg, kg)[2].backward()
        return run

    timings = {}
    for name, f in (("ours", f_ours), ("torchrl", f_trl)):
        fwd(f)()  # warm-up
        timings[name] = {"forward": timed(fwd(f), args.repeats),
                         "forward_backward": timed(fwd_bwd(f), args.repeats)}
        print(f"timed {name}: fwd {timings[name]['forward']['median_s']:.4g} s, "
              f"fwd+bwd {timings[name]['forward_backward']['median_s']:.4g} s", flush=True)
    for kind in ("forward", "forward_backward"):
        timings[f"speedup_{kind}"] = timings["torchrl"][kind]["median_s"] / timings["ours"][kind]["median_s"]
    res["timings"] = timings

    if not args.skip_fit_check:
        res["torchrl_fit_consistency"] = fit_consistency(X, Y, n, m, args.seed)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")

    # --- table
    print(f"\nN={N} D={D} E={E} T={T}  torch {torch.__version__}, torchrl {torchrl.__version__}, "
          f"botorch {botorch.__version__}, gpytorch {gpytorch.__version__}, "
          f"threads {torch.get_num_threads()}")
    print(f"{'quantity':34s} {'as_is max_abs':>14s} {'as_is rel':>10s} {'matched max_abs':>16s} "
          f"{'matched rel':>12s}")
    for key in ("mean", "cov", "io_cov", "next_state_mean", "next_state_cov"):
        a, b = res["one_step"]["worst"][f"as_is/{key}"], res["one_step"]["worst"][f"matched/{key}"]
        print(f"{'one step ' + key:34s} {a['max_abs']:14.3e} {a['rel']:10.2e} {b['max_abs']:16.3e} "
              f"{b['rel']:12.2e}")
    for key in ("means", "covs", "cost", "grad_K", "grad_k"):
        a, b = res["trajectory"]["as_is"][key], res["trajectory"]["matched"][key]
        print(f"{'T-step ' + key:34s} {a['max_abs']:14.3e} {a['rel']:10.2e} {b['max_abs']:16.3e} "
              f"{b['rel']:12.2e}")
    tr_ = res["trajectory"]
    print(f"cost: ours {tr_['cost_ours']:.12g}, torchrl {tr_['cost_torchrl']:.12g}")
    print("as_is difference explained by TorchRL's jitters "
          "(each alone in our code, max_abs vs our code as is):")
    for label, v in res["trajectory"]["jitter_attribution_max_abs_vs_ours_as_is"].items():
        print(f"  {label:26s} means {v['means']:.2e}  covs {v['covs']:.2e}  cost {v['cost']:.2e}  "
              f"grad_K {v['grad_K']:.2e}")
    for name in ("ours", "torchrl"):
        t_ = timings[name]
        print(f"time {name:8s} forward {t_['forward']['median_s'] * 1e3:10.2f} ms   "
              f"forward+backward {t_['forward_backward']['median_s'] * 1e3:10.2f} ms")
    print(f"speed-up (torchrl / ours): forward {timings['speedup_forward']:.1f}x, "
          f"forward+backward {timings['speedup_forward_backward']:.1f}x")
    if "torchrl_fit_consistency" in res:
        fc = res["torchrl_fit_consistency"]
        print(f"TorchRL fit(): deterministic vs moment-matching path at Sigma=0: mean rel "
              f"{fc['deterministic_vs_uncertain_mean']['rel']:.2e}, "
              f"var rel {fc['deterministic_vs_uncertain_var']['rel']:.2e}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
