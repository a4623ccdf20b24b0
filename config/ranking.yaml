# rodyn eval-ranking: do the world model's imagined returns rank real behaviour? Every key is optional; these
# are the defaults (a few minutes on a 2-core CPU: 4 tasks x 2 layouts x 5 sigmas = 40 real episodes).
checkpoint: models/default/world_model     # world-model checkpoint prefix (needs a reward head)
tasks: [push, pick-place, hammer, drawer-open]   # Meta-World tasks with a scripted policy (the model's tasks)
sigmas: [0.0, 0.1, 0.3, 0.6, 1.0]   # std of the Gaussian noise added to the scripted 4-D action (then clipped)
layouts: 2                # held-out layouts per task (each run with every sigma)
layout_base_seed: 7       # held-out layout seeds: rodyn sim's val seeds of this base, 2 (base x 100000 + i) + 1
train_sim_seed: 1         # the checkpoint's training store came from rodyn sim --seed this ...
train_episodes: 50        # ... --episodes this ...
train_val_episodes: 5     # ... --val-episodes this: a held-out seed among those layouts is an error
horizon: 30               # real frames per episode (4 control steps each at 20 Hz: 120 Meta-World steps)
action_modes: [absolute, delta]   # replay the real 8-D EE actions, and/or the 4-D deltas through the adapter
position_gain: 1.0        # the delta adapter's position gain (docs/envs.md: 0.6 matches the average hand)
samples: 1                # imagined rollouts per episode (their returns averaged)
temperature: 1.0          # sampling temperature of the dynamic tokens
top_k: 100                # top-k sampling of the dynamic tokens (null: the full distribution)
batch: 40                 # episodes imagined together in one batched world-model env
seed: 0                   # action-noise and token-sampling seed
device: cpu               # torch device of the world model
