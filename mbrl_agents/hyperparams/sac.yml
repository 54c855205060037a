# SAC per env id. Pendulum-v1 is RL-Zoo's published entry (rl_zoo3 2.9.2, hyperparams/sac.yml);
# the lecture's swing-up starts from the same values. `default` serves every other env.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 1.0e-3
mbrl/PendulumSwingUp-v0: *pendulum
default:
  policy: MlpPolicy
