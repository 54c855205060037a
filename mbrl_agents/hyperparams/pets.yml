# PETS: probabilistic ensemble (5 x 3 x 64) + TS-infinity (5 particles) + iCEM.
# 200 random steps, then the ensemble is refitted every 50 steps (also within episodes).
default:
  horizon: 30
  population: 100
  iterations: 3
  particles: 5
  learning_starts: 200
  refit_every: 50
mbrl/PendulumSwingUp-v0:
  # the swing-up needs a longer look-ahead: iCEM on the true model returns -644 with horizon 30
  # (score 0.9 needs -646) and -532 with horizon 40 (population 200, 3 iterations)
  horizon: 40
  population: 150
  iterations: 3
  particles: 5
  learning_starts: 200
  refit_every: 50
