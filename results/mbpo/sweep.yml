# MBPO (SB3's SAC on 95 % model data) with the shipped settings (make headline): the swing-up for
# 4,000 steps, Pendulum-v1 for 2,000; an evaluation of 5 episodes every 500 steps.
#   python scripts/compare.py run --config results/mbpo/sweep.yml --out results/mbpo
algos: [mbpo]
envs: [Pendulum-v1, mbrl/PendulumSwingUp-v0]
seeds: [0, 1, 2]
budgets:
  mbpo: {Pendulum-v1: 2000, mbrl/PendulumSwingUp-v0: 4000}
eval_freq: 500
eval_episodes: 5
