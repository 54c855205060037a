# Issue 15's study: every agent x every action mode x 3 seeds on mbrl/BallPaddle-v0, 10,000 env
# steps (SAC: 100,000, so that the table has SAC at 10,000 and at 100,000 from one run), an
# evaluation of 3 episodes every 1,000 steps. Runs are algo-major (every PETS run first); the
# runs already in results/ball_paddle are skipped (finished) or resumed (checkpointed):
#   python scripts/compare.py run --config results/ball_paddle/sweep.yml --out results/ball_paddle --jobs 2
# then `python scripts/compare.py report results/ball_paddle` (the variant table).
# The sparse reward (issue 15: "for the best agent") is PETS' alone; iLQR and MBPO run every action mode.
# TD3 and PPO (issue 16: every model-free baseline on every env of the headline) run the best action
# mode, joint_acc, for 100,000 steps like SAC.
algos: [pets, ilqr, mbpo, sac, td3, ppo]
envs:
  - mbrl/BallPaddle-v0@action_mode=joint_acc
  - mbrl/BallPaddle-v0@action_mode=opspace_acc
  - mbrl/BallPaddle-v0@action_mode=torque
  - mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse
seeds: [0, 1, 2]
total_timesteps: 10000
budgets:
  sac:
    mbrl/BallPaddle-v0@action_mode=joint_acc: 100000
    mbrl/BallPaddle-v0@action_mode=opspace_acc: 100000
    mbrl/BallPaddle-v0@action_mode=torque: 100000
  td3: {mbrl/BallPaddle-v0@action_mode=joint_acc: 100000}
  ppo: {mbrl/BallPaddle-v0@action_mode=joint_acc: 100000}
eval_freq: 1000
eval_episodes: 3
skip:
  ilqr: ["mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"]
  mbpo: ["mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"]
  sac: ["mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"]
  td3: &best_mode_only
    - mbrl/BallPaddle-v0@action_mode=opspace_acc
    - mbrl/BallPaddle-v0@action_mode=torque
    - "mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"
  ppo: *best_mode_only
