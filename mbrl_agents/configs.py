"""Plain-data settings: frozen configs built from dicts, and values made JSON-safe.

Agents keep their settings as plain data (SB3 saves them as JSON, and a saved file must never
need unpickling); solvers and models take frozen dataclass configs. The two helpers here are the
one bridge between them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any, TypeVar

import numpy as np

C = TypeVar("C")


def build_config(cls: type[C], values: Mapping[str, Any], what: str) -> C:
    """``cls(**values)`` for a frozen dataclass, refusing keys that are not its fields.

    Lists become tuples where the default of the field is a tuple (YAML and JSON have no tuples).

    Args:
        cls: the dataclass, e.g. ``ILQRConfig``.
        values: the settings.
        what: how the error names them, e.g. ``"iLQR"`` gives "unknown iLQR setting(s) ...".

    Raises:
        ValueError: for keys that are not fields of ``cls``, naming them and the valid ones.
    """
    valid = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    bad = sorted(set(values) - set(valid))
    if bad:
        raise ValueError(f"unknown {what} setting(s) {bad}; valid: {', '.join(sorted(valid))}")
    out = dict(values)
    for key, value in out.items():
        if isinstance(value, list) and isinstance(valid[key].default, tuple):
            out[key] = tuple(value)
    return cls(**out)


def plain(value: Any) -> Any:
    """``value`` as JSON/YAML-safe data: tuples and arrays to lists, mappings to dicts, numpy scalars
    to numbers."""
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


__all__ = ["build_config", "plain"]
