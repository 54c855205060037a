# CEM-MPC on the env's exact model (population 500, 50 elites, 5 warm-started iterations).
default:
  horizon: 40
  population: 500
  num_elites: 50
  iterations: 5
  init_std: 0.7
