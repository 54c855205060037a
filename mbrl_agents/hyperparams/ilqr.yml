# iLQR-MPC on the learned ensemble's mean (5 x 3 x 64), refit every 50 steps (also within episodes).
# Plans without a warm start (episode starts, the first decision after each refit) are multi-start
# solves: 6 initial sequences (mid action, both bounds, 3 seeded random ones, plus the pre-refit
# plan), 3 iterations, the cheapest kept. Note that SB3 fits first at the first multiple of
# refit_every strictly above learning_starts: learning_starts 200 gives 250 random steps, 100 gives 150.
default:
  horizon: 40
  max_iterations: 3
  replan_every: 2
  multi_start: 6
  multi_start_iterations: 3
  learning_starts: 200
  refit_every: 50
mbrl/PendulumSwingUp-v0:
  # Tuned for a normalised score >= 0.9 (-645.8) after 600 env steps. With the old settings
  # (horizon 40, 3 iterations, re-plan every 2, learning_starts 200) diagnostic runs returned
  # -1192, -595, -1102 at 600 steps (seeds 0-2). Planning was not the limit -- the same planner on
  # the true model returns -526, and from the hanging state it reaches the learned model's best
  # plan from zeros -- the model was: fitted first at step 250, it had seen the top only briefly by
  # its last fit at 550 (one-step errors near upright of 0.03 in sin(phi)), so the eval swung up,
  # overshot or fell back, and spun. Fitting first at step 150 (learning_starts 100) gives 450
  # planned steps instead of 350 and the model sees the top before the last episode: compare.py,
  # 2 eval episodes, returned -532.6, -532.1, -601.5 at 600 steps (seeds 0-2, earlier planner code);
  # diagnostic runs of seeds 0-5 all between -527 and -542. One warm-started iteration per step
  # (one Newton step per sample) scores a little below 3 iterations every 2 steps (single start, seeds
  # 0-2: -542, -544, -539 against -531, -526, -528) at a third of the time per re-plan (about
  # 22 against 60 ms under load, a quarter less on average, no spikes); 1 iteration every 2
  # steps halves the time again but failed seeds 3 and 4 (-1125, -791).
  # Horizon 40 is needed: 30 returns -630 to -660 even on the true model. The multi-start moved
  # the diagnostic runs of seeds 0-5 from -542, -544, -539, -533, -540, -541 (a single start from
  # zeros, same settings otherwise) to -529, -529, -527, -542, -537, -535, and seed 0 at 400 steps
  # from -1014 to -667: a small gain; the data schedule is what made the difference.
  # Re-measured after the planner's speed-ups (float32 network inside the float64 plan, forward-
  # mode Jacobians): -531.2, -529.5, -547.8 at 600 steps (seeds 0-2; results/mbrl). Real-time iteration
  # (real_time: true: linearise around the previous plan, shifted, skipping one rollout, 6.2 against
  # 8.2 ms per decision) returned -598.3, -530.9, -652.9: seed 2 just below the 0.9 score, so
  # it stays off (a first version that overwrote the nominal's first state with the observation:
  # -596.8, -529.8, -655.6). On the exact model both give the same returns (the predicted states
  # are the real ones there); with a learned model the shifted plan carries its one-step errors:
  # evaluated with the models of seeds 0 and 2 after 450 steps (4 episodes each), the default
  # returned -1057 (one episode in four swung up: -539) and -732, real-time iteration -1185 and -734.
  horizon: 40
  max_iterations: 1
  replan_every: 1
  multi_start: 6
  multi_start_iterations: 3
  real_time: false
  learning_starts: 100
  refit_every: 50
