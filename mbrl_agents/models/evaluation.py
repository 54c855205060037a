"""Multi-step (open-loop) prediction error of a forward model along a recorded trajectory.

What a planner of horizon ``H`` relies on is not the one-step error but where the model's mean
ends up ``k <= H`` steps after a start state when it is fed the actions that were really executed.
:func:`open_loop_errors` measures that from every start of one recorded episode at once.

Notation: ``T`` recorded steps, ``n`` state dims, ``m`` action dims, ``W = T - k + 1`` windows of
``k`` steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

MeanStep = Callable[[Tensor, Tensor], Tensor]
"""``(x (B, n), u (B, m)) -> x' (B, n)``: a model's mean next state."""


def open_loop_errors(step: MeanStep, obs: Tensor, act: Tensor, horizons: Sequence[int]) -> dict[int, Tensor]:
    """The error of the model's ``k``-step open-loop prediction from every start of an episode.

    From each start ``i`` the model is rolled out on its own predictions with the recorded actions
    ``act[i], ..., act[i+k-1]``; the error is the prediction minus ``obs[i+k]``. All starts are one
    batch, so the cost is ``max(horizons)`` model calls.

    Args:
        step: the model's mean step.
        obs: ``(T + 1, n)`` observations ``x_0 .. x_T`` of one episode (no reset inside).
        act: ``(T, m)`` the actions executed between them.
        horizons: the ``k`` to report, each in ``1..T``.

    Returns:
        ``{k: (T - k + 1, n)}``: row ``i`` is the ``k``-step error from start ``i``.

    Raises:
        ValueError: on mismatched lengths, a horizon outside ``1..T``, or a non-finite prediction
            (a diverging model: the start and step are named).
    """
    if obs.dim() != 2 or act.dim() != 2 or obs.shape[0] != act.shape[0] + 1:
        raise ValueError(f"need obs (T + 1, n) and act (T, m), got {tuple(obs.shape)} and {tuple(act.shape)}")
    T = act.shape[0]
    bad = [k for k in horizons if not 1 <= int(k) <= T]
    if bad:
        raise ValueError(f"horizons must lie in 1..{T} (the episode's length), got {bad}")
    wanted, kmax = {int(k) for k in horizons}, max(int(k) for k in horizons)
    out: dict[int, Tensor] = {}
    with torch.no_grad():
        # every start in one batch; at step j only the starts whose window is still inside the
        # episode (i <= T - j) go on, with their j-th actions act[i + j - 1]
        x = obs[:T]
        for j in range(1, kmax + 1):
            n_win = T - j + 1
            x = step(x[:n_win], act[j - 1:j - 1 + n_win])
            finite = torch.isfinite(x).all(-1)
            if not bool(finite.all()):
                row = int((~finite).nonzero()[0, 0])
                raise ValueError(f"the model's prediction is not finite at open-loop step {j} "
                                 f"from start {row}")
            if j in wanted:
                out[j] = x - obs[j:j + n_win]
    return out


def windows_with(flags: Tensor, k: int) -> Tensor:
    """``(T - k + 1,)`` bools: window ``[i, i + k)`` of the ``(T,)`` step ``flags`` holds a True one."""
    f = flags.to(torch.float32)[None, None]
    return torch.nn.functional.conv1d(f, torch.ones(1, 1, k, device=flags.device))[0, 0] > 0


__all__ = ["MeanStep", "open_loop_errors", "windows_with"]
