# The learned robot-mask extractor (the predictor's `mask_source: learned`), sized for the 2-core CPU.
# `rodyn train-mask --config ... --data clips.zarr --out runs/mask/mask_net`; `--set train.steps=...` etc.
model:
  channels: 16                     # width of the first conv level (doubles per level, four levels)
  # resolution, depth_mean and depth_std are taken from the clip store when training starts
train:
  steps: 1500                      # optimizer steps
  batch_size: 32                   # single frames per process
  lr: 2.0e-3                       # peak learning rate (linear warm-up, cosine decay to 10%)
  weight_decay: 1.0e-4
  warmup_steps: 50
  log_every: 20                    # steps between log.jsonl records / progress-bar updates
  val_every: 500                   # steps between validation IoU measurements
  val_frames: 512                  # validation frames scored each time
  ckpt_every: 500                  # steps between checkpoint writes (<out>_last.* and <out>.*)
  seed: 0
  val_fraction: 0.1                # episodes without an explicit split go to val below this hash score
  device: auto                     # auto | cpu | cuda
