"""The results tooling behind scripts/compare.py: threshold crossings, tables, README markers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mbrl_agents.results import (
    _seeds_label,
    csv_rows,
    first_crossing,
    first_success,
    keep_history,
    load_summaries,
    markdown_table,
    normalised_score,
    plot_curves,
    replace_between_markers,
    score_references,
    variant_table,
)


def _summary(algo: str, env: str, seed: int, curve: list[float]) -> dict:
    evals = [{"timesteps": 100 * (i + 1), "return_mean": r, "return_std": 1.0} for i, r in enumerate(curve)]
    return {"algo": algo, "env": env, "seed": seed, "total_timesteps": 100 * len(curve), "wall_time_s": 3.0,
            "eval": evals, "final_return_mean": curve[-1], "final_return_std": 1.0}


def test_first_crossing() -> None:
    s = _summary("sac", "Pendulum-v1", 0, [-900.0, -300.0, -150.0, -250.0, -120.0])
    assert first_crossing(s, -200.0) == 300
    assert first_crossing(s, -100.0) is None


def test_table_csv_and_plot(tmp_path: Path) -> None:
    runs = [_summary("sac", "Pendulum-v1", s, [-1000.0, -500.0 + 200 * s, -180.0]) for s in range(3)]
    for r in runs:
        (tmp_path / f"sac_s{r['seed']}.json").write_text(json.dumps(r))
    (tmp_path / "normalisation.json").write_text("{}")  # written by the report: not a summary
    loaded = load_summaries(tmp_path)
    assert [r["seed"] for r in loaded] == [0, 1, 2]
    table = markdown_table(loaded, {"Pendulum-v1": -200.0})
    assert "| sac | `Pendulum-v1` | 0, 1, 2 | 300 | -180.0 (-180.0 … -180.0) | -200: 300, 300, 200 |" in table
    rows = csv_rows(loaded, {"Pendulum-v1": -200.0})
    assert [r["first_step_at_threshold"] for r in rows] == [300, 300, 200]
    plot_curves(loaded, tmp_path / "curves.png", {"Pendulum-v1": -200.0})
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_load_rejects_non_summaries(tmp_path: Path) -> None:
    (tmp_path / "x.json").write_text(json.dumps({"algo": "sac"}))
    with pytest.raises(ValueError, match="x.json: not a run summary"):
        load_summaries(tmp_path)


def test_replace_between_markers() -> None:
    text = "a\n<!-- results:b:start -->\nold\n<!-- results:b:end -->\nz\n"
    assert replace_between_markers(text, "results:b", "new\n") == (
        "a\n<!-- results:b:start -->\nnew\n<!-- results:b:end -->\nz\n")
    with pytest.raises(ValueError, match="not found"):
        replace_between_markers("nothing", "results:b", "x")


def test_score_references_and_normalised_score() -> None:
    runs = [_summary("random", "E", s, [-1000.0 - s]) for s in range(3)]
    runs += [_summary("ilqr-oracle", "E", s, [-200.0]) for s in range(3)]
    runs += [_summary("cem-oracle", "E", s, [-300.0]) for s in range(3)]
    runs += [_summary("sac", "F", 0, [-5.0])]
    refs = score_references(runs)
    assert set(refs) == {"E"}
    assert refs["E"]["random"] == -1001.0 and refs["E"]["oracle"] == -200.0
    assert refs["E"]["oracle_algo"] == "ilqr-oracle"
    assert normalised_score(-200.0, refs["E"]) == 1.0 and normalised_score(-1001.0, refs["E"]) == 0.0
    with pytest.raises(ValueError, match="does not beat random"):
        normalised_score(0.0, {"random": 0.0, "oracle": -1.0})


def test_reference_files_next_to_summaries_are_skipped(tmp_path: Path) -> None:
    from mbrl_agents.results import load_summaries

    (tmp_path / "oracle_same_starts_Pendulum-v1.json").write_text(json.dumps({"env": "Pendulum-v1"}))
    for exact in ("idp_exact_mpc.json", "reacher_exact_mpc.json", "swingup_exact_mpc.json",
                  "cartpole_exact_mpc.json"):  # exact_mpc.py
        (tmp_path / exact).write_text(json.dumps({"rows": []}))
    for own in ("normalisation.json", "sweep.json", "stats.json"):  # what the report and sweeps write
        (tmp_path / own).write_text(json.dumps({"runs": 3}))
    assert load_summaries(tmp_path) == []
    (tmp_path / "other.json").write_text(json.dumps({"env": "Pendulum-v1"}))
    with pytest.raises(ValueError, match="not a run summary"):
        load_summaries(tmp_path)


def test_keep_history_carries_the_hand_written_section_over() -> None:
    old = "# mbrl\n\nold table\n\n## History\n\n- horizon 30: -644\n"
    expected = "# mbrl\n\nnew table\n\n## History\n\n- horizon 30: -644\n"
    assert keep_history(old, "# mbrl\n\nnew table\n") == expected
    assert keep_history(None, "new\n") == "new\n"
    assert keep_history("# no history here\n", "new\n") == "new\n"
    # a README begun by hand with only its history (before the first report)
    assert keep_history("## History\n\n- first\n", "# t\n") == "# t\n\n## History\n\n- first\n"


def _juggling(algo: str, env: str, seed: int, episodes: list[list[tuple[int, float, float]]]) -> dict:
    """A summary whose evaluations (every 1,000 steps) have episodes of (length, bounces, return)."""
    evals = [{"timesteps": 1000 * (i + 1), "return_mean": sum(e[2] for e in eps) / len(eps),
              "return_std": 0.0,
              "lengths": [e[0] for e in eps], "bounces": [e[1] for e in eps],
              "bounces_mean": sum(e[1] for e in eps) / len(eps)} for i, eps in enumerate(episodes)]
    return {"algo": algo, "env": env, "seed": seed, "total_timesteps": 1000 * len(episodes),
            "wall_time_s": 3.0,
            "eval": evals, "final_return_mean": evals[-1]["return_mean"], "final_return_std": 0.0}


def test_first_success_needs_one_episode_meeting_every_minimum() -> None:
    criterion = {"length": 500, "bounces": 10}
    s = _juggling("pets", "mbrl/BallPaddle-v0", 0, [
        [(500, 9.0, 1.0), (200, 12.0, 1.0)],  # long enough, or bouncy enough, never both in one episode
        [(499, 14.0, 1.0), (500, 10.0, 1.0)],  # the second meets both
        [(500, 20.0, 1.0)]])
    assert first_success(s, criterion) == 2000
    assert first_success(s, {"length": 500, "bounces": 15}) == 3000
    assert first_success(s, {"length": 501}) is None
    assert first_success(s, {"spins": 1}) is None  # a quantity the records lack


def test_variant_table_puts_an_env_s_variants_side_by_side() -> None:
    criterion = {"length": 500, "bounces": 10}
    good, bad = [(500, 12.0, 600.0)], [(100, 2.0, 50.0)]
    runs = [_juggling("pets", "mbrl/BallPaddle-v0@action_mode=joint_acc", 0, [bad, good]),
            _juggling("pets", "mbrl/BallPaddle-v0@action_mode=joint_acc", 1, [bad, bad]),
            _juggling("pets", "mbrl/BallPaddle-v0", 0, [good, good]),
            _juggling("sac", "mbrl/BallPaddle-v0", 0, [bad, bad, bad]),
            _juggling("sac", "Pendulum-v1", 0, [good])]
    table = variant_table(runs, "mbrl/BallPaddle-v0", criterion, "bounces", at_steps=(1000,))
    lines = table.splitlines()
    assert lines[0] == "| `mbrl/BallPaddle-v0` | `default` | `action_mode=joint_acc` |"
    assert "| pets: env steps until an eval episode has length ≥ 500, bounces ≥ 10 | s0: 1,000 | " \
           "s0: 2,000, s1: never |" in lines
    assert "| pets: bounces and return at 2,000 steps | 12.0 bounces, return 600.0 (1 seed) | " \
           "7.0 bounces, return 325.0 (2 seeds) |" in lines
    assert "| sac: bounces and return at 3,000 steps | 2.0 bounces, return 50.0 (1 seed) | – |" in lines
    assert "| sac: env steps until an eval episode has length ≥ 500, bounces ≥ 10 | s0: never | – |" in lines
    assert variant_table(runs, "mbrl/Other-v0", criterion, "bounces") == ""


def test_a_curve_label_counts_its_seeds_in_the_singular_and_the_plural() -> None:
    assert _seeds_label("pets", 1) == "pets (1 seed)"
    assert _seeds_label("sac", 3) == "sac (3 seeds)"
