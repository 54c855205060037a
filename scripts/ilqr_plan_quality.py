#!/usr/bin/env python
"""How often iLQR-MPC's plans improve on their start, per solver setting, on one learned model.

Usage:
    python scripts/ilqr_plan_quality.py --env mbrl/BallPaddle-v0@action_mode=joint_acc \
        --out results/ball_paddle/plan_quality_ilqr.json

The shipped ``hyperparams/ilqr.yml`` entry of the env is built once per variant with the same
seed and trained for ``--learn-steps`` (BallPaddle's default 260: 250 uniform-random steps, the
first fit, 10 planned steps), so every variant starts from the same data and model. Then
``--decisions`` closed-loop decisions from env seed ``--seed``: per decision, whether the returned
plan's cost is below its start's (``cost_history[0]``, the re-simulated or shifted previous plan),
the relative improvement, the decision's wall time, and the RuntimeWarnings it raised (NumPy
overflow in the backward pass). One torch thread. Prints a Markdown table and writes the rows as
JSON.

The variants: ``exact`` (the exact cost Hessian, ``mu_init`` 0: the solver before
``convexify``), ``exact, mu_init 1e-6`` (the default where plans can terminate), ``convexify``
(the shipped entry), and the same with two iterations per decision.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: (label, overrides of the shipped entry, overrides of its ilqr_config)
VARIANTS: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("exact, mu_init 0", {}, {"convexify": False, "mu_init": 0.0}),
    ("exact, mu_init 1e-6", {}, {"convexify": False}),
    ("convexify (shipped)", {}, {}),
    ("convexify, 2 iterations", {"max_iterations": 2}, {}),
]


def measure(env_spec: str, label: str, overrides: dict[str, Any], solver: dict[str, Any], learn_steps: int,
            decisions: int, seed: int) -> dict[str, Any]:
    """One variant's decisions (see the module docstring)."""
    import gymnasium as gym

    import mbrl_agents  # noqa: F401  -- registers the envs
    from mbrl_agents.agents import ILQR
    from mbrl_agents.algos import default_hyperparams, get_algo, parse_env_spec

    env_id, env_kwargs = parse_env_spec(env_spec)
    entry = default_hyperparams(get_algo("ilqr"), env_id, env_kwargs)
    entry.pop("n_timesteps", None)
    entry.update(overrides)
    entry["ilqr_config"] = {**dict(entry.get("ilqr_config") or {}), **solver}
    env = gym.make(env_id, **env_kwargs)
    agent = ILQR(env, seed=0, **entry)
    agent.learn(total_timesteps=learn_steps)
    if not agent.policy.fitted:
        raise SystemExit(f"no fit within {learn_steps} steps (learning_starts "
                         f"{entry.get('learning_starts')}, refit_every {entry.get('refit_every')}): "
                         "raise --learn-steps")
    policy: Any = agent.policy
    obs, _ = env.reset(seed=seed)
    improved, rel, times, n_warn, ret = 0, [], [], 0, 0.0
    for _ in range(decisions):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            start = time.perf_counter()
            action, _ = agent.predict(obs, deterministic=True)
            times.append(time.perf_counter() - start)
        n_warn += sum(issubclass(w.category, RuntimeWarning) for w in caught)
        history = policy.mpc.plan.info["cost_history"]
        j0, j1 = float(history[0].reshape(-1)[0]), float(history[-1].reshape(-1)[0])
        improved += j1 < j0
        rel.append((j0 - j1) / max(abs(j0), 1e-12))
        obs, reward, terminated, truncated, _ = env.step(action)
        ret += float(reward)
        if terminated or truncated:
            obs, _ = env.reset()
    return {"variant": label, "decisions": decisions, "improved": improved,
            "median_relative_improvement": float(np.median(rel)),
            "decision_ms_median": 1000 * float(np.median(times)), "runtime_warnings": n_warn,
            "return": ret}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="mbrl/BallPaddle-v0@action_mode=joint_acc")
    parser.add_argument("--learn-steps", type=int, default=260)
    parser.add_argument("--decisions", type=int, default=60)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.learn_steps < 1 or args.decisions < 1:
        parser.error("need --learn-steps >= 1 and --decisions >= 1")
    import torch

    torch.set_num_threads(1)
    rows = [measure(args.env, label, over, solver, args.learn_steps, args.decisions, args.seed)
            for label, over, solver in VARIANTS]
    lines = [f"iLQR plans on {args.env} after {args.learn_steps} training steps (the same model for all), "
             f"{args.decisions} closed-loop decisions from env seed {args.seed} (one thread):", "",
             "| variant | plans improved | median relative improvement | decision ms (median) "
             "| RuntimeWarnings | return |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['variant']} | {r['improved']}/{r['decisions']} | {r['median_relative_improvement']:.3f} "
              f"| {r['decision_ms_median']:.0f} | {r['runtime_warnings']} | {r['return']:.1f} |"
              for r in rows]
    print("\n".join(lines))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"env": args.env, "learn_steps": args.learn_steps,
                                        "decisions": args.decisions, "seed": args.seed, "rows": rows},
                                       indent=2) + "\n")
        args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
