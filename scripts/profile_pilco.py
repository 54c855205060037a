"""Where a PILCO policy evaluation spends its time: one moment-matched trajectory and its gradient.

Builds the agent with an env's shipped settings (``hyperparams/pilco.yml``), collects its random
episodes (``n_random`` of them; the GP is fitted when the last one ends, and the policy search
then is cut to one evaluation: the timing needs a fitted GP, not an optimised policy) and times the
evaluation that L-BFGS repeats (the trajectory's expected cost and ``backward()``), forward alone
and with the gradient; ``--profile`` adds torch's operator table and cProfile's function table.

    OMP_NUM_THREADS=1 python scripts/profile_pilco.py --env mbrl/PendulumSwingUp-v0 --profile
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
from collections.abc import Callable

import gymnasium as gym
import torch

import envs  # noqa: F401  (registers the mbrl/ envs)
from mbrl_agents.agents.base import buffer_transitions
from mbrl_agents.agents.pilco import PILCO
from mbrl_agents.algos import default_hyperparams, get_algo
from mbrl_agents.bench.harness import median_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--env", default="mbrl/PendulumSwingUp-v0")
    parser.add_argument("--random-episodes", type=int, default=2, help="episodes of data for the GP")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    shipped = default_hyperparams(get_algo("pilco"), args.env)
    settings = {k: v for k, v in shipped.items() if k != "n_timesteps"}
    settings.update(n_random=args.random_episodes, max_evaluations=1)
    agent = PILCO(args.env, seed=0, **settings)
    episode = agent.trial_steps or gym.spec(args.env).max_episode_steps
    assert episode is not None, f"{args.env} has no episode length; PILCO learns from episodes"
    steps = args.random_episodes * episode
    agent.learn(steps)  # the random episodes; the GP is fitted on all of them at the last one's end
    assert agent.replay_buffer is not None
    policy = agent.policy
    data = buffer_transitions(agent.replay_buffer, agent.action_space)  # type: ignore[arg-type]
    starts = agent._buffer_starts(len(data))
    mu0, S0, w0 = policy.start_distribution(data, starts)

    def forward() -> None:
        with torch.no_grad():
            policy.trajectory_cost(mu0, S0, w0)

    def with_gradient() -> None:
        for p in policy.controller.parameters():
            p.grad = None
        costs, _ = policy.trajectory_cost(mu0, S0, w0)
        costs[1:].sum().backward()

    support = policy.dynamics.posterior().inputs.shape
    print(f"{args.env}: H = {policy.horizon}, GP support {tuple(support)}, {len(data)} transitions, 1 thread")
    timings: dict[str, Callable[[], None]] = {"forward": forward, "forward + gradient": with_gradient}
    for name, fn in timings.items():
        ms = 1e3 * median_time(fn, args.repeats)
        print(f"{name}: {ms:.0f} ms per trajectory, {ms / policy.horizon:.2f} ms per step")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            with_gradient()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
        profiler = cProfile.Profile()
        profiler.runcall(with_gradient)
        out = io.StringIO()
        pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(15)
        print(out.getvalue())


if __name__ == "__main__":
    main()
