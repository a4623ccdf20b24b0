# Robot-Dynamic tokenizer sized for the 2-core CPU machine (64x64). `rodyn train-tokenizer --config ...`
model:
  resolution: 64
  modalities: [rgb, depth, mask]   # [rgb] = the 2D baseline
  fusion: rd                       # rd (paper) | naive_concat (each modality tokenized alone: 3x the tokens)
  patch: 8                         # context grid = 64 / 8 = 8x8 tokens per context frame
  dynamics_grid: 4                 # 4x4 tokens per future frame
  width: 128                       # channels of every transformer
  heads: 4
  stem_depth: 1                    # modality-specific blocks before the fusion
  encoder_depth: 2
  decoder_depth: 2
  mlp_ratio: 2.0                   # SwiGLU hidden = width * mlp_ratio
  code_dim: 32                     # codebook vector size
  context_codebook: 1024
  dynamics_codebook: 1024
  commit_beta: 0.25                # commitment weight inside the quantizer
  restart_every: 200               # dead-code restart period in steps (0: off)
  refine_channels: 32              # 3x3 conv refinement of the un-patchified outputs (0: off)
  reference: true                  # future frames = gated blend of the newest context frame and new content
  motion: false                    # the blend's reference moved by a displacement field decoded from the tokens
                                   #   (needs reference; a fine-tune from a checkpoint without it adds it at the
                                   #   identity; docs/model.md "Objects that move")
  max_flow: 0.25                   # largest displacement, as a fraction of the frame side
  motion_gate: false               # per pixel: the moved or the unmoved reference (still objects copied
                                   #   exactly); starts at "unmoved", i.e. as the plain blend
  object_motion: false             # a per-object displacement (needs motion): an object layer segmented from the
                                   #   reference, moved rigidly by one shift per future frame from the tokens, in
                                   #   front of the dense field; starts at "no object" (docs/model.md)
  object_min_shift: 0.0            # object_motion: shifts under this many pixels count as none (the object is
                                   #   copied where it was); 0 keeps every shift
  object_code: false               # object_motion's shift coded, not read out: the encoder block-matches the
                                   #   object layer against the future frame and codes the shift as 2 more tokens
                                   #   per future frame (x, y), which the world model predicts (docs/model.md
                                   #   "A coded shift"); needs object_motion
  object_code_bins: [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 12.0, 16.0]
                                   # object_code: the non-zero magnitudes (px, increasing, at most max_flow of
                                   #   the frame) a coded shift takes per axis, with either sign or 0
  object_code_margin: 0.2          # object_code: a shift is coded only where its matching error is at most
                                   #   (1 - margin) times the unmoved object's (else 0: the object stays)
  scene_plate: false               # with reference and the mask: where the newest context frame shows the arm and a
                                   #   future frame's decoded mask does not, blend the scene behind the arm (the
                                   #   context frames without the arm, holes filled from their neighbours), not the
                                   #   arm; with object_motion the moved object stays in front of it, drawn without the
                                   #   arm that covered it; decode-time only (`rodyn export --scene-plate on` sets
                                   #   it on a trained model)
loss:
  rgb_l1: 1.0
  depth_l1: 1.0                    # L1 on valid depth, normalized by the dataset's depth mean / std
  depth_valid_bce: 0.1             # depth-validity logit (the decoder marks holes / background invalid)
  mask_bce: 1.0
  mask_dice: 0.5
  vq: 1.0
  robot_weight: 1.0                # robot pixels weigh 1 + robot_weight in the reconstruction terms
  object_weight: 0.0               # movable-object pixels (object_mask, stores from rodyn sim) weigh that much more
  perceptual: 0.0                  # > 0 needs perceptual_weights (torchvision vgg16 .pth / .safetensors)
  perceptual_weights: null
  content: 0.5                     # the same terms on the blend's new content alone (reference: true; keeps it learning)
  warp: 0.0                        # the same terms on the moved reference alone (motion: true; keeps the flow learning)
  flow_object: 0.0                 # L1 (px) of the flow on moved-object pixels vs their mask's centroid shift
  object_layer: 0.0                # BCE + dice of object_motion's layer vs the reference's object_mask (stores
                                   #   with object_mask)
  object_shift: 0.0                # L1 (px) of object_motion's shift per future frame vs the object mask's
                                   #   centroid shift (0 for a still object; stores with object_mask)
  gate_target: 0.0                 # BCE on model.motion_gate: open where the warped rgb is nearer the target than
                                   #   the unmoved one, shut where farther (by more than gate_margin)
  gate_margin: 0.02                # normalized rgb difference (mean over channels) that decides a gate target
                                   #   (motion: true, stores with object_mask)
  gate_keep_exact: false           # gate_target also shuts the gate where the unmoved reference already matches the
                                   #   target within gate_margin (still pixels, a moved object's unchanged interior)
  adversarial: 0.0                 # PatchGAN hinge loss; off at 64x64
  adversarial_start: 2000
train:
  context_frames: 2                # T0
  future_frames: 4                 # future frames per training window (offsets 1..4 from the reference frame)
  batch_size: 12                   # windows per process (12 x 6 frames)
  lr: 4.0e-4
  weight_decay: 0.01
  warmup_steps: 100
  steps: 2000
  grad_clip: 1.0
  val_every: 250
  val_batches: 4
  ckpt_every: 250
  log_every: 10
  num_workers: 0                   # data loader processes
  seed: 0
  val_fraction: 0.1                # episodes without an explicit split go to val below this hash score
  device: auto                     # auto | cpu | cuda
  disc_lr: 1.0e-4
  init: ''                         # tokenizer or world-model checkpoint prefix a new run starts from (or --init):
                                   #   its architecture, depth normalization and weights replace model:; the run
                                   #   records it, so train-ar --init accepts world models of that tokenizer
  freeze_context: false            # train the dynamics pair only (context tokens stay the init's; no context backward)
  object_layer_warmup: 0           # steps fitting object_motion's layer alone on single frames (batch 32) before
                                   #   step 1 of a fine-tune that adds it (the layer learns from object_layer only)
  object_motion_lr_scale: 1.0      # lr multiplier of model.object_motion's heads (a fine-tune trains them from
                                   #   scratch; at 2e-4 the object layer's logit moves ~0.02 per 100 steps)
