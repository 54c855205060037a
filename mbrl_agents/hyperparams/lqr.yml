# LQR on a least-squares linear model: exact on the LQ env after n + m + 1 transitions.
default:
  learning_starts: 100
  refit_every: 50
