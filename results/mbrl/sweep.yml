# PETS, iLQR-MPC and LQR with the shipped settings (make headline). Pendulum-v1's evaluations
# take 10 episodes (where its episodes start matters much, see the README), the swing-up's 2 (its
# start is nearly deterministic). LQR's episodes are the CLI's default 5 (its command was not
# recorded with its runs).
#   python scripts/compare.py run --config results/mbrl/sweep.yml --out results/mbrl
algos: [pets, ilqr, lqr]
envs: [Pendulum-v1, mbrl/PendulumSwingUp-v0, mbrl/LinearQuadratic-v0]
# 5 seeds (issue 16: "5 seeds wherever the budget allows": these runs took 3-433 s each here)
seeds: [0, 1, 2, 3, 4]
total_timesteps: 600
budgets:
  lqr: {mbrl/LinearQuadratic-v0: 200}
skip:
  pets: [mbrl/LinearQuadratic-v0]
  ilqr: [mbrl/LinearQuadratic-v0]
  lqr: [Pendulum-v1, mbrl/PendulumSwingUp-v0]  # LQR where the system is linear
evaluations:
  "*":
    Pendulum-v1: {eval_freq: 200, eval_episodes: 10}
    mbrl/PendulumSwingUp-v0: {eval_freq: 300, eval_episodes: 2}
    mbrl/LinearQuadratic-v0: {eval_freq: 50, eval_episodes: 5}
  ilqr:
    mbrl/PendulumSwingUp-v0: {eval_freq: 200}
