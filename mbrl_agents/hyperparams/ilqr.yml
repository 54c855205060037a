# iLQR-MPC on the learned ensemble's mean.
default:
  horizon: 30
  max_iterations: 5
  learning_starts: 200
  refit_every: 50
