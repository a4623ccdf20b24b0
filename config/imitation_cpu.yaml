# The imitation experiment (issue 14): python -m rodyn_ros.policy.experiment --out runs/imitation
# One policy per (variant, task), trained on the same demo action sequences, evaluated closed loop in
# Meta-World. See docs/imitation_experiment.md for the variants, the seeds and the expected run time.
tasks: [push, hammer]        # Meta-World tasks (of the world model's training tasks: push, pick-place, hammer,
                             #   drawer-open); one policy per task and variant. Both need the cloud (state-only
                             #   policies fail them); drawer-open is solved from the EE state alone
demos: 15                    # scripted demos per task (rodyn sim training episodes, layout seeds 2 (demo_seed x 100000 + i))
demo_seed: 1                 # rodyn sim --seed of the demos
world_model: null            # world-model checkpoint prefix for rodyn synthesize (null: models/default/world_model)
imagined_samples: 4          # imagined episodes per demo (variant real_imagined uses all; imagined uses sample 0)
synth_seed: 0                # rodyn synthesize --seed
synth_batch: 16              # episode x sample rows imagined together
synth_slide: imagined        # rodyn synthesize --slide: imagined, or anchored (no better policies here:
                             # docs/imitation_experiment.md "Anchored slides")
synth_future_masks: predicted  # rodyn synthesize --future-masks: predicted (the model's own masks guide the
                             #   imagination) or recorded (the demos' robot masks, what the arm's model renders
                             #   at their joint positions; docs/imitation_experiment.md "Recorded arm masks")
temperature: 1.0             # token sampling temperature of the imagination
top_k: 100                   # sample among the k most likely tokens (null: all)
points: 512                  # points per cloud (rodyn export-dp3 --points; DP3 trains on 512)
workspace: null              # export-dp3 crop box [x_min, y_min, z_min, x_max, y_max, z_max] in the world frame (m)
                             #   (null: rodyn_ros.data.point_cloud.Workspace, the Meta-World table from 1 cm above it)
export_seed: 0               # farthest-point sampling seed of the export
variants: [real, imagined, null_model, real_imagined, state_only]   # which variants to run (these five: the
                             #   table); add real_diffusion for the head comparison (real demos, diffusion head)
policy_config: policy_cpu.yaml   # the policy's YAML under config/ (model / train)
policy: {}                   # overrides of that config for every variant, dotted keys, e.g. {train.steps: 3000}
eval:
  episodes: 50               # layouts per (variant, task): rodyn eval-policy --episodes
  seed_base: 1000            # layout seeds 2 (seed_base x 100000 + i) + 1: disjoint from the demos' (must differ
                             #   from demo_seed)
  max_frames: 100            # env steps (20 Hz frames = 4 control steps each) per episode at most
fidelity_frames: 200         # imagined frames compared with their real counterparts (the cloud diagnostic)
