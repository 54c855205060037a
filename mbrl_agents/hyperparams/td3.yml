# TD3 per env id. Pendulum-v1 is RL-Zoo's published entry (rl_zoo3 2.9.2, hyperparams/td3.yml),
# with `policy_kwargs: "dict(net_arch=[400, 300])"` written as data instead of code.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: MlpPolicy
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  noise_type: normal
  noise_std: 0.1
  gradient_steps: 1
  train_freq: 1
  learning_rate: 1.0e-3
  policy_kwargs:
    net_arch: [400, 300]
mbrl/PendulumSwingUp-v0: *pendulum
default:
  policy: MlpPolicy
