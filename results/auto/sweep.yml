# PETS' automatic settings where a YAML entry exists (--algo pets-auto; make headline): the
# swing-up for 600 steps with 2 evaluation episodes every 300, Pendulum-v1 (not run yet) with 10
# every 200, as the PETS rows of results/mbrl.
#   python scripts/compare.py run --config results/auto/sweep.yml --out results/auto
algos: [pets-auto]
envs: [mbrl/PendulumSwingUp-v0, Pendulum-v1]
seeds: [0, 1, 2]
total_timesteps: 600
evaluations:
  "*":
    Pendulum-v1: {eval_freq: 200, eval_episodes: 10}
    mbrl/PendulumSwingUp-v0: {eval_freq: 300, eval_episodes: 2}
