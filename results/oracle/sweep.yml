# The references of the normalised score (make headline): the oracles plan on the env's exact model
# (cem-oracle, ilqr-oracle) or, on the ball-paddling env, where no planner on an exact model juggles,
# are its hand-written juggler in the env's action mode (scripted-oracle); the random agent acts at
# random; nothing learns (budget 0), one evaluation of 5 episodes per seed (the CEM oracle on the
# slow cart-pole model: 1).
#   python scripts/compare.py run --config results/oracle/sweep.yml --out results/oracle
algos: [cem-oracle, ilqr-oracle, scripted-oracle, random]
envs: [Pendulum-v1, mbrl/PendulumSwingUp-v0, mbrl/CartPoleSwingUp-v0, mbrl/LinearQuadratic-v0,
       "mbrl/BallPaddle-v0@action_mode=torque", "mbrl/BallPaddle-v0@action_mode=joint_acc",
       "mbrl/BallPaddle-v0@action_mode=opspace_acc",
       "mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"]
seeds: [0, 1, 2]
total_timesteps: 0
skip:
  cem-oracle: &ball_paddle ["mbrl/BallPaddle-v0@action_mode=torque", "mbrl/BallPaddle-v0@action_mode=joint_acc",
                            "mbrl/BallPaddle-v0@action_mode=opspace_acc",
                            "mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"]
  ilqr-oracle: [mbrl/CartPoleSwingUp-v0, "mbrl/BallPaddle-v0@action_mode=torque",
                "mbrl/BallPaddle-v0@action_mode=joint_acc", "mbrl/BallPaddle-v0@action_mode=opspace_acc",
                "mbrl/BallPaddle-v0@action_mode=joint_acc,reward_type=sparse"]
  scripted-oracle: [Pendulum-v1, mbrl/PendulumSwingUp-v0, mbrl/CartPoleSwingUp-v0, mbrl/LinearQuadratic-v0]
eval_freq: 0
eval_episodes: 5
evaluations:
  cem-oracle: {mbrl/CartPoleSwingUp-v0: {eval_episodes: 1}}
