# PPO per env id. Pendulum-v1 is RL-Zoo's published entry (rl_zoo3 2.9.2, hyperparams/ppo.yml).
Pendulum-v1: &pendulum
  n_envs: 4
  n_timesteps: 100000
  policy: MlpPolicy
  n_steps: 1024
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: 1.0e-3
  clip_range: 0.2
  use_sde: true
  sde_sample_freq: 4
mbrl/PendulumSwingUp-v0: *pendulum
# MuJoCo: RL-Zoo's tuned entries for HalfCheetah-v4, InvertedDoublePendulum-v2 and Reacher-v2
# (rl_zoo3 2.9.2), used for the v5 tasks of the same bodies; `normalize` wraps the training env in
# SB3's VecNormalize (observations and discounted returns; evaluations see the training statistics
# and the raw rewards), as RL-Zoo does. Pusher has no entry and uses `default`. IDP's batch_size
# 512 exceeds its 128-step rollout: SB3 warns and trains on the whole rollout, as under RL-Zoo.
HalfCheetah-v5:
  normalize: true
  n_envs: 1
  policy: MlpPolicy
  n_timesteps: 1000000
  batch_size: 64
  n_steps: 512
  gamma: 0.98
  learning_rate: 2.0633e-05
  ent_coef: 0.000401762
  clip_range: 0.1
  n_epochs: 20
  gae_lambda: 0.92
  max_grad_norm: 0.8
  vf_coef: 0.58096
  policy_kwargs:
    log_std_init: -2
    ortho_init: false
    activation_fn: relu
    net_arch: {pi: [256, 256], vf: [256, 256]}
InvertedDoublePendulum-v5:
  normalize: true
  n_envs: 1
  policy: MlpPolicy
  n_timesteps: 1000000
  batch_size: 512
  n_steps: 128
  gamma: 0.98
  learning_rate: 0.000155454
  ent_coef: 1.05057e-06
  clip_range: 0.4
  n_epochs: 10
  gae_lambda: 0.8
  max_grad_norm: 0.5
  vf_coef: 0.695929
Reacher-v5:
  normalize: true
  n_envs: 1
  policy: MlpPolicy
  n_timesteps: 1000000
  batch_size: 32
  n_steps: 512
  gamma: 0.9
  learning_rate: 0.000104019
  ent_coef: 7.52585e-08
  clip_range: 0.3
  n_epochs: 5
  gae_lambda: 1.0
  max_grad_norm: 0.9
  vf_coef: 0.950368
default:
  policy: MlpPolicy
