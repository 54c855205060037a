"""Smoke test of ``scripts/bench.py --quick``: every section runs and writes rows."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "bench.py"
SECTIONS = ("envs", "ilqr_mpc", "ilqr_batch", "cem_mpc", "ilqr_scaling", "peers", "models_ensemble",
            "models_gp")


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
    for plot in ("ilqr_vs_horizon.png", "ilqr_vs_state_dim.png", "gp_fit_vs_n.png"):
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

    ens = {r["part"]: r for r in json.loads((tmp_path / "models_ensemble.json").read_text())["rows"]}
    assert set(ens) == {"fit", "predict_members", "accuracy"}
    assert ens["fit"]["fit_s"] > 0 and ens["fit"]["sequential_s"] > 0 and "meets_target" in ens["fit"]
    assert ens["predict_members"]["member_predictions_per_s"] > 0
    assert all(math.isfinite(ens["accuracy"][k]) for k in ("holdout_rmse_frac_angle", "rollout_rmse_angle"))
    gp = json.loads((tmp_path / "models_gp.json").read_text())["rows"]
    assert {r["part"] for r in gp} == {"fit", "moment_match", "trajectory_grad", "fit_vs_n"}
    assert {r["kind"] for r in gp if r["part"] == "fit_vs_n"} == {"exact", "sparse"}
    assert all(math.isfinite(r["grad_norm"]) for r in gp if r["part"] == "trajectory_grad")
