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
# HalfCheetah: RL-Zoo's MuJoCo entry (HalfCheetah-v4, rl_zoo3 2.9.2); the other MuJoCo tasks of
# issue 14 have no published TD3 entry and use `default` (SB3's defaults).
HalfCheetah-v5:
  n_timesteps: 1000000
  policy: MlpPolicy
  learning_starts: 10000
  noise_type: normal
  noise_std: 0.1
  train_freq: 1
  gradient_steps: 1
  learning_rate: 1.0e-3
  batch_size: 256
  policy_kwargs:
    net_arch: [400, 300]
default:
  policy: MlpPolicy
