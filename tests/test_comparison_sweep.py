"""Sweeps: expansion, validation before anything runs, folder records, resumable local runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import without_wall_times

from mbrl_agents.comparison.sweep import (
    RunSpec,
    SweepConfig,
    SweepError,
    pending,
    prepare_folder,
    run_sweep,
    validate,
)


def test_expands_algos_envs_seeds_with_per_pair_budgets() -> None:
    cfg = SweepConfig(algos=("sac", "pets"), envs=("Pendulum-v1", "mbrl/PendulumSwingUp-v0"), seeds=(0, 1),
                      total_timesteps=1000, budgets={"pets": {"Pendulum-v1": 400}})
    runs = cfg.runs()
    assert len(runs) == 8
    assert {(r.algo, r.env, r.total_timesteps) for r in runs} == {
        ("sac", "Pendulum-v1", 1000), ("sac", "mbrl/PendulumSwingUp-v0", 1000),
        ("pets", "Pendulum-v1", 400), ("pets", "mbrl/PendulumSwingUp-v0", 1000)}
    assert runs[0].name == "sac_Pendulum-v1_s0"
    assert RunSpec("pets", "mbrl/PendulumSwingUp-v0", 3, 1, 0, 1).name == "pets_mbrl-PendulumSwingUp-v0_s3"


def test_extra_seeds_add_runs_for_their_algo_only() -> None:
    cfg = SweepConfig(algos=("ppo", "pets"), envs=("Pendulum-v1", "mbrl/PendulumSwingUp-v0"), seeds=(0, 1),
                      total_timesteps=5, extra_seeds={"ppo": [3, 1, 4, 3]},
                      skip={"ppo": ["mbrl/PendulumSwingUp-v0"]})
    assert [(r.algo, r.env, r.seed) for r in cfg.runs()] == [
        ("ppo", "Pendulum-v1", 0), ("ppo", "Pendulum-v1", 1), ("ppo", "Pendulum-v1", 3),
        ("ppo", "Pendulum-v1", 4),
        ("pets", "Pendulum-v1", 0), ("pets", "Pendulum-v1", 1),
        ("pets", "mbrl/PendulumSwingUp-v0", 0), ("pets", "mbrl/PendulumSwingUp-v0", 1)]
    assert SweepConfig.from_mapping(cfg.to_plain()).runs() == cfg.runs()
    with pytest.raises(SweepError, match="extra_seeds names algo 'td3'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), extra_seeds={"td3": [3]})
    with pytest.raises(SweepError, match=r"extra_seeds\['sac'\] must be a list of integer seeds"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), extra_seeds={"sac": 3})


def test_evaluation_settings_per_pair_and_skipped_pairs() -> None:
    cfg = SweepConfig(algos=("sac", "pets"), envs=("Pendulum-v1", "mbrl/PendulumSwingUp-v0"), seeds=(0,),
                      total_timesteps=600, eval_freq=500, eval_episodes=5,
                      evaluations={"*": {"mbrl/PendulumSwingUp-v0": {"eval_freq": 300, "eval_episodes": 2}},
                                   "pets": {"mbrl/PendulumSwingUp-v0": {"eval_episodes": 3},
                                            "Pendulum-v1": {"eval_freq": 200}}})
    got = {(r.algo, r.env): (r.eval_freq, r.eval_episodes) for r in cfg.runs()}
    assert got == {("sac", "Pendulum-v1"): (500, 5), ("sac", "mbrl/PendulumSwingUp-v0"): (300, 2),
                   ("pets", "Pendulum-v1"): (200, 5), ("pets", "mbrl/PendulumSwingUp-v0"): (300, 3)}
    assert cfg.runs()[1].settings() == {"total_timesteps": 600, "eval_freq": 300, "eval_episodes": 2}
    skipped = SweepConfig(algos=("sac", "lqr"), envs=("Pendulum-v1", "mbrl/LinearQuadratic-v0"), seeds=(0,),
                          total_timesteps=5, skip={"lqr": ["Pendulum-v1"]})
    assert [(r.algo, r.env) for r in skipped.runs()] == [
        ("sac", "Pendulum-v1"), ("sac", "mbrl/LinearQuadratic-v0"), ("lqr", "mbrl/LinearQuadratic-v0")]
    with pytest.raises(SweepError, match="skip names algo 'td3'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), skip={"td3": ["Pendulum-v1"]})
    with pytest.raises(SweepError, match=r"skip\['sac'\] names env 'Pendulum-v9'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), skip={"sac": ["Pendulum-v9"]})
    with pytest.raises(SweepError, match="must be a list of envs"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), skip={"sac": "Pendulum-v1"})
    with pytest.raises(SweepError, match="evaluations name algo 'td3'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), evaluations={"td3": {"Pendulum-v1": {}}})
    with pytest.raises(SweepError, match=r"evaluations\['\*'\] name env 'Pendulum-v9'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), evaluations={"*": {"Pendulum-v9": {}}})
    with pytest.raises(SweepError, match="unknown key.*'episodes'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",),
                    evaluations={"sac": {"Pendulum-v1": {"episodes": 2}}})
    with pytest.raises(SweepError, match="eval_episodes >= 1"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",),
                    evaluations={"sac": {"Pendulum-v1": {"eval_episodes": 0}}})


def test_yaml_and_bad_settings_are_refused_naming_the_entry(tmp_path: Path) -> None:
    path = tmp_path / "sweep.yml"
    path.write_text("algos: [sac]\nenvs: [Pendulum-v1]\nseeds: [0]\ntotal_timesteps: 10\n")
    assert SweepConfig.from_yaml(path).runs()[0].total_timesteps == 10
    path.write_text("algos: [sac]\nenvs: [Pendulum-v1]\nsteps: 10\n")
    with pytest.raises(SweepError, match="unknown sweep setting.*steps"):
        SweepConfig.from_yaml(path)
    with pytest.raises(SweepError, match=r"no budget for \(sac, Pendulum-v1\)"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",)).runs()
    with pytest.raises(SweepError, match="budgets name algo 'td3'"):
        SweepConfig(algos=("sac",), envs=("Pendulum-v1",), budgets={"td3": {"Pendulum-v1": 5}})
    with pytest.raises(SweepError, match="unknown algo 'sacc'"):
        validate(SweepConfig(algos=("sacc",), envs=("Pendulum-v1",), total_timesteps=5))
    with pytest.raises(SweepError, match="unknown env 'Pendulum-v9'"):
        validate(SweepConfig(algos=("sac",), envs=("Pendulum-v9",), total_timesteps=5))
    with pytest.raises(SweepError, match="random does not learn"):
        validate(SweepConfig(algos=("random",), envs=("Pendulum-v1",), total_timesteps=5))
    with pytest.raises(SweepError, match="bad env spec 'Pendulum-v1@g'"):
        validate(SweepConfig(algos=("sac",), envs=("Pendulum-v1@g",), total_timesteps=5))
    with pytest.raises(SweepError, match="unknown env 'Pendulum-v9@g=9.0'"):
        validate(SweepConfig(algos=("sac",), envs=("Pendulum-v9@g=9.0",), total_timesteps=5))


def test_env_specs_are_runs_of_their_own() -> None:
    spec = "Pendulum-v1@g=9.0"
    runs = validate(SweepConfig(algos=("sac",), envs=("Pendulum-v1", spec), seeds=(0,), total_timesteps=5))
    assert [r.name for r in runs] == ["sac_Pendulum-v1_s0", "sac_Pendulum-v1@g=9.0_s0"]
    command = runs[1].command(Path("out"))
    assert command[command.index("--env") + 1] == spec  # train.py splits it into the id and its arguments


def test_a_folder_that_holds_a_run_with_other_settings_is_refused(tmp_path: Path) -> None:
    cfg = SweepConfig(algos=("sac",), envs=("Pendulum-v1",), seeds=(0,), total_timesteps=10)
    prepare_folder(tmp_path, cfg.runs())
    prepare_folder(tmp_path, cfg.runs())  # the same sweep again: fine
    more = SweepConfig(algos=("sac", "td3"), envs=("Pendulum-v1",), seeds=(0, 1), total_timesteps=10)
    prepare_folder(tmp_path, more.runs())  # more runs with the same settings: fine
    assert len(json.loads((tmp_path / "sweep.json").read_text())["runs"]) == 4
    other = SweepConfig(algos=("sac",), envs=("Pendulum-v1",), seeds=(1,), total_timesteps=20)
    with pytest.raises(SweepError, match="sac_Pendulum-v1_s1 with other settings.*total_timesteps"):
        prepare_folder(tmp_path, other.runs())
    # a summary from before records were kept counts too
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "sac_Pendulum-v1_s0.json").write_text(json.dumps({"total_timesteps": 5}))
    with pytest.raises(SweepError, match="other settings"):
        prepare_folder(legacy, cfg.runs())


def test_a_local_sweep_runs_every_run_once_and_skips_finished_ones(tmp_path: Path) -> None:
    cfg = SweepConfig(algos=("random",), envs=("Pendulum-v1",), seeds=(0, 1), total_timesteps=0,
                      eval_freq=0, eval_episodes=1)
    codes = run_sweep(cfg, tmp_path, jobs=2, verbose=False)
    assert codes == {"random_Pendulum-v1_s0": 0, "random_Pendulum-v1_s1": 0}
    for run in cfg.runs():
        summary = json.loads(run.summary_path(tmp_path).read_text())
        assert (summary["algo"], summary["env"], summary["seed"]) == (run.algo, run.env, run.seed)
    assert set(json.loads((tmp_path / "sweep.json").read_text())["runs"]) == set(codes)
    for run in cfg.runs():  # the trained agents are kept
        saved = run.agent_path(tmp_path)  # (the non-learning agents save their settings as .json)
        assert saved.parent.name == "agents" and any(saved.parent.glob(f"{run.name}.*"))
    command = cfg.runs()[0].command(tmp_path)  # every run logs under the sweep's one TensorBoard root
    assert command[command.index("--tensorboard-log") + 1] == str(tmp_path / "tb")
    assert pending(cfg.runs(), tmp_path) == []
    assert run_sweep(cfg, tmp_path, verbose=False) == {}  # resumed: nothing left to run
    with pytest.raises(SweepError, match="unknown backend"):
        run_sweep(cfg, tmp_path, backend="slurm", verbose=False)


def test_the_ray_backend_gives_the_local_backend_s_summaries(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    cfg = SweepConfig(algos=("random",), envs=("Pendulum-v1",), seeds=(0, 1), total_timesteps=0,
                      eval_freq=0, eval_episodes=2)
    local, ray_out = tmp_path / "local", tmp_path / "ray"
    assert set(run_sweep(cfg, local, backend="local", verbose=False).values()) == {0}
    assert set(run_sweep(cfg, ray_out, backend="ray", num_cpus=1, verbose=False).values()) == {0}
    for run in cfg.runs():
        a = json.loads(run.summary_path(local).read_text())
        b = json.loads(run.summary_path(ray_out).read_text())
        assert without_wall_times(a) == without_wall_times(b)


def test_a_run_that_another_live_sweep_process_holds_is_skipped_and_a_stale_lock_taken_over(
        tmp_path: Path) -> None:
    import os
    import socket
    import subprocess
    import sys

    from mbrl_agents.comparison.sweep import BUSY, acquire_lock

    cfg = SweepConfig(algos=("random",), envs=("Pendulum-v1",), seeds=(0, 1), total_timesteps=0,
                      eval_freq=0, eval_episodes=1)
    tmp_path.mkdir(exist_ok=True)
    held = cfg.runs()[0].lock_path(tmp_path)
    assert acquire_lock(held)  # this process runs seed 0 (as another sweep process would)
    assert held.read_text().split() == [socket.gethostname(), str(os.getpid())]
    assert not acquire_lock(held)
    codes = run_sweep(cfg, tmp_path, verbose=False)
    assert codes == {"random_Pendulum-v1_s0": BUSY, "random_Pendulum-v1_s1": 0}
    assert not cfg.runs()[0].summary_path(tmp_path).exists() and held.exists()
    assert not cfg.runs()[1].lock_path(tmp_path).exists()  # released when the run ended
    # a lock whose process died is stale: the next sweep takes it over and runs the run
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    held.write_text(f"{socket.gethostname()} {dead}\n")
    assert run_sweep(cfg, tmp_path, verbose=False) == {"random_Pendulum-v1_s0": 0}
    assert not held.exists()
    # a lock of another host cannot be checked from here: it is left alone
    held.write_text("some-other-host 1\n")
    assert not acquire_lock(held)


def test_status_tells_done_running_stopped_and_pending_runs_and_the_time_left(tmp_path: Path) -> None:
    import os
    import socket
    import subprocess
    import sys

    from mbrl_agents.comparison.sweep import STATES, checkpoint_steps, remaining_seconds, sweep_status

    cfg = SweepConfig(algos=("sac",), envs=("Pendulum-v1",), seeds=(0, 1, 2, 3), total_timesteps=1000,
                      eval_freq=0, eval_episodes=1)
    done, running, stopped, pending_run = cfg.runs()
    tmp_path.mkdir(exist_ok=True)
    done.summary_path(tmp_path).write_text(json.dumps(
        {"total_timesteps": 1000, "wall_time_s": 100.0, "final_return_mean": -150.0, "eval": []}))
    for run, steps in ((running, 400), (stopped, 300)):
        run.checkpoint_dir(tmp_path).mkdir(parents=True)
        (run.checkpoint_dir(tmp_path) / "state.json").write_text(json.dumps({"num_timesteps": steps}))
    running.lock_path(tmp_path).write_text(f"{socket.gethostname()} {os.getpid()}\n")  # a live holder
    running.log_path(tmp_path).write_text("resumed from ... at 400 steps\n"
                                          "episode    3 @     600 steps: return -1200.0 (200 steps)\n")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    stopped.lock_path(tmp_path).write_text(f"{socket.gethostname()} {dead}\n")  # killed with its sweep
    stopped.log_path(tmp_path).write_text("episode    1 @     200 steps: ...\nValueError: boom\n\n")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))

    statuses = sweep_status(cfg, tmp_path)
    assert [(st.run.name, st.state, st.steps) for st in statuses] == [
        (done.name, "done", 1000), (running.name, "running", 600), (stopped.name, "stopped", 300),
        (pending_run.name, "pending", 0)]
    assert statuses[1].detail == f"pid {os.getpid()} on {socket.gethostname()}"
    assert statuses[2].detail == "ValueError: boom"
    assert checkpoint_steps(pending_run, tmp_path) is None
    # 0.1 s per step from the finished run: 400 + 700 + 1000 steps left
    seconds, unestimated = remaining_seconds(statuses)
    assert seconds == pytest.approx(0.1 * 2100) and unestimated == []
    # a pair without a finished run is named, not guessed
    other = SweepConfig(algos=("td3",), envs=("Pendulum-v1",), seeds=(0,), total_timesteps=1000,
                        eval_freq=0, eval_episodes=1)
    assert remaining_seconds(sweep_status(other, tmp_path))[1][0].run.name == "td3_Pendulum-v1_s0"

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "scripts" / "compare.py"), "status", "--algos", "sac", "--envs",
           "Pendulum-v1", "--seeds", "0", "1", "2", "3", "--total-timesteps", "1000", "--eval-freq", "0",
           "--eval-episodes", "1", "--out", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert "4 runs: " + ", ".join(f"1 {s}" for s in STATES) in out
    assert "left: about 4 min of training" in out and "ValueError: boom" in out and done.name in out
    brief = subprocess.run(cmd + ["--brief"], capture_output=True, text=True, check=True).stdout
    assert done.name not in brief and pending_run.name in brief
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # reads only
    bad = subprocess.run(cmd[:4] + ["nope"] + cmd[5:], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown algo 'nope'" in bad.stderr
