"""Smoke test of ``scripts/bench.py --quick``: every section runs and writes rows."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "bench.py"
SECTIONS = ("envs", "ilqr_mpc", "ilqr_batch", "cem_mpc", "ilqr_scaling", "peers")


@pytest.mark.slow
def test_bench_quick_writes_every_section(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--out", str(tmp_path)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in SECTIONS:
        record = json.loads((tmp_path / f"{name}.json").read_text())
        assert record["section"] == name
        assert record["quick"] is True
        assert record["machine"]["torch_threads"] == 1
        rows = record["rows"]
        assert rows and all(isinstance(row, dict) and row for row in rows), name
    for plot in ("ilqr_vs_horizon.png", "ilqr_vs_state_dim.png"):
        assert (tmp_path / plot).stat().st_size > 0

    mpc_rows = json.loads((tmp_path / "ilqr_mpc.json").read_text())["rows"]
    assert {(r["max_iterations"], r["final_gains"]) for r in mpc_rows} == {
        (1, True), (1, False), (2, True), (2, False)
    }
    for r in mpc_rows:
        assert r["median_ms"] > 0 and r["p90_ms"] >= r["median_ms"] and r["deterministic"]
    batch = json.loads((tmp_path / "ilqr_batch.json").read_text())["rows"][0]
    assert batch["max_rel_cost_diff"] < 1e-6  # the batched call solves the same problems
    scaling = json.loads((tmp_path / "ilqr_scaling.json").read_text())["rows"]
    assert any(r["sweep"] == "horizon_fit" and 0.0 <= r["r2"] <= 1.0 for r in scaling)
    for r in json.loads((tmp_path / "peers.json").read_text())["rows"]:
        assert "peer" in r and "status" in r
