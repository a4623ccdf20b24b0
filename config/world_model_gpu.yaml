# Mask-guided autoregressive transformer for GPUs (bf16 autocast; DDP under torchrun). Same keys as the CPU file.
model:
  width: 512
  depth: 12
  heads: 8
  mlp_ratio: 2.67
  dropout: 0.1
  mask_guidance: true
  mask_size: 16
  reward_head: true
  rope_base: 10000.0
  max_future_frames: 16
  parallel_decoding: false    # also train the masked query stream: frames then decode in a few passes
                               #   (RolloutSession passes=P, predictor decode_passes) as well as token by token
  parallel_weight: 1.0        # weight of the query stream's cross-entropy in the loss
  shift_predictor: false       # with an object_code tokenizer: its two shift tokens per frame come from a small
                               #   conv net on the object layer, the mask m_t and the action (model/shift_predictor.py),
                               #   not from the transformer's logits; needs mask_guidance and one process (no DDP)
  shift_width: 32              # the shift predictor's conv channels
  code_temperature: 0.0        # object_code's slots without the predictor: their sampling temperature (0: the most
                               #   likely shift; never above the rollout's)
train:
  tokenizer: ''                 # tokenizer checkpoint prefix, or a world model's (its tokenizer half); or --tokenizer
  init: ''                     # world-model checkpoint prefix a new run starts from (or --init): its
                               #   architecture and weights; a fine-tune may add parallel_decoding
  context_frames: 2
  future_frames: 8
  batch_size: 64
  lr: 3.0e-4
  weight_decay: 0.1
  warmup_steps: 1000
  steps: 50000
  grad_clip: 1.0
  reward_weight: 1.0
  val_every: 2000
  val_batches: 16
  ckpt_every: 2000
  log_every: 50
  seed: 0
  val_fraction: 0.1
  device: auto
  encode_batch: 128
  window_stride: 1               # frames between two cached training windows' starts (2 halves the cache's cost)
  shift_weight: 1.0            # weight of the shift predictor's smooth-L1 loss (pixels) beside the cross-entropy
  shift_only: false            # train the shift predictor alone (needs --init): the transformer keeps its weights,
                               #   a step costs a small fraction of a transformer step
