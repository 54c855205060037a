# PILCO (mbrl_agents.PILCO): GP dynamics, moment matching, analytic policy gradients, L-BFGS.
# The search ends at max_evaluations (deterministic, reproducible runs); time_budget_s is only a cap.
# One evaluation (a trajectory and its gradient) took 0.7-1.8 s for the cart-pole's 30 steps at
# 40-150 GP points on the 2-core box of 2026-12-17, which was heavily shared that day; 150 of them
# are 2-5 minutes per episode there. See results/pilco/README.md.
# No `default` entry: an env without a shipped task needs its own cost (`task`), and the
# constructor's defaults are the fallback.
mbrl/CartPoleSwingUp-v0:
  # pilco-matlab's cartPole settings (dt = 0.1, one random episode, RBF policy), with a horizon of
  # 3 s instead of its 4 s (a quarter less per evaluation; the swing-up itself takes under 2 s),
  # 50 instead of 100 RBF centres, and 150 evaluations per episode (pilco-matlab: 150 line searches).
  # The first run with 60 evaluations and H = 40 did not swing up in 320 steps (seed 0: -39.7).
  horizon: 30
  controller: rbf
  n_basis: 50
  n_random: 1
  max_evaluations: 150
  time_budget_s: 300.0
  restarts: 0
  gp: {max_points: 150, inducing_points: 100}
mbrl/PendulumSwingUp-v0:
  # Per-env settings, measured: the lecture's motor (3 N m < m g l) needs several swings, so the
  # horizon is 4 s (80 steps of 0.05 s) and the tip cost is twice as wide as PILCO's pendulum (1 m
  # instead of 0.5 m). With H = 50 and width 0.5 the expected cost stayed at 1.00 per step (no
  # gradient from the hanging start: exp(-2^2 / (2 0.5^2)) = 3e-4) and seed 0 ended at -1405.
  horizon: 80
  controller: rbf
  n_basis: 50
  n_random: 1
  max_evaluations: 100
  time_budget_s: 600.0
  restarts: 0
  task: {cost_width: 1.0}
  gp: {max_points: 200, inducing_points: 100}
Pendulum-v1:
  horizon: 30
  controller: rbf
  n_basis: 30
  n_random: 1
  max_evaluations: 100
  time_budget_s: 300.0
  restarts: 0
  gp: {max_points: 200, inducing_points: 100}
