# The point-cloud policy (rodyn train-policy), sized for the 2-core CPU: 1500 steps on one task's 10-20 demos
# with 512-point clouds take ~15 min at 1 thread on the loaded machine (0.59 s/step), less when idle. `rodyn train-policy --data demos_dp3.zarr --out runs/policy/push`;
# `--set model.head=diffusion`, `--state-only` etc. See docs/imitation_experiment.md.
model:
  use_point_cloud: true            # false = state only (the experiment's variant e)
  use_color: false                 # also feed each point's rgb (DP3's default: xyz only)
  n_obs_steps: 2                   # observed frames: the newest and the one before (DP3: 2)
  horizon: 8                       # predicted actions per chunk (frames at the data's rate, 20 Hz: 0.4 s)
  n_action_steps: 4                # actions executed per chunk before the policy looks again (0.2 s)
  encoder_channels: [64, 128, 256] # PointNet shared-MLP widths (DP3's PointNetEncoderXYZ)
  encoder_out: 64                  # point feature per frame after the max-pool (projection + LayerNorm)
  state_hidden: 64                 # EE-state MLP width (two layers)
  head: regression                 # regression (one forward pass) | diffusion (DDPM train, DDIM sample)
  head_width: 256                  # residual MLP blocks of the head (FiLM-conditioned on the features)
  head_blocks: 3
  diffusion_train_steps: 100       # diffusion head only: noise levels in training (squared-cosine schedule)
  diffusion_inference_steps: 8     # diffusion head only: DDIM steps per prediction
  # n_points, point_channels, state_dim and action_dim are taken from the data when training starts
train:
  steps: 1500                      # optimizer steps (push: 800 and 2000 gave the same closed-loop success)
  batch_size: 64                   # windows per step
  lr: 1.0e-3                       # peak learning rate (linear warm-up, cosine decay to 10%)
  weight_decay: 1.0e-6             # AdamW
  warmup_steps: 100
  log_every: 50                    # steps between <out>_log.jsonl records / progress-bar updates
  val_every: 500                   # steps between action-error measurements
  ckpt_every: 500                  # steps between checkpoint writes (<out>_last.* and <out>.*)
  seed: 0                          # weights, batches and the validation split
  val_episodes: 0                  # episodes held out for the action error (0: measured on training windows)
  val_windows: 512                 # windows scored per validation
  device: cpu                      # cpu | cuda | auto
