# MBPO: SAC (rl-zoo's Pendulum learning rate, 2 x 128 nets) trained with 20 updates per env step on
# 5 % real and 95 % model transitions. Model: an ensemble of 5 x 3 x 128 SiLU nets, refit (from
# scratch, early-stopped) every 250 steps. Branching: 100 rollouts per env step, their length
# growing linearly from 1 to 10 model steps between env steps 400 and 2,000 (MBPO's rollout
# schedule; the pendulum models are accurate enough for 10-step branches, which learned the swing-up
# much faster than 400 one-step rollouts: results/mbpo/README.md, History).
# Measured with scripts/compare.py (results/mbpo/, 3 seeds, 4,000 steps); see its README.
mbrl/PendulumSwingUp-v0: &pendulum
  n_timesteps: 4000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  policy_kwargs:
    net_arch: [128, 128]
  learning_starts: 400
  gradient_steps: 20
  batch_size: 256
  real_ratio: 0.05
  rollouts_per_step: 100
  rollout_length: [400, 2000, 1, 10]
  model_train_freq: 250
  model_retain_steps: 500
  ensemble:  # every setting that matters pinned here, not left to DEFAULT_ENSEMBLE (PETS' own)
    members: 5
    hidden: [128, 128, 128]
    batch_size: 32
    epochs: 100
    patience: 20
    min_logvar_init: -15.0
Pendulum-v1: *pendulum
default:
  policy: MlpPolicy
# mbrl/BallPaddle-v0, every action mode (issue 15's study compares the modes, not per-mode tuning):
# the world model of PETS' entry (structure ball_paddle: the ball as known physics, the ensemble
# learns the arm; 5 x 3 x 128, warm-started refits every 250 steps) under SAC's default learner
# (3e-4, 2 x 256). Branches grow from 1 to 10 model steps between env steps 1,000 and 5,000: the
# pendulum's schedule stretched to the 10,000-step budget (10 steps = 0.2 s, under half a flight).
mbrl/BallPaddle-v0: &ball_paddle
  policy: MlpPolicy
  learning_starts: 200
  gradient_steps: 20
  batch_size: 256
  real_ratio: 0.05
  rollouts_per_step: 100
  rollout_length: [1000, 5000, 1, 10]
  model_train_freq: 250
  model_retain_steps: 500
  structure: ball_paddle
  ensemble:
    members: 5
    hidden: [128, 128, 128]
    batch_size: 32
    epochs: 200
    patience: 20
    min_logvar_init: -15.0
    warm_start: true
    warm_steps: 150
    warm_after: 1000
mbrl/BallPaddle-v0@action_mode=torque: *ball_paddle
mbrl/BallPaddle-v0@action_mode=joint_acc: *ball_paddle
mbrl/BallPaddle-v0@action_mode=opspace_acc: *ball_paddle
