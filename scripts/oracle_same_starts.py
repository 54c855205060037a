#!/usr/bin/env python
"""The exact-model CEM oracle on the very start states of a compare run's evaluations.

``scripts/train.py`` evaluates on ``make_vec_env(env, seed=seed + 10000)`` with one
``evaluate_policy`` call of ``--eval-episodes`` episodes per evaluation; this script replays
that sequence of start states (the same env, seeds and calls) with the CEM oracle, so that an
agent's evaluation can be set against the best return a planner on the true model achieves from
the same starts. Writes ``<out>/oracle_same_starts_<env>.json``.

Usage:
    python scripts/oracle_same_starts.py --env Pendulum-v1 --seeds 0 1 2 --evals 3 --episodes 3 \
        --out results/mbrl
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--evals", type=int, default=3, help="evaluations per run (e.g. at 200, 400, 600 steps)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per evaluation")
    p.add_argument("--out", default=str(ROOT / "results" / "mbrl"))
    args = p.parse_args()
    import numpy as np
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    import mbrl_agents  # noqa: F401
    from mbrl_agents.agents import CEMOracle
    from mbrl_agents.training import EVAL_SEED_OFFSET

    torch.set_num_threads(1)
    result: dict[str, list[list[float]]] = {}
    for seed in args.seeds:
        env = make_vec_env(args.env, n_envs=1, seed=seed + EVAL_SEED_OFFSET)
        agent = CEMOracle(env, seed=seed)
        result[str(seed)] = []
        for k in range(args.evals):
            returns, _ = evaluate_policy(agent, env, n_eval_episodes=args.episodes,
                                         return_episode_rewards=True)
            result[str(seed)].append([float(r) for r in returns])  # type: ignore[union-attr]
            print(f"seed {seed} evaluation {k + 1}: {np.round(returns, 1)} mean {np.mean(returns):.1f}",
                  flush=True)
    out = Path(args.out) / f"oracle_same_starts_{args.env.replace('/', '-')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"env": args.env, "oracle": "cem-oracle",
                               "episodes_per_evaluation": args.episodes, "returns": result}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
