# rodyn mbrl at the paper's scale (iVideoGPT's MBPO + DrQ-v2 recipe): one task per run, GPU. Not run on the CPU
# (a DrQ-v2 update at this size costs ~1 s there). The paper's six tasks are button-press-topdown-wall,
# coffee-push, door-lock, hammer, handle-pull-side, plate-slide: run them with --task, with a world model trained
# on them (the default checkpoint knows push, pick-place, hammer, drawer-open). See docs/mbrl.md.
task: hammer                   # Meta-World task (one the world model was trained on)
checkpoint: models/default/world_model   # world-model checkpoint prefix (with a reward head)
seed: 0                        # agent seed (network init, exploration noise, replay sampling); both runs share it
train_layout_seed: 1000000     # the first training episode's layout seed; later episodes take the next layouts
total_frames: 100000           # real environment frames per run (agent steps)
episode_horizon: 125           # frames per real episode (125 x 4 = 500 Meta-World control steps, its limit)
action_repeat: 4               # control steps per frame: the world model's frame stride (4 at 20 Hz; iVideoGPT: 2)
seed_frames: 4000              # uniform random actions first (no updates before)
frame_stack: 3                 # frames stacked into the agent's observation (DrQ-v2 / iVideoGPT: 3)
use_depth: true                # add each frame's depth (cm, uint8) as a channel next to its rgb
replay_capacity: 1000000       # real replay size (frames)
nstep: 3                       # n-step returns
batch_size: 256                # transitions per agent update (real + imagined)
update_every: 2                # one agent update every this many real frames
agent:                         # DrQ-v2's defaults
  channels: 32                 # conv channels
  strides: [2, 1, 1, 1]        # one 3x3 conv per entry
  feature_dim: 50              # trunk features (LayerNorm + tanh)
  hidden_dim: 1024             # actor / critic MLP width
  lr: 0.0001                   # Adam learning rate (encoder, actor, critic)
  critic_tau: 0.01             # target critic EMA rate
  std_init: 1.0                # exploration noise std: linear from this ...
  std_final: 0.1               # ... to this ...
  std_steps: 100000            # ... over this many frames
  std_clip: 0.3                # clip of the target-policy smoothing noise
  shift_pad: 4                 # random-shift augmentation (pixels)
  gamma: 0.99                  # discount per frame
  reward_scale: 0.1            # rewards (Meta-World's, summed over a frame: 0-40) are scaled by this in TD targets
imagination:                   # iVideoGPT: from 4k frames, every 200 frames 32 rollouts of 10 steps, 50/50 batches
  enabled: true                # false: the mbrl run is real-only too
  start_frames: 4000           # first round after this many real frames
  every: 200                   # real frames between rounds
  rollouts: 32                 # imagined rollouts per round (one batched world-model env)
  horizon: 10                  # imagined steps per rollout
  ratio: 0.5                   # share of imagined transitions in each training batch (once any exist)
  capacity: 100000             # imagined replay size (frames)
  temperature: 1.0             # dynamic-token sampling temperature
  top_k: 100                   # top-k sampling (null: full distribution)
  position_gain: 1.0           # delta adapter position gain (docs/envs.md)
finetune:                      # iVideoGPT fine-tunes its world model every 10 frames
  enabled: true                # world-model fine-tuning on the real replay (transformer only)
  start_frames: 4000           # first fine-tune step after this many real frames
  every: 10                    # real frames between fine-tune rounds
  steps: 1                     # optimizer steps per round
  batch: 16                    # windows per step
  future_frames: 4             # future frames per window (after the model's T0 context frames)
  lr: 0.00001                  # AdamW learning rate
  reward_weight: 1.0           # weight of the reward-head MSE next to the token cross-entropy
eval:                          # success rate of the deterministic policy
  every: 10000                 # real frames between evaluations (also at 0 and at the end)
  episodes: 10                 # one episode per fixed layout
  layout_base_seed: 13         # eval layouts: rodyn sim val seeds of this base (2 (13 x 100000 + i) + 1)
baseline: true                 # also train the same agent on real transitions only (same seeds)
device: cuda                   # torch device
threads: 0                     # torch CPU threads (0: torch's default)
out: out/mbrl_gpu              # curves.csv, learning_curve.png, summary.json
