#!/usr/bin/env python
"""Open-loop error of trained BallPaddle agents' world models, at contacts and in flight.

Usage:
    python scripts/ball_paddle_model_error.py results/ball_paddle/agents/*.zip \
        --out results/ball_paddle/model_error.json

For each saved agent (PETS or MBPO; its ``.config.yml`` beside the zip names the algo and the env):
its own deterministic closed-loop episodes on the real env (``--episodes``, from env seed
``--seed`` on), then from every step of them the world model's mean rolled out open loop on the
executed actions (:func:`mbrl_agents.models.evaluation.open_loop_errors`) for ``k`` steps. The
root mean square of the 3-D error's length at step ``k`` (ball and paddle position in mm,
velocities in m/s) is split
by whether the ``k``-step window holds a ball--paddle contact (the ball's vertical velocity
changing by more than 0.05 m/s beyond gravity's in a step). ``k = 25`` is the PETS planners'
horizon. One thread. Prints a Markdown table and writes it with the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:
    from mbrl_agents.models.evaluation import MeanStep

#: Observation slices reported, with their unit scale (m -> mm for positions).
GROUPS = {"ball_pos_mm": (slice(0, 3), 1e3), "ball_vel": (slice(3, 6), 1.0),
          "paddle_pos_mm": (slice(9, 12), 1e3), "paddle_vel": (slice(12, 15), 1.0)}


def episodes(agent: Any, env_id: str, env_kwargs: dict[str, Any], n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` deterministic episodes of ``agent``: ``obs (T+1, 21)``, ``act (T, 3)``, bounces, return."""
    import gymnasium as gym

    env = gym.make(env_id, **env_kwargs)
    out = []
    for e in range(n):
        obs, _ = env.reset(seed=seed + e)
        xs, us, ret, start, info = [obs], [], 0.0, True, {"bounces": 0}
        while True:
            act, _ = agent.predict(obs[None], episode_start=np.array([start]), deterministic=True)
            act = np.asarray(act, dtype=np.float32).reshape(-1)
            obs, r, term, trunc, info = env.step(act)
            xs.append(obs)
            us.append(act)
            ret, start = ret + float(r), False
            if term or trunc:
                break
        out.append({"obs": np.array(xs), "act": np.array(us), "bounces": int(info["bounces"]), "return": ret})
    env.close()
    return out


def contact_steps(obs: np.ndarray) -> np.ndarray:
    """``(T,)`` bools: step ``t`` of ``obs (T+1, 21)`` holds a contact (:func:`contact_in_step`)."""
    from envs.ball_paddle_model import contact_in_step

    return np.asarray(contact_in_step(np.diff(obs[:, 5])))


def error_rows(step: MeanStep, runs: list[dict[str, Any]], horizons: list[int]) -> list[dict[str, Any]]:
    """RMSE per :data:`GROUPS` at each horizon, over windows with and without a contact."""
    import torch

    from mbrl_agents.models.evaluation import open_loop_errors, windows_with

    errs: dict[tuple[int, str], list[Any]] = {}
    for run in runs:
        obs, act = torch.as_tensor(run["obs"], dtype=torch.float32), torch.as_tensor(run["act"])
        ks = [k for k in horizons if k <= act.shape[0]]
        if not ks:
            continue
        contacts = torch.as_tensor(contact_steps(run["obs"]))
        for k, err in open_loop_errors(step, obs, act, ks).items():
            has = windows_with(contacts, k)
            errs.setdefault((k, "contact"), []).append(err[has])
            errs.setdefault((k, "flight"), []).append(err[~has])
    rows = []
    for (k, where), parts in sorted(errs.items()):
        e = torch.cat(parts)
        row: dict[str, Any] = {"k": k, "windows": where, "n": int(e.shape[0])}
        for name, (dims, scale) in GROUPS.items():
            rmse = float(e[:, dims].square().sum(-1).mean().sqrt()) if e.shape[0] else float("nan")
            row[name] = rmse * scale
        rows.append(row)
    return rows


def markdown(results: list[dict[str, Any]]) -> str:
    """Two tables: the agents' episodes (bounces, full-length episodes), and the errors, a row per
    (agent, k, windows)."""
    lines = ["| agent | episodes | bounces per episode, mean (min … max) | 500-step episodes "
             "| return, mean |", "|---|---|---|---|---|"]
    for res in results:
        b = [r["bounces"] for r in res["episodes"]]
        full = sum(r["length"] >= 500 for r in res["episodes"])
        ret = sum(r["return"] for r in res["episodes"]) / len(b)
        lines.append(f"| {res['name']} | {len(b)} | {sum(b) / len(b):.2f} ({min(b)} … {max(b)}) | {full} | "
                     f"{ret:.1f} |")
    lines += ["", "| agent | k | windows | n | " + " | ".join(GROUPS) + " |",
              "|" + "---|" * (4 + len(GROUPS))]
    for res in results:
        for row in res["rows"]:
            vals = " | ".join(f"{row[g]:.3g}" for g in GROUPS)
            lines.append(f"| {res['name']} | {row['k']} | {row['windows']} | {row['n']} | {vals} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+", type=Path, help="saved agents (zip), each with its .config.yml")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=100, help="env seed of the first episode")
    parser.add_argument("--horizons", type=int, nargs="+", default=[1, 5, 10, 25])
    parser.add_argument("--out", type=Path, default=None, help="JSON file (and .md beside it)")
    args = parser.parse_args(argv)

    import torch
    import yaml

    import envs  # noqa: F401
    from mbrl_agents.algos import get_algo

    torch.set_num_threads(1)
    results = []
    for path in args.agents:
        config = yaml.safe_load(path.with_suffix(".config.yml").read_text())
        agent = get_algo(config["algo"]).cls.load(str(path))
        # MBPO owns its world model, the planner agents' policy does
        model = getattr(agent, "world_model", None) or getattr(agent.policy, "world_model", None)
        if model is None or not getattr(model, "fitted", True):
            raise SystemExit(f"{path}: {config['algo']} has no fitted world model")
        t0 = time.perf_counter()
        runs = episodes(agent, config["env"], config.get("env_kwargs") or {}, args.episodes, args.seed)
        rows = error_rows(model.model.predict_mean, runs, args.horizons)
        results.append({"name": path.stem, "algo": config["algo"], "env": config["env"],
                        "env_kwargs": config.get("env_kwargs") or {},
                        "num_timesteps": int(agent.num_timesteps),
                        "episodes": [{"bounces": r["bounces"], "length": len(r["act"]), "return": r["return"]}
                                     for r in runs],
                        "rows": rows, "seconds": time.perf_counter() - t0})
        print(f"{path.stem}: {time.perf_counter() - t0:.0f} s", flush=True)
    table = markdown(results)
    print(table)
    if args.out is not None:
        record = {"episodes": args.episodes, "seed": args.seed, "horizons": args.horizons,
                  "threads": 1, "results": results}
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        args.out.with_suffix(".md").write_text(table + "\n")


if __name__ == "__main__":
    main()
