"""The headline sweep's files: every results folder's ``sweep.yml`` describes the runs committed in it."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from mbrl_agents.comparison.sweep import RunSpec, SweepConfig, validate
from mbrl_agents.results import load_summaries

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = sorted(p.parent for p in (ROOT / "results").glob("*/sweep.yml"))


def _has_summaries(folder: Path) -> bool:
    try:
        return bool(load_summaries(folder))
    except ValueError:  # not a runs folder (results/bench holds the benchmarks' JSON)
        return False


def test_every_results_folder_with_summaries_has_a_sweep_file() -> None:
    folders = {p.parent for p in (ROOT / "results").glob("*/*.json") if p.parent.name != "headline"}
    with_summaries = {f for f in folders if _has_summaries(f)}
    missing = sorted(str(f) for f in with_summaries - set(FOLDERS))
    assert with_summaries and not missing, missing


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_a_sweep_file_describes_the_summaries_in_its_folder(folder: Path) -> None:
    """Each committed summary is one of the sweep's runs, with its budget and evaluation steps, so
    that ``make headline`` skips it rather than refusing the folder or running it again."""
    runs = {r.name: r for r in validate(SweepConfig.from_yaml(folder / "sweep.yml"))}
    summaries: list[dict[str, Any]] = load_summaries(folder)
    assert summaries, folder
    for s in summaries:
        name = RunSpec(s["algo"], s["env"], s["seed"], 0, 0, 1).name
        assert name in runs, f"{folder.name}/sweep.yml does not run {name}"
        run = runs[name]
        assert s["total_timesteps"] == run.total_timesteps, name
        steps = [int(e["timesteps"]) for e in s["eval"]]
        if run.eval_freq == 0:
            assert steps == [run.total_timesteps], name
        else:
            # every eval_freq steps; the last may be where training ended (PPO completes its rollout)
            assert steps[0] == run.eval_freq, (name, steps[:3])
            assert all(t % run.eval_freq == 0 for t in steps[:-1]) and steps[-1] >= run.total_timesteps, name


def test_the_makefile_runs_and_reports_every_sweep_file() -> None:
    text = (ROOT / "Makefile").read_text()
    assert "SWEEPS := $(wildcard results/*/sweep.yml)" in text
    assert re.search(r"compare\.py run --config \$\$f --out \$\$\(dirname \$\$f\)", text)
    assert "--out results/headline --readme README.md" in text
