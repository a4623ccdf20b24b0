# rodyn mbrl on this 2-core CPU: a SMOKE RUN of the whole MBPO loop, far too short to learn a Meta-World task
# (both runs: 4.6 minutes measured on this CPU, docs/mbrl.md). Every key
# is optional; omitted keys take MBRLConfig's defaults (rodyn_ros/rl/mbrl.py, close to config/mbrl_gpu.yaml).
task: drawer-open              # Meta-World task (one the world model was trained on)
checkpoint: models/default/world_model   # world-model checkpoint prefix (with a reward head)
seed: 0                        # agent seed (network init, exploration noise, replay sampling); both runs share it
train_layout_seed: 1000000     # the first training episode's layout seed; later episodes take the next layouts
total_frames: 1500             # real environment frames per run (agent steps)
episode_horizon: 50            # frames per real episode (50 x 4 = 200 Meta-World control steps)
action_repeat: 4               # control steps per frame: must equal the world model's frame stride (4 at 20 Hz)
seed_frames: 200               # uniform random actions for the first frames (no updates before)
frame_stack: 2                 # frames stacked into the agent's observation
use_depth: true                # add each frame's depth (cm, uint8) as a channel next to its rgb
replay_capacity: 100000        # real replay size (frames; oldest episodes dropped)
nstep: 3                       # n-step returns
batch_size: 64                 # transitions per agent update (real + imagined)
update_every: 2                # one agent update every this many real frames
agent:                         # DrQ-v2-style actor-critic
  channels: 16                 # conv channels
  strides: [2, 2, 1]           # one 3x3 conv per entry (DrQ-v2: [2, 1, 1, 1] with 32 channels)
  feature_dim: 50              # trunk features (LayerNorm + tanh)
  hidden_dim: 256              # actor / critic MLP width
  lr: 0.0003                   # Adam learning rate (encoder, actor, critic)
  critic_tau: 0.01             # target critic EMA rate
  std_init: 1.0                # exploration noise std: linear from this ...
  std_final: 0.1               # ... to this ...
  std_steps: 1500              # ... over this many frames
  std_clip: 0.3                # clip of the target-policy smoothing noise
  shift_pad: 4                 # random-shift augmentation (pixels)
  gamma: 0.99                  # discount per frame
  reward_scale: 0.1            # rewards (Meta-World's, summed over a frame: 0-40) are scaled by this in TD targets
imagination:                   # MBPO-style branched rollouts through the world model
  enabled: true                # false: the mbrl run is real-only too
  start_frames: 300            # first round after this many real frames
  every: 100                   # real frames between rounds
  rollouts: 16                 # imagined rollouts per round (one batched world-model env)
  horizon: 5                   # imagined steps per rollout
  ratio: 0.5                   # share of imagined transitions in each training batch (once any exist)
  capacity: 20000              # imagined replay size (frames)
  temperature: 1.0             # dynamic-token sampling temperature
  top_k: 100                   # top-k sampling (null: full distribution)
  position_gain: 1.0           # delta adapter position gain (docs/envs.md)
finetune:                      # world-model fine-tuning on the real replay (transformer only)
  enabled: false               # off on this CPU (a step costs seconds); on in mbrl_gpu.yaml
  start_frames: 300            # first fine-tune step after this many real frames
  every: 10                    # real frames between fine-tune rounds
  steps: 1                     # optimizer steps per round
  batch: 8                     # windows per step
  future_frames: 4             # future frames per window (after the model's T0 context frames)
  lr: 0.00001                  # AdamW learning rate
  reward_weight: 1.0           # weight of the reward-head MSE next to the token cross-entropy
eval:                          # success rate of the deterministic policy
  every: 500                   # real frames between evaluations (also at 0 and at the end)
  episodes: 4                  # one episode per fixed layout
  layout_base_seed: 13         # eval layouts: rodyn sim val seeds of this base (2 (13 x 100000 + i) + 1)
baseline: true                 # also train the same agent on real transitions only (same seeds)
device: cpu                    # torch device
threads: 2                     # torch threads (0: torch's default)
out: out/mbrl_cpu              # curves.csv, learning_curve.png, summary.json
