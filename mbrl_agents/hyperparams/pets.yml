# PETS: probabilistic ensemble (5 x 3 x 64) + TS-infinity (5 particles) + iCEM.
# 250 random steps (learning_starts 200, see below), then the ensemble is refitted every 50 steps
# (also within episodes). An env without an entry here gets the settings mbrl_agents.autoconfig
# derives from it (over `default`); `--algo pets-auto` uses those on every env.
Pendulum-v1: &pendulum_v1
  # the runs behind these settings: results/mbrl/README.md (they were `default` until the
  # automatic settings took that role)
  horizon: 30
  population: 100
  iterations: 3
  particles: 5
  learning_starts: 200
  refit_every: 50
default: *pendulum_v1
mbrl/PendulumSwingUp-v0:
  # The runs behind these settings: results/mbrl/README.md, History.
  horizon: 40  # the swing-up needs the look-ahead: with 30 even the true model falls short of score 0.9
  population: 150
  iterations: 3
  particles: 5
  # SB3 fits first at the first multiple of refit_every above learning_starts: 100 gives 150 random
  # steps; 200 gave 250, and a model that learned the top too late for one seed in three
  learning_starts: 100
  refit_every: 50
