# PILCO with the shipped hyperparams/pilco.yml (make headline): the cart-pole for 320 steps (an
# evaluation of 5 episodes every 40), the swing-up for 600 (3 every 200), Pendulum-v1 for 600
# (10 every 200, as PETS and iLQR in results/mbrl).
#   python scripts/compare.py run --config results/pilco/sweep.yml --out results/pilco
algos: [pilco]
envs: [mbrl/CartPoleSwingUp-v0, mbrl/PendulumSwingUp-v0, Pendulum-v1]
seeds: [0, 1, 2]
extra_seeds: {pilco: [3, 4]}  # run so far on Pendulum-v1 only (its mixture start, 2026-12-22)
budgets:
  pilco: {mbrl/CartPoleSwingUp-v0: 320, mbrl/PendulumSwingUp-v0: 600, Pendulum-v1: 600}
evaluations:
  pilco:
    mbrl/CartPoleSwingUp-v0: {eval_freq: 40, eval_episodes: 5}
    mbrl/PendulumSwingUp-v0: {eval_freq: 200, eval_episodes: 3}
    Pendulum-v1: {eval_freq: 200, eval_episodes: 10}
