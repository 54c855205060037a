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
default:
  policy: MlpPolicy
