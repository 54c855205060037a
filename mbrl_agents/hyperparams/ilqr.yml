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
