"""The benchmark package without running a benchmark: registry, command line, records, report."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mbrl_agents.bench import SECTIONS, main, parser
from mbrl_agents.bench.harness import DEFAULT_OUT, Opts, Section, report_markdown, run_section

ROOT = Path(__file__).resolve().parent.parent
ORDER = ("envs", "ilqr_mpc", "ilqr_batch", "cem_mpc", "ilqr_scaling", "peers", "models_ensemble", "models_gp",
         "pilco", "agents", "mujoco", "ball_paddle_agents", "threads", "comparison")


def test_registry_order_and_sections() -> None:
    assert tuple(SECTIONS) == ORDER
    for name, section in SECTIONS.items():
        assert section.name == name and callable(section.run) and section.report_fields
        assert section.run.__doc__, name


def test_committed_results_belong_to_registered_sections() -> None:
    """Every section has its committed ``results/bench/<section>.json`` (``ball_paddle.json`` beside
    them is ``scripts/ball_paddle_demo.py``'s), and every column of the report is a key that the
    section's committed rows have."""
    files = {p.stem for p in DEFAULT_OUT.glob("*.json")}
    assert set(SECTIONS) <= files
    for name, section in SECTIONS.items():
        record = json.loads((DEFAULT_OUT / f"{name}.json").read_text())
        assert record["section"] == name
        assert {"cpu_count", "torch_threads", "requested_threads"} <= set(record["machine"])
        keys = set().union(*(r.keys() for r in record["rows"]))
        assert set(section.report_fields) <= keys, (name, set(section.report_fields) - keys)


def test_report_of_committed_results_fits_the_readme_markers() -> None:
    body = report_markdown(DEFAULT_OUT, SECTIONS.values())
    assert [m.group(1) for m in re.finditer(r"^\*\*(\w+)\*\* \(", body, re.M)] == list(ORDER)
    readme = (ROOT / "README.md").read_text()
    start, end = "<!-- results:bench:start -->", "<!-- results:bench:end -->"
    assert readme.count(start) == 1 and readme.count(end) == 1
    block = readme.split(start)[1].split(end)[0]
    for name in ORDER:  # the committed README block shows every section's table
        assert f"**{name}** (" in block


def test_argument_parsing() -> None:
    argv = ["--only", "envs", "models_gp", "--quick", "--out", "/tmp/x", "--threads", "2"]
    args = parser().parse_args(argv)
    assert args.only == ["envs", "models_gp"] and args.quick and args.out == "/tmp/x" and args.threads == 2
    defaults = parser().parse_args([])
    assert defaults.only is None and not defaults.quick and defaults.threads == 1 and defaults.repeats is None
    assert Path(defaults.out) == DEFAULT_OUT
    with pytest.raises(SystemExit):
        parser().parse_args(["--only", "no_such_section"])


def test_cli_help_and_no_torch_before_threads_are_set() -> None:
    """``scripts/bench.py --help`` works, and importing the package loads no torch (so ``--threads``
    can still set ``OPENBLAS_NUM_THREADS`` before BLAS is loaded)."""
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench.py"), "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "--only" in proc.stdout and "--quick" in proc.stdout and "models_ensemble" in proc.stdout
    code = "import sys, mbrl_agents.bench; assert 'torch' not in sys.modules, 'torch imported'"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_library_does_not_import_the_bench() -> None:
    pattern = re.compile(r"^\s*(from mbrl_agents(\.bench| import .*\bbench\b)|import mbrl_agents\.bench)",
                         re.M)
    for path in (ROOT / "mbrl_agents").rglob("*.py"):
        if "bench" in path.relative_to(ROOT / "mbrl_agents").parts:
            continue
        assert not pattern.search(path.read_text()), path


def test_opts() -> None:
    opts = Opts(repeats=5, quick=False, out=Path("."))
    assert opts.size(10, 1) == 10 and opts.episodes == 3
    quick = Opts(repeats=1, quick=True, out=Path("."))
    assert quick.size(10, 1) == 1 and quick.episodes == 1


def test_run_section_and_report_only(tmp_path: Path) -> None:
    """A section's record as the committed files have it; ``--report-only`` rewrites a README's block."""
    section = Section("envs", lambda opts: [{"env": "x", "kwargs": {}, "steps_per_s": 1.5}],
                      SECTIONS["envs"].report_fields, ("A note.",))
    record = run_section(section, Opts(repeats=2, quick=True, out=tmp_path), threads=1)
    on_disk = json.loads((tmp_path / "envs.json").read_text())
    assert on_disk == record
    assert set(record) == {"section", "machine", "repeats", "quick", "seconds", "rows"}
    assert report_markdown(tmp_path, [section]).rstrip().splitlines()[-1] == "A note."

    shutil.copy(DEFAULT_OUT / "ilqr_batch.json", tmp_path / "ilqr_batch.json")
    readme = tmp_path / "README.md.in"
    readme.write_text("head\n<!-- results:bench:start -->\nold\n<!-- results:bench:end -->\ntail\n")
    assert main(["--report-only", "--out", str(tmp_path), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("head\n<!-- results:bench:start -->\n**envs**") and text.endswith(
        "<!-- results:bench:end -->\ntail\n")
    assert "**ilqr_batch**" in text and "old" not in text
    assert (tmp_path / "README.md").read_text().startswith("# bench")

    # a hand-written part of the folder's README (from its first "## " heading on) survives a rewrite
    history = "## History\n\n- by hand.\n"
    (tmp_path / "README.md").write_text((tmp_path / "README.md").read_text() + "\n" + history)
    for _ in range(2):
        assert main(["--report-only", "--out", str(tmp_path), "--readme", str(readme)]) == 0
    folder = (tmp_path / "README.md").read_text()
    assert folder.endswith("|\n\n\n" + history) and folder.count("## History") == 1


def test_decision_times_refuse_an_agent_without_a_fitted_model() -> None:
    """An unfitted planner acts at random in microseconds: timing it would report no planning."""
    import gymnasium as gym

    from mbrl_agents.agents import PETS
    from mbrl_agents.bench.harness import closed_loop_decision_ms

    agent = PETS("Pendulum-v1", seed=0, horizon=3, population=8, iterations=1, particles=1,
                 planner_config={"num_elites": 2}, ensemble={"members": 2, "hidden": [8], "epochs": 1},
                 learning_starts=20, refit_every=10**6)
    agent.learn(20)  # the schedule's first fit would come at 10**6 steps
    with pytest.raises(RuntimeError, match="no fitted model"):
        closed_loop_decision_ms(agent, gym.make("Pendulum-v1"), 4)
    agent.fit_model()
    assert len(closed_loop_decision_ms(agent, gym.make("Pendulum-v1"), 4)) == 2
