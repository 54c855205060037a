#!/usr/bin/env python
"""Benchmarks: the thin CLI of :mod:`mbrl_agents.bench` (``python scripts/bench.py --help``)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mbrl_agents.bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
