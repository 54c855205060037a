# The model-free baselines of the headline (make headline): SB3's SAC and TD3 with RL-Zoo's
# Pendulum-v1 entry on both pendulums for 20,000 steps, PPO with its entry for 100,000 (SB3
# completes the last rollout: 102,400); an evaluation of 5 deterministic episodes every 500 steps.
#   python scripts/compare.py run --config results/baselines/sweep.yml --out results/baselines
algos: [sac, td3, ppo]
envs: [Pendulum-v1, mbrl/PendulumSwingUp-v0]
seeds: [0, 1, 2]
extra_seeds: {td3: [3, 4], ppo: [3, 4]}  # 5 seeds where a run takes minutes
total_timesteps: 20000
budgets:
  ppo: {Pendulum-v1: 100000, mbrl/PendulumSwingUp-v0: 100000}
eval_freq: 500
eval_episodes: 5
