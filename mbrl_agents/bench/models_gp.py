"""Section ``models_gp``: GP fit, moment matching, a propagated trajectory's gradient, fit time vs N."""

from __future__ import annotations

import math
import os
import statistics
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mbrl_agents.bench.harness import Opts, Row, median_time, timed, version

if TYPE_CHECKING:
    from torch import Tensor

REPORT_FIELDS = ("part", "kind", "N", "M", "iterations", "evaluations", "fit_s", "cold_fit_s",
                 "projected_fit_s", "ms", "seconds", "ms_per_iteration", "log_ml_per_point", "predict_ms",
                 "max_abs_mean_diff", "max_abs_mean_diff_same_hypers", "fit_vs_ours", "load_1min",
                 "target_s", "target_ms", "meets_target", "status")
"""Columns of the section's Markdown table."""


def _gp_data(N: int, D: int, E: int, seed: int) -> tuple[Tensor, Tensor]:
    """Seeded smooth regression data: ``X ~ U[-2, 2]^D``, ``Y = 0.1 sin(X A) + noise (std 0.01)``."""
    import torch

    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, D, generator=g, dtype=torch.float64) * 4 - 2
    A = torch.randn(D, E, generator=g, dtype=torch.float64) / math.sqrt(D)
    Y = 0.1 * torch.sin(X @ A) + 0.01 * torch.randn(N, E, generator=g, dtype=torch.float64)
    return X, Y


GP_EXACT_LIMIT_S = 10.0
"""Exact fit-vs-N: N=5000 is timed only if one iteration at N=2000 takes less than this."""


def _gp_iteration_s(X: Tensor, Y: Tensor, config: Any, repeats: int) -> float:
    """Median wall time (s) of one optimiser iteration's work at the initial hyper-parameters: the
    log marginal likelihood (VFE bound when sparse) and its gradient, as in ``GaussianProcess.fit``."""
    from mbrl_agents.models import GaussianProcess

    gp = GaussianProcess(config)
    gp.set_data(X, Y)
    params = [p.detach().clone().requires_grad_(True) for p in gp.parameters()]
    gp.log_lengthscales, gp.log_signal_var, gp.log_noise_var = params
    N = X.shape[0]

    def step() -> None:
        for p in params:
            p.grad = None
        (-gp.log_marginal_likelihood() / N).backward()

    return median_time(step, repeats, warmup=False)


