# rodyn mpc: closed-loop model-predictive control in Meta-World (rodyn_ros/control/mpc.py, docs/mbrl.md "MPC").
# Every variant shares the planner and its budget; only the model that scores the plans differs.
tasks: [push, drawer-open]   # Meta-World tasks the default world model was trained on
variants: [oracle, world_model, random]   # oracle: the real simulator scores the plans (the planner's ceiling);
                             #   world_model: WorldModel.score's reward head; random: a random plan, no model
layouts: 20                  # held-out layouts per task and variant
seed_base: 2000              # layout seeds 2 (seed_base x 100000 + i) + 1 (disjoint from the training layouts of
                             #   seed 1 and from the imitation experiment's seed_base 1000)
max_frames: 40               # 20 Hz frames per episode at most (the scripted demos succeed within ~25)
replan: 2                    # frames of each plan executed before planning again
planner:
  horizon: 8                 # frames per plan (at most the world model's max_future_frames)
  population: 16             # candidate plans scored per CEM iteration
  elites: 4                  # best candidates the sampling Gaussian is refitted to
  iterations: 2              # CEM iterations per re-plan (population x iterations plans scored)
  init_std: 0.6              # std of the fresh sampling Gaussian over the 4-D delta actions in [-1, 1]
  min_std: 0.05              # floor of the refitted std
world_model: null            # world-model checkpoint prefix (null: the bundled default)
samples: 1                   # imagined futures per candidate (their mean return scores it)
temperature: 1.0             # token sampling temperature of the imagination
top_k: 100                   # sample among the k most likely tokens (null: all)
seed: 0                      # planner and imagination seed
agreement_layouts: 5         # the diagnostic after the episodes: on this many layouts, 4 real states each, the
                             #   world model's and the simulator's returns of the same candidates (Spearman); 0 = off
