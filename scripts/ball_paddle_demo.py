#!/usr/bin/env python
"""Demo and measurements of ``mbrl/BallPaddle-v0``: a GIF of the scripted juggler and the figures.

Usage:
    python scripts/ball_paddle_demo.py                # everything (about 2 minutes on 2 cores)
    python scripts/ball_paddle_demo.py --bench-only   # only the steps-per-second benchmark
    python scripts/ball_paddle_demo.py --no-gif       # measurements without rendering

Writes:
    results/ball_paddle/scripted.gif   the scripted controller (``opspace_acc``), 4 s at 25 fps
    results/ball_paddle/scripted_summary.json
                                       rebound ratio, tracking errors, scripted / random / zero-action
                                       episodes (survival, bounces, dense and sparse returns, apex),
                                       steps per second
    results/bench/ball_paddle.json     steps per second in each action mode: a single env and
                                       gymnasium's ``AsyncVectorEnv`` with 2 workers

Every figure is measured here, from seeded runs (only the timings vary between runs). Rendering is
headless (``MUJOCO_GL=egl`` unless set).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402, F401  - registers mbrl/ ids
from envs.ball_paddle import (  # noqa: E402
    ACTION_MODES,
    BALL_RADIUS,
    GRAVITY,
    HOME_PADDLE_TOP,
    HOME_QPOS,
    JOINT_ACC_SCALE,
    OPSPACE_ACC_SCALE,
    BallPaddleEnv,
    ball_height,
    reward,
)
from envs.ball_paddle_scripted import ScriptedJuggler  # noqa: E402

ENV_ID = "mbrl/BallPaddle-v0"


def _hold(obs: np.ndarray) -> np.ndarray:
    """Stiff joint-space PD to the home pose, as normalised ``joint_acc`` actions."""
    acc = 400.0 * (np.array(HOME_QPOS) - obs[15:18]) - 40.0 * obs[18:21]
    return np.clip(acc / np.array(JOINT_ACC_SCALE), -1.0, 1.0)


def measure_rebound(heights: list[float]) -> dict[str, Any]:
    """Drops the ball at rest from each height on the paddle held at home (joint-space PD).

    The rebound apex comes from the first free-flight state after the contact,
    ``dz + vz^2 / (2 g)``, which is exact for the drag-free flight.
    """
    env = gym.make(ENV_ID, action_mode="joint_acc").unwrapped
    assert isinstance(env, BallPaddleEnv)
    obs, _ = env.reset(seed=0)
    for _ in range(50):
        obs, *_ = env.step(_hold(obs))
    ratios, steps, depth = [], [], 0.0
    for h0 in heights:
        p = obs[9:12]
        obs = env.place_ball(np.array([p[0], p[1], p[2] + BALL_RADIUS + h0]))
        n = 0
        for _ in range(2000):
            env.do_simulation(_hold(obs), 1)
            obs = env._get_obs()
            if env._in_contact:
                n += 1
                depth = max(depth, -float(ball_height(obs)))
            elif n and obs[5] > 0:
                ratios.append((float(ball_height(obs)) + obs[5] ** 2 / (2 * GRAVITY)) / h0)
                steps.append(n)
                break
    r = np.array(ratios)
    return {
        "drop_heights_m": heights, "ratios": r.round(4).tolist(),
        "ratio_mean": float(r.mean()), "ratio_std": float(r.std()), "restitution": float(np.sqrt(r.mean())),
        "designed_ratio": 0.85**2, "contact_physics_steps": [min(steps), max(steps)],
        "max_penetration_mm": 1000 * depth,
    }


def measure_tracking(mode: str, steps: int = 500, seed: int = 0) -> dict[str, Any]:
    """Relative RMS error of the realised accelerations per control step (ball on the floor far away).

    The commands are a PD law to a new random target every 0.5 s, inside the workspace; the
    realised acceleration is the velocity change over the 20 ms step over 20 ms (joint velocities
    for ``joint_acc``, the paddle's velocity for ``opspace_acc``).
    """
    env = gym.make(ENV_ID, action_mode=mode).unwrapped
    assert isinstance(env, BallPaddleEnv)
    obs, _ = env.reset(seed=seed)
    obs = env.place_ball(np.array([-1.0, -1.0, BALL_RADIUS]))
    rng = np.random.default_rng(seed)
    joint = mode == "joint_acc"
    scale = np.array(JOINT_ACC_SCALE if joint else OPSPACE_ACC_SCALE)
    vel, pos = (slice(18, 21), slice(15, 18)) if joint else (slice(12, 15), slice(9, 12))
    cmd, real, saturated = [], [], 0
    target = np.zeros(3)
    for k in range(steps):
        if k % 25 == 0:
            if joint:
                target = np.array(HOME_QPOS) + rng.uniform(-1, 1, 3) * [0.5, 0.4, 0.1]
            else:
                target = np.array(HOME_PADDLE_TOP) + rng.uniform(-1, 1, 3) * 0.1
        a = np.clip((100.0 * (target - obs[pos]) - 20.0 * obs[vel]) / scale, -1, 1)
        nxt, _, _, _, info = env.step(a)
        saturated += info["saturated"]
        cmd.append(a * scale)
        real.append((nxt[vel] - obs[vel]) / env.dt)
        obs = nxt
    c, r = np.array(cmd), np.array(real)
    rel = np.sqrt(((r - c) ** 2).mean(0)) / np.sqrt((c**2).mean(0))
    return {"axes": ["shoulder", "elbow", "lift"] if joint else ["x", "y", "z"],
            "relative_rms_error": rel.tolist(), "command_rms": np.sqrt((c**2).mean(0)).tolist(),
            "saturated_physics_steps": saturated, "control_steps": steps}


def run_episode(mode: str, seed: int, policy: str, frames: list[np.ndarray] | None = None,
                frame_every: int = 2, max_frames: int = 0) -> dict[str, Any]:
    """One episode of the scripted, random or zero-action policy; the dense env, sparse on the side."""
    render = frames is not None
    env = gym.make(ENV_ID, action_mode=mode, **({"render_mode": "rgb_array", "width": 320, "height": 240}
                                               if render else {}))
    juggler = ScriptedJuggler()
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    dense, sparse, length, apexes, offsets, saturated = 0.0, 0.0, 0, [], [], 0
    prev_bounces, flying_after_bounce = 0, False
    info: dict[str, Any] = {"bounces": 0}
    while True:
        if policy == "scripted":
            act = juggler.predict(obs)[0]
        elif policy == "random":
            act = env.action_space.sample()
        else:
            act = np.zeros(3, dtype=np.float32)
        sparse += float(reward(obs, np.asarray(act, dtype=np.float64), reward_type="sparse"))
        obs, r, term, trunc, info = env.step(act)
        dense += float(r)
        length += 1
        saturated += info["saturated"]
        if info["bounces"] > prev_bounces:
            offsets.append(float(np.hypot(obs[0] - HOME_PADDLE_TOP[0], obs[1] - HOME_PADDLE_TOP[1])))
            flying_after_bounce = True
        prev_bounces = info["bounces"]
        dz = float(ball_height(obs))
        if flying_after_bounce and obs[5] > 0 and dz > 0.01:  # apex above the paddle plane at home
            apexes.append(obs[2] - BALL_RADIUS - HOME_PADDLE_TOP[2] + obs[5] ** 2 / (2 * GRAVITY))
            flying_after_bounce = False
        if render and frames is not None and length % frame_every == 0 and len(frames) < max_frames:
            frames.append(env.render())
        if term or trunc:
            break
    env.close()
    return {"seed": seed, "length": length, "bounces": int(info["bounces"]), "dense_return": dense,
            "sparse_return": sparse, "alive": bool(trunc and not term),
            "apex_mean_m": float(np.mean(apexes)) if apexes else None,
            "apex_std_m": float(np.std(apexes)) if apexes else None,
            "impact_offset_from_c_mm_mean": 1000 * float(np.mean(offsets)) if offsets else None,
            "impact_offset_from_c_mm_max": 1000 * float(np.max(offsets)) if offsets else None,
            "saturated_physics_steps": saturated}


def episodes(mode: str, policy: str, seeds: int) -> dict[str, Any]:
    rows = [run_episode(mode, s, policy) for s in range(seeds)]
    return {
        "mode": mode, "policy": policy, "seeds": seeds,
        "alive_full_episode": sum(r["alive"] for r in rows),
        "bounces": [r["bounces"] for r in rows], "bounces_mean": float(np.mean([r["bounces"] for r in rows])),
        "lengths": [r["length"] for r in rows],
        "dense_return_mean": float(np.mean([r["dense_return"] for r in rows])),
        "dense_returns": [round(r["dense_return"], 2) for r in rows],
        "sparse_return_mean": float(np.mean([r["sparse_return"] for r in rows])),
        "episodes": rows,
    }


def _make_env(mode: str) -> Any:
    def fn() -> gym.Env:
        return gym.make(f"envs:{ENV_ID}", action_mode=mode)  # "envs:" imports (registers) in a worker

    return fn


def bench(steps: int, repeats: int) -> list[dict[str, Any]]:
    """Env steps per second with random actions (reset when an episode ends, as RL uses it):
    a single env (per wall-clock second and per second of this process's CPU time, which other
    processes on the machine disturb less), and ``AsyncVectorEnv`` with 2 workers (steps counted
    over both workers, per wall-clock second)."""
    rows = []
    for mode in ACTION_MODES:
        env = gym.make(ENV_ID, action_mode=mode)
        env.reset(seed=0)
        env.action_space.seed(0)
        actions = [env.action_space.sample() for _ in range(steps)]
        rates, cpu_rates = [], []
        for _ in range(repeats):
            start, cpu_start = time.perf_counter(), time.process_time()
            for a in actions:
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    env.reset()
            rates.append(steps / (time.perf_counter() - start))
            cpu_rates.append(steps / (time.process_time() - cpu_start))
        env.close()
        venv = gym.vector.AsyncVectorEnv([_make_env(mode) for _ in range(2)])
        venv.reset(seed=0)
        venv.action_space.seed(0)
        vec_actions = [venv.action_space.sample() for _ in range(steps // 2)]
        for a in vec_actions[:20]:  # warm up the workers
            venv.step(a)
        vrates = []
        for _ in range(repeats):
            start = time.perf_counter()
            for a in vec_actions:
                venv.step(a)  # autoreset inside
            vrates.append(2 * len(vec_actions) / (time.perf_counter() - start))
        venv.close()
        rows.append({"env": ENV_ID, "kwargs": {"action_mode": mode},
                     "steps_per_s": statistics.median(rates),
                     "steps_per_cpu_s": statistics.median(cpu_rates),
                     "async_vector_env_2_workers_steps_per_s": statistics.median(vrates)})
        print(f"  {mode:12s} single {rows[-1]['steps_per_s']:7.0f} steps/s "
              f"({rows[-1]['steps_per_cpu_s']:7.0f} per CPU s)   "
              f"AsyncVectorEnv(2) {rows[-1]['async_vector_env_2_workers_steps_per_s']:7.0f} steps/s")
    # the juggling closed loop (contacts every 0.5 s, controller time included)
    env = gym.make(ENV_ID, action_mode="opspace_acc")
    juggler = ScriptedJuggler()
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(juggler.predict(obs)[0])
        if term or trunc:
            obs, _ = env.reset()
    rows.append({"env": ENV_ID, "kwargs": {"action_mode": "opspace_acc"}, "policy": "scripted",
                 "steps_per_s": steps / (time.perf_counter() - start)})
    return rows


def _machine() -> dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "python": platform.python_version(),
            "mujoco": mujoco.__version__, "gymnasium": gym.__version__,
            "processor": platform.processor() or platform.machine()}


def write_gif(path: Path, seconds: float = 4.0) -> dict[str, Any]:
    import imageio

    frames: list[np.ndarray] = []
    fps = 25
    run_episode("opspace_acc", 0, "scripted", frames=frames, frame_every=2, max_frames=int(seconds * fps))
    imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    return {"path": os.path.relpath(path, ROOT), "frames": len(frames), "fps": fps,
            "bytes": path.stat().st_size}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "ball_paddle")
    parser.add_argument("--bench-out", type=Path, default=ROOT / "results" / "bench" / "ball_paddle.json")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--bench-steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-gif", action="store_true")
    parser.add_argument("--bench-only", action="store_true")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    args.bench_out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    load = os.getloadavg()  # other processes on the machine would slow the figures down
    print(f"benchmark (random actions, reset at episode end; load average before {load[0]:.2f}):")
    rows = bench(args.bench_steps, args.repeats)
    bench_json = {"section": "ball_paddle", "machine": _machine(), "repeats": args.repeats,
                  "steps": args.bench_steps, "load_average_1_5_15_min_before": load, "rows": rows}
    args.bench_out.write_text(json.dumps(bench_json, indent=2) + "\n")
    steps_per_s = {r["kwargs"]["action_mode"] + ("_scripted" if "policy" in r else ""):
                   {k: v for k, v in r.items() if "steps_per" in k} for r in rows}
    summary_path = args.out / "scripted_summary.json"
    if args.bench_only:
        if summary_path.exists():  # refresh the timings of an earlier full run
            summary = json.loads(summary_path.read_text())
            summary["steps_per_s"], summary["bench_load_average"] = steps_per_s, load
            summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        return

    summary = {"env": ENV_ID, "machine": _machine()}
    summary["rebound"] = measure_rebound([0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50])
    rb = summary["rebound"]
    print(f"rebound height ratio {rb['ratio_mean']:.4f} +- {rb['ratio_std']:.4f}"
          f" (e = {rb['restitution']:.4f}; designed 0.7225)")
    summary["tracking"] = {m: measure_tracking(m) for m in ("joint_acc", "opspace_acc")}
    for m, t in summary["tracking"].items():
        print(f"tracking {m}: relative RMS error {np.round(t['relative_rms_error'], 6).tolist()}")
    summary["scripted"] = episodes("opspace_acc", "scripted", args.seeds)
    s = summary["scripted"]
    print(f"scripted: alive {s['alive_full_episode']}/{args.seeds}, bounces {s['bounces']}, "
          f"dense return {s['dense_return_mean']:.1f}, sparse {s['sparse_return_mean']:.1f}")
    summary["random"] = {m: episodes(m, "random", args.seeds) for m in ACTION_MODES}
    summary["zero_action"] = {m: episodes(m, "zero", min(args.seeds, 5)) for m in ACTION_MODES}
    for kind in ("random", "zero_action"):
        for m, r in summary[kind].items():
            print(f"{kind} {m}: bounces {r['bounces_mean']:.2f}, dense return {r['dense_return_mean']:.2f}, "
                  f"lengths {r['lengths']}")
    summary["steps_per_s"], summary["bench_load_average"] = steps_per_s, load
    if not args.no_gif:
        summary["gif"] = write_gif(args.out / "scripted.gif")
        print(f"wrote {summary['gif']['path']} ({summary['gif']['bytes'] / 1e6:.2f} MB)")
    summary["seconds"] = time.perf_counter() - t0
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {summary_path} and {args.bench_out} in {summary['seconds']:.0f} s")


if __name__ == "__main__":
    main()
