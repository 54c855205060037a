"""Torch's thread count, scoped: what the agents' ``threads=`` setting does.

Small tensor ops on few cores run fastest on one thread (planning and small-model fits are
per-op overhead); the library never changes the thread count on import, only inside an agent's
own ``learn`` / ``predict`` (:class:`ThreadScope`), and restores it afterwards.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch


def resolve_threads(threads: int | str | None, device: torch.device) -> int | None:
    """The torch thread count an agent runs with: ``"auto"`` is 1 on the CPU, untouched on a GPU.

    Why 1: planning and small-model fits are sequences of small tensor ops, whose time is per-op
    overhead; extra intra-op threads only add synchronisation (on 2 cores, a PETS decision took
    110 ms with one thread and 140 ms with two).

    Args:
        threads: ``"auto"``, a positive count, or None (leave torch's setting alone).
        device: the agent's device.

    Raises:
        ValueError: for anything else.
    """
    if threads is None:
        return None
    if threads == "auto":
        return 1 if device.type == "cpu" else None
    if isinstance(threads, str) or int(threads) < 1:
        raise ValueError(f"threads must be 'auto', None or a count >= 1, got {threads!r}")
    return int(threads)


@contextmanager
def torch_threads(count: int | None) -> Iterator[None]:
    """Runs the block with ``count`` torch threads and restores the previous count (None: unchanged)."""
    before = torch.get_num_threads()
    if count is None or count == before:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class ThreadScope:
    """Mixin of our algorithms: ``learn`` and ``predict`` run with :attr:`threads` torch threads.

    The setting is scoped: the caller's thread count is restored afterwards, so the library
    changes no global state (and nothing on import).
    """

    threads: int | str | None
    device: torch.device

    def _thread_count(self) -> int | None:
        return resolve_threads(getattr(self, "threads", "auto"), self.device)

    def learn(self, *args: Any, **kwargs: Any) -> Any:
        """SB3's ``learn``, with the agent's thread setting."""
        with torch_threads(self._thread_count()):
            return super().learn(*args, **kwargs)  # type: ignore[misc]

    def predict(self, *args: Any, **kwargs: Any) -> Any:
        """SB3's ``predict``, with the agent's thread setting."""
        with torch_threads(self._thread_count()):
            return super().predict(*args, **kwargs)  # type: ignore[misc]


__all__ = ["ThreadScope", "resolve_threads", "torch_threads"]
