#!/usr/bin/env python
"""A learned BallPaddle agent beside the scripted juggler, as one GIF.

Usage:
    python scripts/ball_paddle_gif.py --agent results/ball_paddle/checkpoints/RUN/agent.zip --algo pets \
        --env mbrl/BallPaddle-v0@action_mode=joint_acc --out results/ball_paddle/learned_vs_scripted.gif

Left: the agent (deterministic ``predict``) in its env; right: the scripted juggler
(``opspace_acc``) from the same seed. Both are rendered headless (``MUJOCO_GL=egl`` unless set)
at 25 fps for ``--seconds``; the episodes' bounces, lengths and returns are printed and written
beside the GIF as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def episode_frames(policy: Any, env_id: str, env_kwargs: dict[str, Any], seed: int, frames: int,
                   every: int = 2) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Frames of one episode of ``policy`` (SB3's ``predict``) and its bounces, length and return."""
    import gymnasium as gym

    env = gym.make(env_id, render_mode="rgb_array", width=320, height=240, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    out, ret, length, info = [], 0.0, 0, {"bounces": 0}
    start = True
    while True:
        act, _ = policy.predict(obs[None], episode_start=np.array([start]), deterministic=True)
        obs, r, term, trunc, info = env.step(np.asarray(act).reshape(-1))
        start = False
        ret += float(r)
        length += 1
        if length % every == 0 and len(out) < frames:
            out.append(env.render())
        if term or trunc:
            break
    while len(out) < frames:  # the episode ended early: hold its last frame
        out.append(out[-1])
    env.close()
    return out, {"bounces": int(info["bounces"]), "length": length, "return": ret}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agent", required=True, help="a saved agent (SB3 zip)")
    parser.add_argument("--algo", default="pets", help="its registered algorithm name")
    parser.add_argument("--env", default="mbrl/BallPaddle-v0", help="env id or spec ID@key=value,...")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--out", type=Path,
                        default=ROOT / "results" / "ball_paddle" / "learned_vs_scripted.gif")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")

    import imageio
    import torch

    import envs  # noqa: F401
    from envs.ball_paddle_scripted import ScriptedJuggler
    from mbrl_agents.algos import get_algo, parse_env_spec

    torch.set_num_threads(1)
    env_id, env_kwargs = parse_env_spec(args.env)
    agent = get_algo(args.algo).cls.load(args.agent)
    fps = 25
    n = int(args.seconds * fps)
    learned, learned_stats = episode_frames(agent, env_id, env_kwargs, args.seed, n)
    scripted, scripted_stats = episode_frames(ScriptedJuggler(), env_id, {"action_mode": "opspace_acc"},
                                              args.seed, n)
    gap = np.full((learned[0].shape[0], 4, 3), 255, dtype=np.uint8)
    frames = [np.concatenate((a, gap, b), axis=1) for a, b in zip(learned, scripted, strict=True)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(args.out, frames, duration=1000 / fps, loop=0)
    record = {"agent": os.path.relpath(os.path.abspath(args.agent), ROOT), "algo": args.algo,
              "env": args.env, "seed": args.seed,
              "num_timesteps": int(agent.num_timesteps), "learned": learned_stats, "scripted": scripted_stats,
              "gif": os.path.relpath(args.out, ROOT), "frames": len(frames), "fps": fps}
    args.out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
