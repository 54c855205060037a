"""A sweep's report: speed-ups against the best model-free agent, per-env figures, score statistics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mbrl_agents.comparison.report import (
    checkpoint_scores,
    env_figures,
    normalised_final_scores,
    score_statistics,
    scored_tasks,
)
from mbrl_agents.results import markdown_table, speedup_lower_bounds, speedups, steps_to_threshold

REFS = {"E": {"random": -100.0, "oracle": 0.0, "oracle_algo": "ilqr-oracle"}}


def summary(algo: str, seed: int, curve: list[tuple[int, float]], env: str = "E") -> dict[str, Any]:
    return {"algo": algo, "env": env, "seed": seed, "total_timesteps": curve[-1][0], "wall_time_s": 1.0,
            "eval": [{"timesteps": t, "return_mean": r, "return_std": 0.0} for t, r in curve],
            "final_return_mean": curve[-1][1], "final_return_std": 0.0}


def sweep() -> list[dict[str, Any]]:
    out = []
    for seed in range(3):
        out.append(summary("sac", seed, [(1000, -80.0), (4000, -20.0 - seed), (8000, -5.0)]))
        out.append(summary("pets", seed, [(100, -50.0), (400, -10.0 - seed), (800, -8.0)]))
        out.append(summary("random", seed, [(0, -100.0)]))
    return out


def test_speed_up_is_the_best_model_free_median_over_the_agent_s() -> None:
    data = sweep()
    assert steps_to_threshold([s for s in data if s["algo"] == "pets"], -15.0) == 400
    assert steps_to_threshold([s for s in data if s["algo"] == "sac"], -15.0) == 8000
    factors = speedups(data, {"E": -15.0})
    assert factors[("pets", "E")] == pytest.approx(20.0)  # 8000 / 400
    assert factors[("sac", "E")] == pytest.approx(1.0)
    assert factors[("random", "E")] is None  # never reaches it
    assert speedups(data, {})[("pets", "E")] is None  # no threshold
    table = markdown_table(data, {"E": -15.0})
    assert "speed-up in steps vs best model-free" in table and "| 20.0× |" in table


def test_where_no_model_free_agent_reaches_the_threshold_the_speed_up_is_a_lower_bound() -> None:
    data = sweep() + [summary("td3", s, [(1000, -60.0), (6000, -40.0)]) for s in range(3)]
    # at -4.5: sac (best -5) and td3 (best -40) never get there, pets neither (-8), mbpo at 500
    data += [summary("mbpo", s, [(200, -30.0), (500, -4.0)]) for s in range(3)]
    bounds = speedup_lower_bounds(data, {"E": -4.5})
    # the smallest model-free budget is td3's 6,000 (sac: 8,000), over mbpo's median 500 steps
    assert bounds == {("mbpo", "E"): pytest.approx(12.0)}
    assert speedups(data, {"E": -4.5})[("mbpo", "E")] is None
    assert "| > 12.0× |" in markdown_table(data, {"E": -4.5})
    assert speedup_lower_bounds(data, {"E": -15.0}) == {}  # sac reaches -15: a real factor instead
    assert speedup_lower_bounds(data, {}) == {}
    two_of_three = [s for s in data if s["algo"] != "mbpo"] + [
        summary("mbpo", 0, [(500, -4.0)]), summary("mbpo", 1, [(500, -40.0)]),
        summary("mbpo", 2, [(700, -4.0)])]
    assert speedup_lower_bounds(two_of_three, {"E": -4.5})[("mbpo", "E")] == pytest.approx(6000 / 700)


def test_normalised_scores_use_the_shared_seeds_and_leave_the_references_out() -> None:
    data = [s for s in sweep() if not (s["algo"] == "sac" and s["seed"] == 2)]
    scores, envs = normalised_final_scores(data, REFS)
    assert envs == ["E"] and set(scores) == {"pets", "sac"}
    np.testing.assert_allclose(scores["pets"][:, 0], [0.92, 0.92])  # seeds 0, 1: (-8 + 100) / 100
    np.testing.assert_allclose(scores["sac"][:, 0], [0.95, 0.95])


def test_the_statistics_compare_the_env_set_most_algos_share() -> None:
    refs = {**REFS, "F": {"random": -100.0, "oracle": 0.0, "oracle_algo": "ilqr-oracle"}}
    data = sweep() + [summary("td3", s, [(1000, -60.0)]) for s in range(3)]
    data += [summary("pets", s, [(100, -40.0)], env="F") for s in range(3)]
    # {E}: pets, sac, td3 (3 pairs) beats {E, F}: pets alone (2 pairs)
    assert scored_tasks(data, refs) == (["pets", "sac", "td3"], ["E"])
    data += [summary("sac", s, [(1000, -30.0)], env="F") for s in range(3)]
    assert scored_tasks(data, refs) == (["pets", "sac"], ["E", "F"])  # 4 pairs against 3
    scores, envs = normalised_final_scores(data, refs)
    assert envs == ["E", "F"] and set(scores) == {"pets", "sac"}
    np.testing.assert_allclose(scores["pets"][:, 1], [0.6, 0.6, 0.6])
    assert scored_tasks(data, {}) == ([], [])
    one_seed = data + [summary("td3", 0, [(1000, -30.0)], env="F")]  # one seed on F: not a pair
    assert scored_tasks(one_seed, refs) == (["pets", "sac"], ["E", "F"])


def test_the_algos_left_out_are_compared_again_on_the_envs_they_ran() -> None:
    pytest.importorskip("rliable")
    refs = {**REFS, "F": {"random": -100.0, "oracle": 0.0, "oracle_algo": "ilqr-oracle"}}
    data = sweep() + [summary(a, s, [(100, -30.0)], env="F") for a in ("pets", "sac") for s in range(3)]
    data += [summary("pilco", s, [(50, -1.0)]) for s in range(3)]  # pilco ran E only
    assert scored_tasks(data, refs) == (["pets", "sac"], ["E", "F"])  # 4 pairs against 3
    assert scored_tasks(data, refs, among=["pilco"]) == (["pets", "pilco", "sac"], ["E"])
    markdown, out = score_statistics(data, refs, None, reps=100)
    assert out["left_out"] == ["pilco"] and set(out["algos"]) == {"pets", "sac"}
    assert out["also"]["envs"] == ["E"] and set(out["also"]["algos"]) == {"pets", "pilco", "sac"}
    assert out["also"]["algos"]["pilco"]["iqm"]["point"] == pytest.approx(0.99)
    assert markdown.index("Not in these statistics") < markdown.index("envs that pilco ran")
    assert "| pilco | 0.99 [0.99, 0.99]" in markdown
    alone = [s for s in data if s["algo"] != "pilco"]
    assert "also" not in score_statistics(alone, refs, None, reps=100)[1]  # nobody left out


def test_between_env_sets_of_equal_coverage_more_shared_seeds_win() -> None:
    refs = {"A": REFS["E"], "C": REFS["E"], "S": REFS["E"]}
    # {A, S}: pets and sac, 3 seeds; {C, S}: td3 and ppo, 2 seeds -- 4 pairs each, 2 algos, 2 envs
    data = [summary(a, s, [(100, -50.0)], env=e) for a in ("pets", "sac") for e in "AS" for s in range(3)]
    data += [summary(a, s, [(100, -50.0)], env=e) for a in ("td3", "ppo") for e in "CS" for s in range(2)]
    assert scored_tasks(data, refs) == (["pets", "sac"], ["A", "S"])  # by name alone {C, S} won
    data += [summary(a, 2, [(100, -50.0)], env=e) for a in ("td3", "ppo") for e in "CS"]
    assert scored_tasks(data, refs) == (["ppo", "td3"], ["C", "S"])  # 3 seeds each: the names decide


def test_checkpoint_scores_take_each_run_s_last_evaluation_before_the_checkpoint() -> None:
    steps, scores = checkpoint_scores(sweep(), REFS, "pets", ["E"], [0, 1, 2])
    assert steps.tolist() == [100, 200, 500, 800]  # both ends and the 1-2-5 steps between
    np.testing.assert_allclose(scores[:, 0, :], [[0.5, 0.5, 0.90, 0.92], [0.5, 0.5, 0.89, 0.92],
                                                 [0.5, 0.5, 0.88, 0.92]])
    late = [summary("pets", 0, [(900, -1.0)])] + [s for s in sweep() if s["algo"] == "pets" and s["seed"]]
    steps, scores = checkpoint_scores(late, REFS, "pets", ["E"], [0, 1, 2])
    assert steps.tolist() == [] and scores.shape == (3, 1, 0)  # seed 0 evaluates after the others end


def test_score_statistics_and_figures(tmp_path: Path) -> None:
    pytest.importorskip("rliable")
    markdown, data = score_statistics(sweep(), REFS, tmp_path, reps=200)
    assert "| pets |" in markdown and "IQM" in markdown
    assert data["algos"]["pets"]["iqm"]["point"] == pytest.approx(0.92)
    # every pets run (0.92) is below every sac run (0.95): P(pets > sac) = 0, whatever the resample
    poi = data["probability_of_improvement_over_sac"]
    assert set(poi) == {"pets"} and poi["pets"]["point"] == 0.0 and poi["pets"]["high"] == 0.0
    assert "| pets | 0.00 [0.00, 0.00] |" in markdown
    curve = data["sample_efficiency"]["pets"]
    assert curve["steps"] == [100, 200, 500, 800]
    np.testing.assert_allclose(curve["iqm"], [0.5, 0.5, 0.89, 0.92])  # 3 runs x 1 env: IQM = the mean
    for name in ("aggregate", "performance_profile", "probability_of_improvement", "sample_efficiency"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0, name
    paths = env_figures(sweep(), tmp_path, REFS, {"E": -15.0})
    assert [p.name for p in paths] == ["curves_E.png"] and paths[0].stat().st_size > 0
    assert score_statistics(sweep(), {}, None) == ("", {})  # no references: nothing to say


def test_compare_report_combines_folders_and_skips_its_own_files(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "headline"
    for folder, algo in ((a, "sac"), (b, "pets")):
        folder.mkdir()
        for s in sweep():
            if s["algo"] == algo:
                (folder / f"{algo}_E_s{s['seed']}.json").write_text(json.dumps(s))
    cmd = [sys.executable, str(root / "scripts" / "compare.py"), "report", str(a), str(b), "--out", str(out),
           "--readme", str(tmp_path / "none.md")]
    for _ in range(2):  # the second report reads past the files the first one wrote (stats.json ...)
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
    text = (out / "README.md").read_text()
    assert "| pets | `E` |" in text and "| sac | `E` |" in text and "curves_E.png" in text
    # the project README's block of a combined report carries its figures, linked from the README
    readme = tmp_path / "README.md"
    readme.write_text("# p\n\n<!-- results:headline:start -->\n<!-- results:headline:end -->\n")
    proc = subprocess.run(cmd[:-1] + [str(readme)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    block = readme.read_text()
    assert "| pets | `E` |" in block and "![curves_E](headline/curves_E.png)" in block
    alone = subprocess.run(cmd[:5] + ["--readme", str(tmp_path / "none.md")], capture_output=True, text=True)
    assert alone.returncode == 2 and "--out" in alone.stderr


def test_compare_report_adds_the_variant_table_of_an_env_with_a_success_criterion(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    evals = [{"timesteps": 1000, "return_mean": 600.0, "return_std": 0.0, "lengths": [500],
              "bounces": [12.0], "bounces_mean": 12.0, "length_mean": 500.0}]
    for mode in ("torque", "joint_acc"):
        s = {"algo": "pets", "env": f"mbrl/BallPaddle-v0@action_mode={mode}", "seed": 0,
             "total_timesteps": 1000, "wall_time_s": 1.0, "eval": evals, "final_return_mean": 600.0,
             "final_return_std": 0.0}
        (tmp_path / f"pets_{mode}_s0.json").write_text(json.dumps(s))
    cmd = [sys.executable, str(root / "scripts" / "compare.py"), "report", str(tmp_path),
           "--readme", str(tmp_path / "none.md")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "README.md").read_text()
    assert "| `mbrl/BallPaddle-v0` | `action_mode=joint_acc` | `action_mode=torque` |" in text
    assert ("| pets: env steps until an eval episode has length ≥ 500, bounces ≥ 10 | s0: 1,000 | "
            "s0: 1,000 |") in text
