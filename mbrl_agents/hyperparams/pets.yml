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
  # learning_starts 100: SB3 first fits at the first multiple of refit_every above it, so 200 meant
  # 250 random steps; with them the eval at 600 steps returned -1075.6, -540.6, -661.2 (seeds 0-2),
  # with 150 random steps -541.8, -536.4, -535.3 (the iLQR agent showed the same)
  horizon: 40
  population: 150
  iterations: 3
  particles: 5
  learning_starts: 100
  refit_every: 50
