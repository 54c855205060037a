# Issue 14's Gymnasium MuJoCo tasks (make headline): the model-based agents with the automatic
# settings (Reacher: its pets.yml entry; pets-auto: the automatic ones) for 5,000 steps on IDP and
# Reacher and 10,000 on Pusher and HalfCheetah, an evaluation every 1,000 (2 episodes on IDP, 3 on
# Pusher, 5 on Reacher; on HalfCheetah one 1,000-step episode every 2,500, since a planner's
# evaluation there costs as many decisions as training does); SAC, TD3 and PPO for 50,000 with 5
# every 2,500. Run so far: see results/mujoco/README.md.
#   python scripts/compare.py run --config results/mujoco/sweep.yml --out results/mujoco
algos: [pets, mbpo, pets-auto, sac, td3, ppo]
envs: [InvertedDoublePendulum-v5, Reacher-v5, Pusher-v5, HalfCheetah-v5]
seeds: [0, 1, 2]
extra_seeds: {ppo: [3, 4], sac: [3, 4]}  # PPO's runs take minutes, SAC's 15-25: 5 seeds
total_timesteps: 50000
budgets:
  pets: {InvertedDoublePendulum-v5: 5000, Reacher-v5: 5000, Pusher-v5: 10000, HalfCheetah-v5: 10000}
  mbpo: {InvertedDoublePendulum-v5: 5000, Reacher-v5: 5000, Pusher-v5: 10000, HalfCheetah-v5: 10000}
  pets-auto: {Reacher-v5: 5000}
skip:
  pets-auto: [InvertedDoublePendulum-v5, Pusher-v5, HalfCheetah-v5]  # pets there is pets-auto
eval_freq: 2500
eval_episodes: 5
evaluations:
  "*":
    InvertedDoublePendulum-v5: {eval_freq: 1000, eval_episodes: 2}
    Reacher-v5: {eval_freq: 1000}
    Pusher-v5: {eval_freq: 1000, eval_episodes: 3}
    HalfCheetah-v5: {eval_freq: 2500, eval_episodes: 1}
  sac: &model_free
    InvertedDoublePendulum-v5: {eval_freq: 2500, eval_episodes: 5}
    Reacher-v5: {eval_freq: 2500}
    Pusher-v5: {eval_freq: 2500}
    HalfCheetah-v5: {eval_freq: 2500}
  td3: *model_free
  ppo: *model_free
