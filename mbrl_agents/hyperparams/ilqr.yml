# iLQR-MPC on the learned ensemble's mean (5 x 3 x 64), 200 random steps, refit every 50.
default:
  horizon: 40
  max_iterations: 3
  replan_every: 2
  learning_starts: 200
  refit_every: 50