def _gpytorch_side_by_side(opts: Opts, X: Tensor, Y: Tensor, ours: Any, Xt: Tensor, iterations: int,
                           ours_fit_s: float, ours_predict_ms: float) -> Row:
    """GPyTorch on the same data with the same model and optimiser budget as our fit row.

    Model: a batch of ``E`` independent exact GPs (``batch_shape=[E]``), zero mean,
    ``ScaleKernel(RBFKernel(ard_num_dims=D))``, ``GaussianLikelihood`` with the noise floor of
    ours (``GreaterThan(1e-6)``; GPyTorch's default is ``1e-4``), float64, started from our initial
    hyper-parameters (data scale), fitted with ``torch.optim.LBFGS(lr=1, max_iter=iterations,
    line_search_fn="strong_wolfe")`` on the summed ``ExactMarginalLogLikelihood`` (per point, as
    ours). Reported: fit time (median over up to 3 fits, after an untimed warm-up fit), the final
    log marginal likelihood per point evaluated by our exact formula at GPyTorch's hyper-parameters
    (GPyTorch's own value alongside), predict time (mean and variance at ``Xt``, eval mode,
    median), and the max |mean difference| to ours, as fitted and at identical hyper-parameters.
    """
    import torch

    from mbrl_agents.models import GaussianProcess

    try:
        import gpytorch
    except ImportError:
        return {"part": "fit", "kind": "gpytorch", "status": "not installed: pip install gpytorch"}

    N, D = X.shape
    E = Y.shape[1]
    batch = torch.Size([E])
    init = GaussianProcess(ours.config)
    init.set_data(X, Y)  # our initial hyper-parameters

    class BatchGP(gpytorch.models.ExactGP):  # type: ignore[misc]
        def __init__(self, x: Tensor, y: Tensor, likelihood: Any) -> None:
            super().__init__(x, y, likelihood)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[-1], batch_shape=batch), batch_shape=batch)

        def forward(self, x: Tensor) -> Any:
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def fit(x: Tensor, y: Tensor, iters: int) -> tuple[Any, Any, int]:
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=batch, noise_constraint=gpytorch.constraints.GreaterThan(ours.config.noise_floor),
        ).double()
        model = BatchGP(x, y.T.contiguous(), likelihood).double()
        start = GaussianProcess(ours.config)
        start.set_data(x, y)
        model.covar_module.base_kernel.lengthscale = start.lengthscales.detach()[:, None, :]
        model.covar_module.outputscale = start.signal_var.detach()
        likelihood.noise = start.noise_var.detach()[:, None]
        model.train()
        likelihood.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")
        evals = [0]

        def closure() -> Tensor:
            evals[0] += 1
            opt.zero_grad()
            loss = -mll(model(x), y.T).sum()
            loss.backward()
            return loss

        opt.step(closure)  # type: ignore[arg-type]
        return model, likelihood, evals[0]

    fit(X[:20], Y[:20], 2)  # warm-up: GPyTorch's one-time lazy set-up, not timed
    fits = [timed(fit, X, Y, iterations) for _ in range(max(1, min(opts.repeats, 3)))]
    fit_s = statistics.median(t for _, t in fits)
    model, likelihood, evals = fits[-1][0]
    with torch.no_grad():
        ls = model.covar_module.base_kernel.lengthscale[:, 0, :]
        same = GaussianProcess(ours.config)
        same.set_data(X, Y)
        same.set_hyperparameters(ls, model.covar_module.outputscale, likelihood.noise[:, 0])
        lml = float(same.log_marginal_likelihood()) / N
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        own_lml = float(mll(model(X), Y.T).sum())
        model.eval()
        likelihood.eval()

        def predict() -> tuple[Tensor, Tensor]:
            out = likelihood(model(Xt))
            return out.mean.T, out.variance.T

        predict_s = median_time(predict, max(opts.repeats, 5))
        mean, _ = predict()
        diff_fitted = float((mean - ours.predict(Xt)[0]).abs().max())
        diff_same = float((mean - same.predict(Xt)[0]).abs().max())
    return {"part": "fit", "kind": "gpytorch", "N": N, "D": D, "E": E, "optimizer": "lbfgs",
            "iterations": iterations, "evaluations": evals, "fit_s": fit_s, "log_ml_per_point": lml,
            "gpytorch_mll_per_point": own_lml, "predict_points": Xt.shape[0], "predict_ms": 1e3 * predict_s,
            "max_abs_mean_diff": diff_fitted, "max_abs_mean_diff_same_hypers": diff_same,
            "fit_vs_ours": fit_s / ours_fit_s, "predict_vs_ours": 1e3 * predict_s / ours_predict_ms,
            "version": version("gpytorch"), "status": "ok"}


