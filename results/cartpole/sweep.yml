# The cart-pole swing-up beside PILCO (results/pilco; make headline): PETS and iLQR-MPC with the
# automatic settings for 400 steps (an evaluation of 5 episodes every 40), SAC and TD3 with SB3's
# defaults for 20,000 steps and PPO for 100,000 (5 every 500), MBPO for 4,000 (5 every 500).
# Run so far: PETS seeds 0-2, SAC seed 0 (results/cartpole/README.md).
#   python scripts/compare.py run --config results/cartpole/sweep.yml --out results/cartpole
algos: [pets, sac, ilqr, mbpo, td3, ppo]
envs: [mbrl/CartPoleSwingUp-v0]
seeds: [0, 1, 2]
extra_seeds: {ilqr: [3, 4], ppo: [3, 4], td3: [3, 4], pets: [3, 4], sac: [3, 4]}  # 5 seeds where a run takes minutes
total_timesteps: 20000
budgets:
  pets: {mbrl/CartPoleSwingUp-v0: 400}
  ilqr: {mbrl/CartPoleSwingUp-v0: 400}
  mbpo: {mbrl/CartPoleSwingUp-v0: 4000}
  ppo: {mbrl/CartPoleSwingUp-v0: 100000}
eval_freq: 500
eval_episodes: 5
evaluations:
  pets: {mbrl/CartPoleSwingUp-v0: {eval_freq: 40}}
  ilqr: {mbrl/CartPoleSwingUp-v0: {eval_freq: 40}}
