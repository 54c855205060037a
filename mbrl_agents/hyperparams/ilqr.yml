# iLQR-MPC on the learned ensemble's mean (5 x 3 x 64), refit every 50 steps (also within episodes).
# Plans without a warm start (episode starts, the first decision after each refit) are multi-start
# solves: 6 initial sequences (mid action, both bounds, 3 seeded random ones, plus the pre-refit
# plan), 3 iterations, the cheapest kept. Note that SB3 fits first at the first multiple of
# refit_every strictly above learning_starts: learning_starts 200 gives 250 random steps, 100 gives 150.
default:
  horizon: 40
  max_iterations: 3
  replan_every: 2
  multi_start: 6
  multi_start_iterations: 3
  learning_starts: 200
  refit_every: 50
mbrl/PendulumSwingUp-v0:
  # Tuned for a normalised score >= 0.9 (-645.8) after 600 env steps. What limited it was the model,
  # not the planner. The runs behind each setting: results/mbrl/README.md, History.
  horizon: 40  # 30 falls short of the 0.9 score even on the true model
  max_iterations: 1  # one warm-started Newton step per step: a little below 3 every 2, a third of the time
  replan_every: 1  # one iteration every 2 steps failed 2 of 6 seeds
  multi_start: 6  # a small gain over a single start from zeros
  multi_start_iterations: 3
  real_time: false  # lower returns with a learned model: the shifted plan carries its one-step errors
  learning_starts: 100  # first fit at step 150, not 250: the model sees the top before the last episode
  refit_every: 50
# mbrl/BallPaddle-v0 (every action mode; the modes share these settings, as in pets.yml): PETS'
# structured world model (the ball as known physics, envs/ball_paddle_model.py; the arm learned by a
# 5 x 3 x 128 ensemble, warm-started refits every 250 steps) and its horizon of 25 steps (one
# flight to the apex). The dense reward's Gaussian bumps are concave away from their peaks, so
# the exact cost Hessian drove Q_uu indefinite and the gains overflowed backwards in time:
# scripts/ilqr_plan_quality.py (results/ball_paddle/plan_quality_ilqr.md; joint_acc, one model
# after 260 training steps, 60 closed-loop decisions) counts 0/60 plans better than their start
# with the exact Hessian (15/60 with the termination default mu_init 1e-6), with NumPy overflow
# warnings; `convexify` (its PSD part) 57/60, and 59/60 with two iterations at 1.4x the time.
# So: one warm-started iteration per step, real-time iteration (no re-simulation first).
mbrl/BallPaddle-v0: &ball_paddle
  structure: ball_paddle
  horizon: 25
  max_iterations: 1
  replan_every: 1
  real_time: true
  multi_start: 6
  multi_start_iterations: 3
  ilqr_config:
    convexify: true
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
