# rodyn sim: scripted Meta-World demonstrations. Every key is optional; these are the defaults.
tasks: [push, pick-place, hammer, drawer-open]   # task selectors: names (rodyn sim --list-tasks: every Meta-World
                      #   task with a scripted policy in metaworld.policies), `all`, `family:NAME`, `-SELECTOR`
                      #   removes what it selects from the tasks before it (e.g. [all, -family:heldout])
families:             # named task selections for --tasks family:NAME (each a list of selectors as above)
  default: [push, pick-place, hammer, drawer-open]             # what rodyn sim records by default
  heldout: [push-wall, push-back, pick-place-wall, coffee-push]   # held-out evaluation family: new variants
                                                               #   of trained skills/objects (wall, push away, mug)
  train: [all, -family:heldout]                                # the 46 tasks to train on when holding out heldout
  ml45-test: [bin-picking, box-close, hand-insert, door-lock, door-unlock]   # Meta-World's ML45 test tasks:
                                                               #   objects no ML45 training task has (harder)
keep_unsolved: true   # keep episodes the scripted policy does not solve (false / --drop-unsolved: leave them out,
                      #   listed in <store>/sim_unsolved.json); the run summary reports them either way
episodes: 10          # training episodes per task (even seeds)
val_episodes: 2       # validation episodes per task (odd seeds: never the same layout as a training episode)
seed: 0               # base seed; the same seed gives bit-identical episodes
resolution: 64        # square frame size of the dataset (256 for GPU training); 8..2048
rate_hz: 20.0         # dataset frame rate; the policy acts at the 80 Hz control rate, which this must divide
max_steps: 200        # control steps per episode at most (Meta-World allows 500)
tail_steps: 40        # keep recording this many control steps after the task is first solved
action_noise: 0.0     # std of Gaussian noise added to the scripted 4-D action (then clipped to [-1, 1]), one draw
                      #   per dataset frame held over its control steps: off-demo actions, so a world model and
                      #   its reward head also see plans no demo made (what a planner asks them to score); the
                      #   episodes get other uids (metaworld:TASK:SEED:noiseS), so record them into their own store
camera:               # fixed third-person MuJoCo free camera
  lookat: [0.0, 0.62, 0.1]   # world point the camera looks at (m)
  distance: 1.05             # from the lookat point (m)
  azimuth: 145.0             # degrees
  elevation: -35.0           # degrees (negative: looking down)
  fovy: 45.0                 # vertical field of view (degrees)
sync_reset_kinematics: false   # true: recompute body poses after reset, so frame 0 shows the drawer, window,
                      #   lever, faucet, coffee machine (10 tasks) where reset put them, not ~0.1 m off; the
                      #   episode is otherwise bit-identical. false keeps the data the shipped checkpoint used.
max_depth_m: 10.0     # depth beyond this (background) is invalid (NaN), as on a D435i
bag:                  # --bag: one rosbag2 (mcap) per episode with the real robot's topics
  width: 320                 # colour / aligned depth size (a D435i 4:3 mode)
  height: 240
  camera_rate_hz: 40.0       # camera rate; must divide 80 Hz
  plan_horizon: 8            # future EE poses per /arm_target_trajectory message (at rate_hz)
  with_masks: false          # also publish /rodyn/robot_mask (mono8); a real robot has no such topic
  compress: true             # zstd-compressed mcap chunks
branch:               # same-state contrasts for a planner's scorer (rodyn sim --branches K; docs/mbrl.md)
  candidates: 0              # K > 0: instead of each layout's demo, K random candidate plans from each branch
                             #   point, each its own clip (uid metaworld:TASK:SEED:branchP.CsSTD); 0: demos
  points: 4                  # branch points per layout, along the scripted episode
  every: 3                   # frames between branch points (the first is frame context - 1)
  context: 2                 # scripted frames kept before the branch: the world model's context frames
  frames: 8                  # frames of each candidate plan (the planner's horizon)
  std: 0.6                   # Gaussian std of a candidate's 4-D action, one draw per frame, clipped to [-1, 1]
                             #   (rodyn mpc's CEM init_std: the planner's own first draws)
chunk_frames: 16      # zarr chunk length (frames) of image arrays
workers: 2            # episodes recorded in parallel processes
