# PETS: probabilistic ensemble + TS-infinity + iCEM. Settings are measured in
# scripts/compare.py runs (results/mbrl/); see the README's results table.
default:
  horizon: 30
  population: 300
  iterations: 3
  particles: 5
  learning_starts: 200
  refit_every: 50
