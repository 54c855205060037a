"""The benchmark harness: options, machine record, timing, JSON records and the Markdown report.

Every section is a function ``run(opts: Opts) -> list[Row]``; :func:`run_section` times it and
writes ``<out>/<section>.json`` as ``{"section", "machine", "repeats", "quick", "seconds",
"rows"}``, and :func:`write_report` turns every such file into the Markdown tables of
``<out>/README.md`` and of the project README's block between ``<!-- results:bench:start -->``
and ``<!-- results:bench:end -->``.

Timing: :func:`median_time` is the median wall time over ``repeats`` calls after one untimed
call. (``torch.utils.benchmark.Timer`` would choose its own number of runs per measurement and
report per-run means of blocks; the committed figures are medians over a fixed number of single
calls, so that is what this keeps.)
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent.parent
"""The repository root (the default ``--out`` is ``ROOT / "results" / "bench"``)."""
DEFAULT_OUT = ROOT / "results" / "bench"
"""Where ``make bench`` writes the committed JSON files and plots."""
INSTALL_HINT = "not installed: pip install -e .[bench]"
"""The ``status`` of a row whose optional peer is missing."""
MARKERS = "results:bench"
"""Name of the README markers ``<!-- results:bench:start -->`` ... ``<!-- results:bench:end -->``."""

Row = dict[str, Any]
"""One result row of a section (JSON-serialisable values only)."""


@dataclass(frozen=True)
class Opts:
    """What every section gets from the command line."""

    repeats: int
    """Timed repeats (medians are taken over them)."""
    quick: bool
    """Shrink every size (smoke test)."""
    out: Path
    """Folder of the JSON files and plots."""

    def size(self, full: Any, quick: Any) -> Any:
        """``quick`` in quick mode, else ``full``."""
        return quick if self.quick else full

    @property
    def episodes(self) -> int:
        """Repeated closed-loop episodes per MPC controller (at most 3: each has 200 decisions)."""
        return max(1, min(self.repeats, 3))


@dataclass(frozen=True)
class Section:
    """One benchmark section: what it runs and what of its rows the Markdown report shows."""

    name: str
    """The section's name: ``--only`` takes it, the JSON file is ``<name>.json``."""
    run: Callable[[Opts], list[Row]]
    """Runs the section and returns its rows."""
    report_fields: tuple[str, ...]
    """Row fields shown in the Markdown table (columns no row has are dropped); the JSON keeps all."""
    notes: tuple[str, ...] = ()
    """Sentences printed under the section's Markdown table (e.g. where a figure comes from)."""


def machine(threads: int) -> dict[str, Any]:
    """The machine record of every JSON file: core count, thread setting, versions.

    Args:
        threads: the ``--threads`` the run was asked for.
    """
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "requested_threads": threads,
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "processor": platform.processor() or platform.machine(),
    }


def median_time(fn: Callable[[], Any], repeats: int, warmup: bool = True) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls (after one untimed call)."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def closed_loop_decision_ms(agent: Any, env: Any, steps: int, seed: int = 1) -> list[float]:
    """Milliseconds of each of ``agent.predict``'s decisions over ``steps`` closed-loop steps of
    ``env`` (reset on episode end, then closed), the first two (warm-up) left out.

    Raises:
        RuntimeError: if the agent's model is not fitted yet (it would act at random, and the
            times would measure no planning at all).
    """
    import numpy as np

    if not getattr(getattr(agent, "policy", None), "ready", True):
        raise RuntimeError(f"{type(agent).__name__} has no fitted model: fit it before timing decisions")

    obs, _ = env.reset(seed=seed)
    times, start = [], True
    for _ in range(steps):
        t0 = time.perf_counter()
        action, _ = agent.predict(obs[None], episode_start=np.array([start]))
        times.append(1e3 * (time.perf_counter() - t0))
        obs, _, term, trunc, _ = env.step(action[0])
        start = bool(term or trunc)
        if start:
            obs, _ = env.reset()
    env.close()
    return times[2:]


def timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``(fn(*args), wall seconds)``."""
    start = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - start


def version(dist: str) -> str:
    """The installed version of distribution ``dist``, or ``"unknown"``."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def peak_gflops(quick: bool) -> float:
    """Measured float32 matmul throughput of this core (GFLOP/s): the 'peak' for fractions."""
    import torch

    n = 256 if quick else 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = median_time(lambda: a @ b, 3 if quick else 7)
    return 2 * n**3 / t / 1e9


def mlp_flops(widths: Sequence[int]) -> int:
    """Multiply-adds x 2 of one row through an MLP with these layer widths (input ... output)."""
    return 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=False))


# --------------------------------------------------------------------------------------------
# Records and reports
# --------------------------------------------------------------------------------------------


def run_section(section: Section, opts: Opts, threads: int) -> dict[str, Any]:
    """Runs ``section``, writes ``opts.out / f"{section.name}.json"`` and returns the record.

    Args:
        section: what to run.
        opts: the options the section gets.
        threads: the requested thread setting (recorded in ``machine``).
    """
    start = time.perf_counter()
    rows = section.run(opts)
    record = {"section": section.name, "machine": machine(threads), "repeats": opts.repeats,
              "quick": opts.quick, "seconds": time.perf_counter() - start, "rows": rows}
    (opts.out / f"{section.name}.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def cell(key: str, value: Any) -> str:
    """``key=value`` for the console (floats to 4 significant digits)."""
    if isinstance(value, float):
        return f"{key}={value:.4g}"
    return f"{key}={value}"


def fmt(value: Any) -> str:
    """A Markdown table cell (floats to 3 significant digits, thousands separated)."""
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:,.0f}"
    return str(value).replace("|", "/")


def report_markdown(out: Path, sections: Iterable[Section]) -> str:
    """A Markdown summary of every ``<section>.json`` in ``out`` (the README's benchmark table).

    Args:
        out: the folder of the JSON files.
        sections: in report order; those without a JSON file are left out.
    """
    parts = []
    for section in sections:
        path = out / f"{section.name}.json"
        if not path.exists():
            continue
        record = json.loads(path.read_text())
        rows = record["rows"]
        cols = [f for f in section.report_fields if any(f in r for r in rows)]
        m = record["machine"]
        parts.append(f"**{section.name}** ({m['cpu_count']} cores, torch threads {m['torch_threads']}, "
                     f"{record['repeats']} repeats{', quick' if record.get('quick') else ''})\n")
        parts.append("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n")
        parts.extend("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |\n" for r in rows)
        if section.notes:
            parts.append("\n" + " ".join(section.notes) + "\n")
        parts.append("\n")
    return "".join(parts)


def write_report(out: Path, readme: Path | None, sections: Mapping[str, Section]) -> str:
    """Writes ``out/README.md`` and, when given, the project README's ``results:bench`` block.

    ``out/README.md`` is the generated tables, followed by whatever hand-written part the file
    already has from its first ``## `` heading on (the generated part has none), e.g. a
    ``## History``. A project README without the markers is left as it is.

    Returns:
        The Markdown of the tables.
    """
    from mbrl_agents.results import replace_between_markers

    body = report_markdown(out, sections.values())
    path = out / "README.md"
    old = path.read_text() if path.exists() else ""
    kept = old.find("\n## ")
    hand_written = "\n" + old[kept:].lstrip("\n") if kept >= 0 else ""
    path.write_text(
        "# bench\n\nGenerated by `python scripts/bench.py` (medians; full rows in the JSON files, "
        "plots `ilqr_vs_horizon.png`, `ilqr_vs_state_dim.png`, `gp_fit_vs_n.png`).\n\n" + body + hand_written
    )
    if readme is not None and readme.exists():
        try:
            readme.write_text(replace_between_markers(readme.read_text(), MARKERS, body))
        except ValueError:
            pass
    return body
