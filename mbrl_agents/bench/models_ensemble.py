"""Section ``models_ensemble``: the probabilistic ensemble's batched fit, prediction and accuracy."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

from mbrl_agents.bench.harness import Opts, Row, median_time, mlp_flops, peak_gflops, timed
from mbrl_agents.bench.problems import U_MAX, pendulum_transitions

TARGET_SPEEDUP = 3.0
"""Target speed-up of one batched fit of E members over E sequential single-member fits."""

REPORT_FIELDS = ("part", "config", "members", "hidden", "transitions", "batch_size", "epochs",
                 "fit_s", "sequential_s", "speedup", "gflops_per_s", "ceiling_speedup", "meets_target",
                 "member_predictions_per_s",
                 "holdout_rmse_frac_angle", "holdout_rmse_frac_velocity", "holdout_z_var_angle",
                 "holdout_z_var_velocity", "rollout_rmse_angle", "rollout_rmse_velocity")
"""Columns of the section's Markdown table."""


def _step_floor_ms(members: int, widths: Sequence[int], batch: int, repeats: int) -> tuple[float, float]:
    """Median ms of one training step's matrix products and of its (fused) Adam update.

    The products are the ones of :meth:`GaussianEnsemble.fit` for ``members`` stacked MLPs of
    these layer widths on ``batch`` rows each: per layer the forward ``baddbmm``, and the backward
    products for the input (not for the first layer) and the weight gradients. Adam: one
    ``step`` over parameters of the ensemble's shapes, with weight decay on the weights as in the
    fit. Neither depends on the data.

    Args:
        members: E.
        widths: layer widths, input ... output (the output is mean and log-variance: ``2 n``).
        batch: rows per member and step.
        repeats: timed repeats.

    Returns:
        ``(products_ms, adam_ms)``.
    """
    import torch

    g = torch.Generator().manual_seed(0)
    layers = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=False)):
        h, w = torch.randn(members, batch, a, generator=g), torch.randn(members, a, b, generator=g)
        bias, grad = torch.randn(members, 1, b, generator=g), torch.randn(members, batch, b, generator=g)
        layers.append((i, h, w, bias, grad))

    def products() -> None:
        for i, h, w, b, grad in layers:
            torch.baddbmm(b, h, w)
            torch.bmm(h.transpose(1, 2), grad)  # dW
            if i > 0:
                torch.bmm(grad, w.transpose(1, 2))  # dh

    weights = [torch.nn.Parameter(w.clone()) for _, _, w, _, _ in layers]
    others = [torch.nn.Parameter(b.clone()) for _, _, _, b, _ in layers]
    others += [torch.nn.Parameter(torch.zeros(members, 1, widths[-1] // 2)) for _ in range(2)]
    for prm in weights + others:
        prm.grad = torch.randn_like(prm)
    groups = [{"params": weights, "weight_decay": 1e-5}, {"params": others, "weight_decay": 0.0}]
    opt = torch.optim.Adam(groups, lr=1e-3, fused=True)

    def per_call(fn: Callable[[], Any], calls: int = 20) -> float:
        def block() -> None:
            for _ in range(calls):
                fn()
        return 1e3 * median_time(block, repeats) / calls

    return per_call(products), per_call(opt.step)


def bench_models_ensemble(opts: Opts) -> list[Row]:
    """The probabilistic ensemble: batched fit and prediction, accuracy on the pendulum.

    Rows, in order: ``fit`` and ``fit_step`` at batch size 256, ``fit`` and ``fit_step`` at batch
    size 32, ``predict_members``, ``accuracy``.

    Fit: E=5 members of 4 x 200 SiLU on 10,000 pendulum transitions, 50 epochs (patience 10**6,
    so every epoch runs), in one batched ``fit``, vs the same 5 networks (seeds 0..4) fitted one
    after another as single-member ensembles (equal work: the same networks, data and epochs);
    target speedup >= 3. Both at batch size 256 (our default) and 32 (PETS', 10 epochs); each row
    states the matmul GFLOP/s reached and the ceiling: the speed-up a batched fit running at the
    measured single-core matmul peak would have. A ``fit_step`` row per batch size bounds the
    speed-up from measurements (``_step_floor_ms``): one batched step costs at least its matrix
    products, its Adam update and the fixed per-step cost that a single member's step pays too
    (its time minus its own products and update), so the speed-up is at most ``E t_single /
    (products + adam + fixed)``. Predict: member-predictions per second of ``predict_members`` on
    a ``(500, 20)`` batch (E x 10,000 per call). Accuracy (the tests' small config: E=3, 64 x 64,
    2,000 transitions, 60 epochs): held-out one-step RMSE over each dim's std and z-score variance
    (from the fit metrics), and the 30-step open-loop error of the mean prediction from 50 fresh
    random start states under random torques, against the true dynamics (angle differences
    wrapped): per start, the RMSE over the 30 steps; then the mean over starts.
    """
    import torch

    from envs.pendulum_swingup import dynamics, wrap_angle
    from mbrl_agents.models import EnsembleConfig, GaussianEnsemble

    rows: list[Row] = []
    E, hidden = 5, opts.size((200, 200, 200, 200), (32, 32))
    N, epochs = opts.size(10_000, 1_000), opts.size(50, 2)
    data = pendulum_transitions(N, seed=0)
    peak = peak_gflops(opts.quick)
    model: Any = None
    # our default batch size, then PETS' (and the agents'), with a fifth of the epochs: its steps
    # are 8x as many and the time per epoch (so the speed-up) does not depend on the epoch count
    for batch_size, n_epochs in ((256, epochs), (32, max(1, epochs // 5))):
        cfg = EnsembleConfig(members=E, hidden=hidden, epochs=n_epochs, patience=10**6, angle_dims=(0,),
                             device="cpu", batch_size=batch_size)
        for warm in (cfg, dataclasses.replace(cfg, members=1)):  # untimed: first-call costs
            GaussianEnsemble(2, 1, dataclasses.replace(warm, epochs=1)).fit(data)
        fitted = GaussianEnsemble(2, 1, cfg)
        metrics, fit_s = timed(fitted.fit, data)
        model = model or fitted
        seq_s = 0.0
        for seed in range(E):
            single = GaussianEnsemble(2, 1, dataclasses.replace(cfg, members=1, seed=seed))
            _, t = timed(single.fit, data)
            seq_s += t
        # matmul work: forward + backward (~3 forwards) per training row and member, one forward
        # per held-out row and member after every epoch
        widths = [fitted.transform.input_dim, *hidden, 4]
        rows_per_epoch = 3 * metrics["n_train"] + metrics["n_holdout"]
        flops = metrics["epochs"] * E * rows_per_epoch * mlp_flops(widths)
        speedup = seq_s / fit_s
        rows.append({"part": "fit", "members": E, "hidden": "x".join(map(str, hidden)), "transitions": N,
                     "batch_size": batch_size, "epochs": int(metrics["epochs"]), "fit_s": fit_s,
                     "sequential_s": seq_s, "speedup": speedup, "flops": flops,
                     "gflops_per_s": flops / fit_s / 1e9, "sequential_gflops_per_s": flops / seq_s / 1e9,
                     "peak_gflops": peak,
                     # the speed-up if the batched fit ran at the measured matmul peak
                     "ceiling_speedup": seq_s / (flops / (peak * 1e9)),
                     "target_speedup": TARGET_SPEEDUP, "meets_target": speedup >= TARGET_SPEEDUP})
        # A measured bound on the speed-up: a batched step costs at least its products and its
        # Adam update plus the fixed per-step cost (Python, autograd, small ops), which a single
        # member's step also pays: that is at least its time minus its own products and update.
        steps = metrics["epochs"] * math.ceil(metrics["n_train"] / batch_size)
        t_batched, t_single = 1e3 * fit_s / steps, 1e3 * seq_s / E / steps
        g_e, a_e = _step_floor_ms(E, widths, batch_size, max(opts.repeats, 5))
        g_1, a_1 = _step_floor_ms(1, widths, batch_size, max(opts.repeats, 5))
        fixed = max(t_single - g_1 - a_1, 0.0)
        rows.append({"part": "fit_step", "members": E, "batch_size": batch_size, "step_ms": t_batched,
                     "single_step_ms": t_single, "products_ms": g_e, "single_products_ms": g_1,
                     "adam_ms": a_e, "single_adam_ms": a_1, "single_fixed_ms": fixed,
                     "speedup_bound": E * t_single / (g_e + a_e + fixed)})

    g = torch.Generator().manual_seed(1)
    xb = torch.stack((torch.rand(500, 20, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi,
                      torch.rand(500, 20, generator=g, dtype=torch.float64) * 16 - 8), -1)
    ub = (torch.rand(500, 20, 1, generator=g, dtype=torch.float64) * 2 - 1) * U_MAX
    with torch.no_grad():
        t = median_time(lambda: model.predict_members(xb, ub), max(opts.repeats, 3))
    rows.append({"part": "predict_members", "members": E, "batch": "500x20", "ms_per_call": 1e3 * t,
                 "member_predictions_per_s": E * 500 * 20 / t})

    acc_cfg = EnsembleConfig(members=3, hidden=(64, 64), epochs=opts.size(60, 5), batch_size=64,
                             patience=10, angle_dims=(0,), device="cpu")
    n_acc = opts.size(2_000, 500)
    acc = GaussianEnsemble(2, 1, acc_cfg)
    m = acc.fit(pendulum_transitions(n_acc, seed=2))
    T, starts = 30, 50
    g = torch.Generator().manual_seed(3)
    x_true = torch.stack((torch.rand(starts, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi,
                          torch.rand(starts, generator=g, dtype=torch.float64) * 16 - 8), -1)
    U = (torch.rand(T, starts, 1, generator=g, dtype=torch.float64) * 2 - 1) * U_MAX
    x_pred = x_true.clone()
    sq = torch.zeros(starts, 2, dtype=torch.float64)
    with torch.no_grad():
        for t_ in range(T):
            x_true = dynamics(x_true, U[t_])
            x_pred, _ = acc.predict(x_pred, U[t_])
            d = x_pred - x_true
            sq += torch.stack((wrap_angle(d[:, 0]), d[:, 1]), -1) ** 2
    traj_rmse = (sq / T).sqrt().mean(0)  # mean over starts of each start's RMSE over the T steps
    rows.append({"part": "accuracy", "config": f"small (E=3, 64x64, {n_acc} transitions, "
                                               f"{acc_cfg.epochs} epochs)",
                 "epochs": int(m["epochs"]),
                 "holdout_rmse_frac_angle": m["holdout_rmse_frac_0"],
                 "holdout_rmse_frac_velocity": m["holdout_rmse_frac_1"],
                 "holdout_z_var_angle": m["holdout_z_var_0"], "holdout_z_var_velocity": m["holdout_z_var_1"],
                 "rollout_steps": T, "rollout_starts": starts,
                 "rollout_rmse_angle": float(traj_rmse[0]), "rollout_rmse_velocity": float(traj_rmse[1])})
    return rows
