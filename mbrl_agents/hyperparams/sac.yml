# SAC per env id. Pendulum-v1 is RL-Zoo's published entry (rl_zoo3 2.9.2, hyperparams/sac.yml);
# the lecture's swing-up starts from the same values. `default` serves every other env.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 1.0e-3
mbrl/PendulumSwingUp-v0: *pendulum
# HalfCheetah: RL-Zoo's MuJoCo entry (HalfCheetah-v3/-v4: learning_starts 10000, SB3's defaults
# otherwise); the other MuJoCo tasks of issue 14 have no published SAC entry and use `default`.
HalfCheetah-v5:
  policy: MlpPolicy
  learning_starts: 10000
default:
  policy: MlpPolicy
