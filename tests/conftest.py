"""Shared test settings: one torch thread (small tensors are much faster that way on 2 cores)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest
import torch

torch.set_num_threads(1)


def assert_scalar_tags(log_dir: Path, keys: Iterable[str]) -> None:
    """The one TensorBoard run under ``log_dir`` has a scalar for every key."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run,) = list(log_dir.iterdir())
    acc = EventAccumulator(str(run))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    missing = [k for k in keys if k not in tags]
    if missing:
        pytest.fail(f"{missing} missing from {sorted(tags)}")


def without_wall_times(summary: dict[str, Any]) -> dict[str, Any]:
    """A run summary without its wall-clock fields (``wall_time_s``, ``eval_wall_time_s``,
    ``fit_wall_time_s`` and each evaluation's ``wall_s``): what two runs of the same seed must agree on."""
    clock = ("wall_time_s", "eval_wall_time_s", "fit_wall_time_s")
    out = {k: v for k, v in summary.items() if k not in clock}
    out["eval"] = [{k: v for k, v in record.items() if k != "wall_s"} for record in summary["eval"]]
    return out