def bench_models_gp(opts: Opts) -> list[Row]:
    """The GP: fit, moment matching, a propagated trajectory with its gradient, fit time vs N.

    Data: ``_gp_data`` with 5 inputs (4 "state" + 1 "action") and 4 outputs (deltas). Fit: N=300,
    L-BFGS (default 100 iterations), target <= 2 s: the median over repeated fits, after one
    untimed warm-up fit that pays the process's one-time costs (``torch.optim`` imports
    ``torch._dynamo`` on first use, ~1.7 s); the first, cold, fit is recorded as ``cold_fit_s``.
    GPyTorch side by side (same data, model and optimiser budget; see ``_gpytorch_side_by_side``),
    if installed. One moment-matching step on ``N(mu, Sigma)`` (D=5), target <= 2 ms.
    Trajectory: 40 steps of ``x_{t+1} = x_t + delta`` with ``delta`` moment matched from the joint
    Gaussian of ``(x, u = K x)``, fixed linear ``K (1, 4)``
    (:func:`mbrl_agents.models.trajectory.propagate` with
    :func:`~mbrl_agents.models.trajectory.linear_policy`); the cost is the sum over ``t = 1 .. 40``
    of ``E|x_t|^2`` (:func:`~mbrl_agents.models.trajectory.expected_quadratic_cost`); timed
    forward plus ``backward`` w.r.t. ``K``, target <= 0.2 s. Fit vs N: Adam, 50 iterations,
    exact (N = 100, 300, 1000 fitted; 2000 and 5000 timed per iteration, their 50-iteration fit
    time projected; 5000 only if an iteration at 2000 takes < ``GP_EXACT_LIMIT_S``) and sparse VFE
    (N = 100 ... 5000, M = 200, fitted); plot ``gp_fit_vs_n.png``. The three target rows record
    the 1-minute load average when they were measured (``load_1min``): on a shared machine the
    timings move with it.
    """
    import torch

    from mbrl_agents.models import GaussianProcess, GPConfig, moment_match
    from mbrl_agents.models.trajectory import expected_quadratic_cost, linear_policy, propagate

    rows: list[Row] = []
    D, E, n_state = 5, 4, 4
    X, Y = _gp_data(opts.size(300, 100), D, E, seed=0)
    Xt, _ = _gp_data(opts.size(1000, 200), D, E, seed=7)
    config = GPConfig(iterations=opts.size(100, 20))
    gp = GaussianProcess(config)
    fit_info, cold_s = timed(gp.fit, X, Y)
    fits = [timed(GaussianProcess(config).fit, X, Y) for _ in range(opts.repeats)]
    fit_s = statistics.median(t for _, t in fits)
    with torch.no_grad():
        predict_s = median_time(lambda: gp.predict(Xt), max(opts.repeats, 5))
    rows.append({"part": "fit", "kind": "ours", "N": X.shape[0], "D": D, "E": E, "optimizer": "lbfgs",
                 "iterations": config.iterations, "evaluations": int(fit_info["evaluations"]), "fit_s": fit_s,
                 "cold_fit_s": cold_s, "log_ml_after": fit_info["log_ml_after"],
                 "log_ml_per_point": fit_info["log_ml_after"] / X.shape[0], "predict_points": Xt.shape[0],
                 "predict_ms": 1e3 * predict_s, "load_1min": os.getloadavg()[0], "target_s": 2.0,
                 "meets_target": fit_s <= 2.0})
    rows.append(_gpytorch_side_by_side(opts, X, Y, gp, Xt, config.iterations, fit_s, 1e3 * predict_s))

    g = torch.Generator().manual_seed(1)
    mu = 0.5 * torch.randn(D, generator=g, dtype=torch.float64)
    Lm = 0.1 * torch.randn(D, D, generator=g, dtype=torch.float64)
    Sigma = Lm @ Lm.T + 1e-3 * torch.eye(D, dtype=torch.float64)
    gp.posterior()  # cached before timing
    with torch.no_grad():
        mm_s = median_time(lambda: moment_match(gp, mu, Sigma), max(opts.repeats, 5) * 4)
    rows.append({"part": "moment_match", "N": X.shape[0], "D": D, "E": E, "ms": 1e3 * mm_s,
                 "load_1min": os.getloadavg()[0], "target_ms": 2.0, "meets_target": 1e3 * mm_s <= 2.0})

    steps = 40
    K0 = 0.1 * torch.randn(1, n_state, generator=g, dtype=torch.float64)
    x0 = 0.5 * torch.randn(n_state, generator=g, dtype=torch.float64)
    S0 = 1e-2 * torch.eye(n_state, dtype=torch.float64)

    def trajectory() -> tuple[float, float]:
        K = K0.clone().requires_grad_(True)
        traj = propagate(gp, linear_policy(K), x0, S0, steps)
        cost = expected_quadratic_cost(traj.means[1:], traj.covs[1:]).sum()
        cost.backward()
        assert K.grad is not None
        return float(cost.detach()), float(K.grad.norm())

    cost, grad_norm = trajectory()
    traj_s = median_time(trajectory, max(opts.repeats, 5), warmup=False)
    rows.append({"part": "trajectory_grad", "N": X.shape[0], "steps": steps, "seconds": traj_s,
                 "cost": cost, "grad_norm": grad_norm, "load_1min": os.getloadavg()[0], "target_s": 0.2,
                 "meets_target": traj_s <= 0.2})

    rows.extend(_gp_fit_vs_n(opts, D, E))
    return rows


