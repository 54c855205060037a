"""Hyper-parameters for an env without a YAML entry, derived from what the env says about itself.

A user who runs ``train.py --algo pets --env Hopper-v5`` gets settings made for that env, not the
pendulum's. :func:`env_facts` reads the env (sizes, action box, control period, episode length,
whether it is known to terminate); :func:`auto_hyperparams` turns the facts into settings:

- ``horizon``: ``round(2 s / dt)`` in [10, 40], at most the episode -- a look-ahead in seconds,
  not steps: the swing-up's tuned 40 at dt = 0.05 (30 falls short even on the true model). For an
  env known to terminate, ``round(0.75 s / dt)``: staying alive is decided within a few steps,
  while the predicted terminations of a learned model's long rollouts are mostly its error
  (InvertedDoublePendulum-v5, the same 1,750-transition model, two 100-step probes: horizon 15
  returned 933 and 791, horizon 40 returned 708 and 585);
- ``planner_config.beta`` (iCEM's noise colour): 0 (white) for an env known to terminate, else
  iCEM's 2 (red) -- balancing corrects at every step, a swing-up pumps slowly (same probes,
  horizon 15: beta 2 returned 530 and 361);
- ``population``: 100 for ``m <= 2``, else ``min(50 m, 200)`` -- the sampled plans must cover
  ``m`` action dims; ``iterations`` 3 and ``particles`` 5 (one per ensemble member), the tuned
  YAMLs' planner;
- ensemble: 5 x 3 x 128 for ``d >= 15``, else 5 x 3 x 64, minibatch 32 (the YAMLs' settings) --
  capacity for the larger MuJoCo states at a planning cost this 2-core machine can pay (PETS'
  4 x 200 costs ~10x per row);
- ``warm_start``: once the data hold 1,000 transitions, refits continue the last fit, for at
  most 150 gradient steps, and start from scratch only when the data have doubled since the
  last fit from scratch -- the cost of a refit is bounded, that of all fits from scratch
  together proportional to the final data. Below 1,000 transitions every refit is from scratch
  (cheap there): warm refits from the first fit on lost about half of the swing-up's return at
  600 steps (-1022 and -1069 with warm refits alone, -972 with the doubling restarts, against
  -540 with refits from scratch and the tuned -542);
- ``learning_starts``: half an episode of random steps, in [50, 200] (the swing-up's tuned 100:
  200 let one seed in three see the top too late; on ``Pendulum-v1``, whose episodes start
  anywhere on the circle, the same 100 cost about 60 % more at 600 steps than its entry's 200,
  ``results/auto/README.md``); ``refit_every`` 50 steps while the episodes
  are short (<= 200 steps), else 250 (a refit per quarter of a long episode).

MBPO takes the same ensemble and refit schedule (``model_train_freq``), 400 random steps, and
MBPO's rollout schedule (1 to 10 model steps between env steps 1,000 and 5,000, shorter for a
terminating env, whose model errors end branches early).

What the rules do not see: how hard the task is to model. The shipped pendulum YAMLs stay, and the
automatic settings are measured against them (``results/auto/README.md``; the MuJoCo runs in
``results/mujoco/README.md``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

#: Algorithms whose settings are derived here for envs without a YAML entry.
AUTO_ALGOS: frozenset[str] = frozenset({"pets", "mbpo"})


@dataclass(frozen=True)
class EnvFacts:
    """What an env says about itself."""

    obs_dim: int
    """d, the (flat) observation size."""
    act_dim: int
    """m, the action size."""
    dt: float
    """Control period in seconds (``env.unwrapped.dt``, else 1 / ``render_fps``, else 0.05)."""
    episode_steps: int | None
    """``max_episode_steps`` of its spec (None: unbounded)."""
    terminates: bool | None
    """Known to terminate (True), known not to (False), or not known (None)."""
    bounded_actions: bool
    """Whether the action box is finite."""


def env_facts(env: gym.Env | str) -> EnvFacts:
    """The facts of an env (made from its id if a string).

    Raises:
        ValueError: if the spaces are not a flat Box observation and a Box action.
    """
    made = gym.make(env) if isinstance(env, str) else env
    try:
        obs, act = made.observation_space, made.action_space
        if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1 or not isinstance(act, gym.spaces.Box):
            raise ValueError(f"automatic settings need a flat Box observation and a Box action, got {obs} "
                             f"and {act}")
        base = made.unwrapped
        dt = getattr(base, "dt", None)
        if dt is None:
            fps = base.metadata.get("render_fps")
            dt = 1.0 / float(fps) if fps else 0.05
        spec = made.spec
        return EnvFacts(int(obs.shape[0]), int(np.prod(act.shape)), float(dt),
                        None if spec is None else spec.max_episode_steps, _terminates(made),
                        bool(np.isfinite(act.low).all() and np.isfinite(act.high).all()))
    finally:
        if isinstance(env, str):
            made.close()


def _terminates(env: gym.Env) -> bool | None:
    from envs.gym_tasks import task_functions
    from mbrl_agents.models.termination import known_termination

    fns = task_functions(env)
    if fns is not None and fns.termination is not None:
        return fns.terminates
    return True if known_termination(env) is not None else None


def _ensemble(facts: EnvFacts) -> dict[str, Any]:
    width = 128 if facts.obs_dim >= 15 else 64
    return {"members": 5, "hidden": [width] * 3, "batch_size": 32, "epochs": 200, "patience": 20,
            "min_logvar_init": -15.0, "warm_start": True, "warm_steps": 150, "warm_after": 1000}


def _learning_starts(facts: EnvFacts) -> int:
    half = 200 if facts.episode_steps is None else facts.episode_steps // 2
    return int(np.clip(half, 50, 200))


def _refit_every(facts: EnvFacts) -> int:
    return 50 if facts.episode_steps is not None and facts.episode_steps <= 200 else 250


def auto_hyperparams(algo: str, env: gym.Env | str) -> dict[str, Any]:
    """Settings of ``algo`` (one of :data:`AUTO_ALGOS`) for ``env``, by the rules of this module.

    Returns:
        Plain data, as a YAML entry would hold, with ``auto_facts`` (the facts they came from) kept
        for the run's record under the key ``_auto`` (not a constructor argument; the trainer drops it).

    Raises:
        ValueError: for an algo without automatic settings, or unsupported spaces.
    """
    if algo not in AUTO_ALGOS:
        raise ValueError(f"no automatic settings for {algo!r}; they exist for "
                         f"{', '.join(sorted(AUTO_ALGOS))}")
    facts = env_facts(env)
    if algo == "pets":
        look_ahead = 0.75 if facts.terminates else 2.0
        horizon = int(np.clip(round(look_ahead / facts.dt), 10, 40))
        if facts.episode_steps is not None:
            horizon = min(horizon, facts.episode_steps)
        population = 100 if facts.act_dim <= 2 else min(50 * facts.act_dim, 200)
        out: dict[str, Any] = {"horizon": horizon, "population": population, "iterations": 3, "particles": 5,
                               "learning_starts": _learning_starts(facts), "refit_every": _refit_every(facts),
                               "ensemble": _ensemble(facts)}
        if facts.terminates:
            out["planner_config"] = {"beta": 0.0}
    else:
        end = 3000 if facts.terminates else 5000
        out = {"policy": "MlpPolicy", "learning_starts": 400, "gradient_steps": 20, "real_ratio": 0.05,
               "rollouts_per_step": 100, "rollout_length": [1000, end, 1, 10 if not facts.terminates else 5],
               "model_train_freq": _refit_every(facts), "model_retain_steps": 1000,
               "ensemble": _ensemble(facts)}
    out["_auto"] = asdict(facts)
    return out


__all__ = ["AUTO_ALGOS", "EnvFacts", "auto_hyperparams", "env_facts"]
