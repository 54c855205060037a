"""Smoke test of ``scripts/bench.py --quick``: every section runs and writes the rows it documents."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mbrl_agents.bench.agents import AGENT_DECISIONS

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "bench.py"
SECTIONS = ("envs", "ilqr_mpc", "ilqr_batch", "cem_mpc", "ilqr_scaling", "peers", "models_ensemble",
            "models_gp", "agents", "ball_paddle_agents")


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

    ens_rows = json.loads((tmp_path / "models_ensemble.json").read_text())["rows"]
    parts = ["fit", "fit_step", "fit", "fit_step", "predict_members", "accuracy"]
    assert [r["part"] for r in ens_rows] == parts
    assert [r["batch_size"] for r in ens_rows if r["part"] in ("fit", "fit_step")] == [256, 256, 32, 32]
    ens = {r["part"]: r for r in ens_rows}
    for r in ens_rows:
        if r["part"] == "fit":
            assert r["fit_s"] > 0 and r["sequential_s"] > 0 and "meets_target" in r
        if r["part"] == "fit_step":
            assert r["step_ms"] > 0 and math.isfinite(r["speedup_bound"])
    assert ens["predict_members"]["member_predictions_per_s"] > 0
    assert all(math.isfinite(ens["accuracy"][k]) for k in ("holdout_rmse_frac_angle", "rollout_rmse_angle"))
    gp = json.loads((tmp_path / "models_gp.json").read_text())["rows"]
    assert {r["part"] for r in gp} == {"fit", "moment_match", "trajectory_grad", "fit_vs_n"}
    assert {r["kind"] for r in gp if r["part"] == "fit_vs_n"} == {"exact", "sparse"}
    assert all(math.isfinite(r["grad_norm"]) for r in gp if r["part"] == "trajectory_grad")
    traj = next(r for r in gp if r["part"] == "trajectory_grad")
    assert traj["seconds"] > 0 and math.isfinite(traj["cost"]) and traj["cost"] > 0

    agents = json.loads((tmp_path / "agents.json").read_text())["rows"]
    assert [r["config"] for r in agents] == [c["config"] for c in AGENT_DECISIONS]
    for r in agents:
        assert r["median_ms"] > 0 and r["p90_ms"] >= r["median_ms"]
        if r["agent"] == "pets":
            assert r["flops_per_decision"] > 0 and r["fraction_of_peak"] > 0
        else:
            assert "meets_target" in r and "replan_median_ms" in r
        # a figure not measured here says so in the row, and so does a ratio of unequal work
        assert ("mbrl_lib_ms" in r) == ("mbrl_lib_ms_source" in r)
        if "ours_default_speedup_vs_mbrl_lib" in r:
            assert r["ours_default_speedup_note"].startswith("different amounts of work")
            assert r["work_ratio_vs_ours_default"] > 0 and "same_sizes_speedup_note" in r

    report = (tmp_path / "README.md").read_text()
    assert all(f"**{name}**" in report for name in SECTIONS)