def _gp_fit_vs_n(opts: Opts, D: int, E: int) -> list[Row]:
    """Fit time vs N, exact and sparse (Adam, fixed iteration count), with the plot; see
    :func:`bench_models_gp`."""
    from mbrl_agents.models import GaussianProcess, GPConfig

    iters = opts.size(50, 5)
    M = opts.size(200, 50)
    fitted = {"exact": opts.size([100, 300, 1000], [100, 300]),
              "sparse": opts.size([100, 300, 1000, 3000, 5000], [100, 300, 1000])}
    timed_only = opts.size([2000, 5000], [600, 1200])  # exact, per iteration; the last one gated
    rows: list[Row] = []
    curves: dict[str, dict[str, tuple[list[int], list[float]]]] = {}
    for kind, ns in fitted.items():
        xs, ys = [], []
        for n in ns:
            Xn, Yn = _gp_data(n, D, E, seed=n)
            cfg = GPConfig(optimizer="adam", iterations=iters, inducing_points=M,
                           max_points=10**9 if kind == "exact" else 1)
            info, t = timed(GaussianProcess(cfg).fit, Xn, Yn)
            assert bool(info["sparse"]) == (kind == "sparse")
            xs.append(n)
            ys.append(t)
            rows.append({"part": "fit_vs_n", "kind": kind, "N": n, "M": M if kind == "sparse" else None,
                         "iterations": iters, "fit_s": t, "ms_per_iteration": 1e3 * t / iters,
                         "log_ml_per_point": info["log_ml_after"] / n, "status": "fitted"})
        curves[kind] = {"fitted": (xs, ys)}
    xs, ys = [], []
    cfg = GPConfig(optimizer="adam", iterations=iters, max_points=10**9)
    for i, n in enumerate(timed_only):
        last = rows[-1]  # the previous timed-only row when xs is not empty
        if xs and i == len(timed_only) - 1 and last["ms_per_iteration"] >= 1e3 * GP_EXACT_LIMIT_S:
            rows.append({"part": "fit_vs_n", "kind": "exact", "N": n, "iterations": iters,
                         "status": f"skipped: one iteration at N={last['N']} took "
                                   f"{last['ms_per_iteration'] / 1e3:.1f} s >= {GP_EXACT_LIMIT_S:g} s"})
            continue
        Xn, Yn = _gp_data(n, D, E, seed=n)
        per_iter = _gp_iteration_s(Xn, Yn, cfg, 1 if n >= 5000 else 2)
        xs.append(n)
        ys.append(per_iter * iters)
        rows.append({"part": "fit_vs_n", "kind": "exact", "N": n, "iterations": iters,
                     "ms_per_iteration": 1e3 * per_iter, "projected_fit_s": per_iter * iters,
                     "status": "timed per iteration (log ML + gradient); fit time projected"})
    curves["exact"]["projected"] = (xs, ys)
    _plot_fit_vs_n(opts.out / "gp_fit_vs_n.png", curves, iters, M)
    return rows


def _plot_fit_vs_n(path: Path, curves: dict[str, dict[str, tuple[list[int], list[float]]]], iters: int,
                   M: int) -> None:
    """Fit time vs N per kind: measured fits (filled, solid) and fit times projected from a
    measured iteration (open markers, dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for kind, parts in curves.items():
        label = kind if kind == "exact" else f"sparse VFE (M={M})"
        xs, ys = parts.get("fitted", ([], []))
        (line,) = ax.plot(xs, ys, "o-", label=f"{label}, fitted")
        px, py = parts.get("projected", ([], []))
        if px:
            ax.plot(xs[-1:] + px, ys[-1:] + py, "o--", mfc="none", color=line.get_color(),
                    label=f"{label}, {iters} x measured iteration")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training points N")
    ax.set_ylabel("fit time (s)")
    ax.set_title(f"GP fit (D=5, E=4), Adam {iters} iterations, 1 thread", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

