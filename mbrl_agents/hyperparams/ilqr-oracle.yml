# iLQR-MPC on the env's exact model. Horizon 50 (2.5 s) with 5 warm-started iterations per step: on
# the swing-up clearly better than horizon 30 / 1 iteration (results/oracle/README.md, History).
default:
  horizon: 50
  max_iterations: 5
mbrl/LinearQuadratic-v0:
  # LQ: iLQR is exact in one iteration; receding horizon 30 is within 1.8 % of the 100-step
  # finite-horizon optimum, which relaxes control near the episode end (no time in the obs)
  horizon: 30
  max_iterations: 1
