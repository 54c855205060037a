# PETS: probabilistic ensemble (5 x 3 x 64) + TS-infinity (5 particles) + iCEM.
# 250 random steps (learning_starts 200, see below), then the ensemble is refitted every 50 steps
# (also within episodes). An env without an entry here gets the settings mbrl_agents.autoconfig
# derives from it (over `default`); `--algo pets-auto` uses those on every env.
Pendulum-v1: &pendulum_v1
  # the runs behind these settings: results/mbrl/README.md (they were `default` until the
  # automatic settings took that role)
  horizon: 30
  population: 100
  iterations: 3
  particles: 5
  learning_starts: 200
  refit_every: 50
default: *pendulum_v1
mbrl/PendulumSwingUp-v0:
  # The runs behind these settings: results/mbrl/README.md, History.
  horizon: 40  # the swing-up needs the look-ahead: with 30 even the true model falls short of score 0.9
  population: 150
  iterations: 3
  particles: 5
  # SB3 fits first at the first multiple of refit_every above learning_starts: 100 gives 150 random
  # steps; 200 gave 250, and a model that learned the top too late for one seed in three
  learning_starts: 100
  refit_every: 50
# mbrl/BallPaddle-v0, one entry per action mode (an entry `ID@key=value` is used when the env is
# made with those arguments; the plain id is the default torque mode). The ball is known physics
# (structure ball_paddle: flight, contacts with identified restitution, contact time and friction;
# envs/ball_paddle_model.py) and the ensemble learns only the arm: the plain black-box ensemble
# predicted the ball's velocity after a contact with an error of 2-5x the spread of its one-step
# change (bench section ball_paddle_agents). Horizon 25 steps = 0.5 s, one flight to the 0.30 m
# apex; otherwise the automatic settings for a 21-D, 3-D-action terminating task (5 x 3 x 128
# ensemble, warm-started refits every 250 steps). The three modes share these settings on purpose:
# the action-mode study (results/ball_paddle/) compares the modes, not per-mode tuning.
# The arm's hidden layers in bfloat16 (`ensemble: {planning_dtype: bfloat16}`) cut a decision from
# 93.6 to 74.1 ms (make bench of 2026-12-24) and juggled at least as well in the two seeds it ran
# (13.3 and 14.0 bounces per episode at 10,000 steps against float32's 8.3-12.3;
# results/ball_paddle/planner_size/, History); the study's runs are float32, so the entry stays
# float32 until the study is re-run with it. The fastest planner that juggles: bfloat16 with 2 iCEM
# iterations and population 80 (`--hyperparams iterations=2 population=80
# ensemble.planning_dtype=bfloat16`): 1.36x Pendulum-v1's decision (the issue's target 5/3; this
# entry 2.79x; make bench of 2026-12-25), the criterion in 3/3 seeds within 10,000 steps and 6.3-14.0
# bounces per episode at 10,000 (joint_acc; results/ball_paddle/README.md, History).
mbrl/BallPaddle-v0: &ball_paddle
  structure: ball_paddle
  horizon: 25
  population: 100
  iterations: 3
  particles: 5
  planner_config:
    beta: 0.0
  learning_starts: 200
  refit_every: 250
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
# Reacher-v5: a per-env setting (the automatic ones otherwise). Its reward charges ||a||^2 at full
# weight (1) beside the fingertip's distance, so the planner's sampling noise in the executed
# actions costs more than a slow reach. iCEM on MuJoCo's exact dynamics (scripts/exact_mpc.py
# --env Reacher-v5; results/mujoco/reacher_exact_mpc.json, mean of 3 episodes): the automatic
# horizon 40 with init_std 0.5 (of the half-width) returned -9.9; horizon 15 with 0.5 -6.3, with
# 0.25 -4.3 (the elites' mean executed), 0.1 -4.0 (-3.9 with the mean) and 0.05 -4.0; horizons 10
# and 40 at 0.1, -6.0 and -4.2; a 3x larger planner (300 x 5) at 0.1, -3.7. So: horizon 15
# (0.3 s) and init_std 0.1, iCEM's best sample executed as everywhere else.
Reacher-v5:
  horizon: 15
  population: 100
  iterations: 3
  particles: 5
  planner_config:
    init_std: 0.1
  learning_starts: 50
  refit_every: 50
  ensemble:
    members: 5
    hidden: [64, 64, 64]
    batch_size: 32
    epochs: 200
    patience: 20
    min_logvar_init: -15.0
    warm_start: true
    warm_steps: 150
    warm_after: 1000
