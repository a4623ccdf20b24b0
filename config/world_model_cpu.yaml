# Mask-guided autoregressive transformer sized for the 2-core CPU machine. `rodyn train-ar --config ...`
# Token counts, vocabularies and action statistics are filled in from the tokenizer and the dataset.
model:
  width: 256
  depth: 6
  heads: 8
  mlp_ratio: 2.67              # SwiGLU hidden = width * mlp_ratio
  dropout: 0.0
  mask_guidance: true          # P_mask(m_t) in the transition token; false = the "+RD tokenizer" ablation
  mask_size: 16                # P_mask reads the robot mask pooled to 16x16
  reward_head: true            # predict the reward of each transition (used when the store has rewards)
  rope_base: 10000.0
  max_future_frames: 8         # longest rollout the model serves (sets the KV-cache size)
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
  tokenizer: ''                # tokenizer checkpoint prefix, or a world model's (its tokenizer half); or --tokenizer
  init: ''                     # world-model checkpoint prefix a new run starts from (or --init): its
                               #   architecture and weights; a fine-tune may add parallel_decoding
  context_frames: 2            # T0: must be what the tokenizer was trained with
  future_frames: 8             # K frames per training window
  batch_size: 16
  lr: 6.0e-4
  weight_decay: 0.1
  warmup_steps: 100
  steps: 3000
  grad_clip: 1.0
  reward_weight: 1.0
  val_every: 250
  val_batches: 8
  ckpt_every: 250
  log_every: 10
  seed: 0
  val_fraction: 0.1
  device: auto
  encode_batch: 32             # windows per tokenizer batch while building the token cache
  window_stride: 1               # frames between two cached training windows' starts (2 halves the cache's cost)
  shift_weight: 1.0            # weight of the shift predictor's smooth-L1 loss (pixels) beside the cross-entropy
  shift_only: false            # train the shift predictor alone (needs --init): the transformer keeps its weights,
                               #   a step costs a small fraction of a transformer step
