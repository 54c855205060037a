# PILCO (mbrl_agents.PILCO): GP dynamics, moment matching, analytic policy gradients, L-BFGS.
# The search ends at max_evaluations (deterministic, reproducible runs); time_budget_s is only a cap.
# One evaluation (a trajectory and its gradient) took 0.7-1.8 s for the cart-pole's 30 steps at
# 40-150 GP points on the 2-core box of 2026-12-17, which was heavily shared that day; 150 of them
# are 2-5 minutes per episode there. See results/pilco/README.md.
# No `default` entry: an env without a shipped task needs its own cost (`task`), and the
# constructor's defaults are the fallback.
# restarts: 1 everywhere (the constructor's default): a fresh random policy is searched from only
# on the evaluations that the current policy's search leaves when it gets stuck. Without it the
# swing-up's seed 1 stayed in a saturated policy (u = -3 N m everywhere, expected cost 102.8 of
# 121 after every episode). Splitting every budget evenly between the two starts instead rescued
# that seed but cost the cart-pole's seed 1 its swing-up (-15.6 after 320 steps, threshold -14.0).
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
  restarts: 1
  gp: {max_points: 150, inducing_points: 100}
mbrl/PendulumSwingUp-v0:
  # Per-env settings, measured: the lecture's motor (3 N m < m g l) needs several swings. The tip
  # cost is twice as wide as PILCO's pendulum (1 m instead of 0.5 m). PILCO's trials (trial_steps)
  # of the horizon's length, 6 s, inside the env's 10 s episodes: 600 steps are 1 random and 4
  # optimised trials instead of 1 and 2. Probes on seed 0 (results/pilco/README.md, History): with
  # H = 80 (4 s) and 80-step trials the policy swung up by 4 s and fell at the horizon's end
  # (-1180 at 480 steps); H = 120 holds the pendulum up for longer. These settings, 3 seeds, with
  # the code of 2026-12-18: the 0.9 score at 400, 600 and 400 steps (seed 1 through a restart).
  # Since commit f87721c (the batched start mixture) the same settings reach it in 1 of 5 seeds
  # (results/pilco/README.md, History of 2026-12-25). Its moment functions agree with the old ones
  # to rounding, so the search's sensitivity to rounding is the likeliest cause (not proven).
  horizon: 120
  trial_steps: 120
  controller: rbf
  n_basis: 50
  n_random: 1
  max_evaluations: 100
  time_budget_s: 600.0
  restarts: 1
  task: {cost_width: 1.0}
  gp: {max_points: 200, inducing_points: 100}
Pendulum-v1:
  # Per-env settings, measured (results/pilco/README.md, History): the search is for Pendulum-v1's
  # own starts (theta ~ U(-pi, pi), theta_dot ~ U(-1, 1)), which the task (agents/pilco.py) gives as
  # a mixture of 8 Gaussians, one per 45-degree arc, with the box's mean and covariance; over 60
  # steps (3 s) in trials of the horizon's length, PILCO's, as on the swing-up: 600 steps are 1
  # random and 9 optimised trials. 5 seeds: -220.9, -212.9, -174.1, -165.6, -128.5 at 600 steps (-200).
  # Searched from the start hanging down instead (std 0.1): -445.0, -232.1, -177.1; the first entry
  # (30 steps, 200-step episodes, the data's first states as p(x0)): -1,445 to -1,457.
  horizon: 60
  trial_steps: 60
  controller: rbf
  n_basis: 30
  n_random: 1
  max_evaluations: 100
  time_budget_s: 300.0
  restarts: 1
  gp: {max_points: 200, inducing_points: 100}
