# The references of the normalised score (make headline): the oracles plan on the env's exact model,
# the random agent acts at random; nothing learns (budget 0), one evaluation of 5 episodes per seed
# (the CEM oracle on the slow cart-pole model: 1).
#   python scripts/compare.py run --config results/oracle/sweep.yml --out results/oracle
algos: [cem-oracle, ilqr-oracle, random]
envs: [Pendulum-v1, mbrl/PendulumSwingUp-v0, mbrl/CartPoleSwingUp-v0, mbrl/LinearQuadratic-v0]
seeds: [0, 1, 2]
total_timesteps: 0
skip:
  ilqr-oracle: [mbrl/CartPoleSwingUp-v0]
eval_freq: 0
eval_episodes: 5
evaluations:
  cem-oracle: {mbrl/CartPoleSwingUp-v0: {eval_episodes: 1}}
