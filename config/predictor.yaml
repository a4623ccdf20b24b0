# rodyn_ros predictor node: defaults of every parameter (ros2 run rodyn_ros predictor --ros-args
# --params-file config/predictor.yaml, or -p name:=value). Types, descriptions, ranges and choices:
# rodyn_ros/serving/params.py (PredictorParams), declared as read-only ROS parameters with descriptors
# (`ros2 param describe /rodyn_predictor <name>`). An unknown name, a wrong type or a value out of range stops
# the node at start-up with a message saying which (exit status 2). Topic defaults: rodyn_ros/conventions.py.
/**:
  ros__parameters:
    color_topic: /camera/camera/color/image_raw  # colour image; type per color_type
    color_type: image                 # image (sensor_msgs/Image) | compressed (sensor_msgs/CompressedImage)
    depth_topic: /camera/camera/aligned_depth_to_color/image_raw  # depth aligned to colour
    depth_type: image                 # image (16UC1 mm or 32FC1 m) | compressed (compressedDepth)
    camera_qos: auto                  # colour / depth / camera_info subscriptions: auto (reliable while every
                                      # publisher of the topic is reliable, else best effort; the topic's
                                      # publishers are re-checked every second) | sensor_data (best effort,
                                      # matches every publisher) | reliable (frames are not lost in
                                      # transport under load; matches reliable publishers only)
    camera_info_topic: /camera/camera/color/camera_info  # CameraInfo of the colour stream
    ee_pose_topic: /end_effector_pose # geometry_msgs/PoseStamped
    joint_state_topic: /joint_states_host  # sensor_msgs/JointState with the gripper
    gripper_joint: gripper            # name of the gripper joint in that JointState
    plan_topic: /rodyn/action_plan    # the actions about to be taken (plan_type)
    plan_type: float32_multiarray     # float32_multiarray ([H, 8] in the dataset action space) | pose_array |
                                      # joint_trajectory (trajectory_msgs/JointTrajectory, MoveIt / ros2_control:
                                      # positions at time_from_start (j + 1) / rate for future frame j, to EE
                                      # poses by forward kinematics of ee_link; the gripper from gripper_joint
                                      # where the trajectory has it, else held)
    mask_topic: /rodyn/robot_mask     # used when mask_source is topic (mono8)
    candidates_topic: /rodyn/candidate_plans  # plans to score: Float32MultiArray, layout.dim [K, H, 8] (label
                                      # of dim 0 = a request id, echoed); answered on <output_prefix>/plan_scores
                                      # as [K, 2] (predicted return, its spread over samples); '' = off
    max_candidates: 16                # more candidates in one request: refused and counted
    publish_best_plan: false          # after scoring, imagine the best candidate on the usual output topics
    output_prefix: /rodyn             # publishes <prefix>/future_image, future_depth, future_mask, camera_info,
                                      # rollout_info; diagnostics go to /diagnostics
    checkpoint: ''                    # world-model checkpoint prefix; '' = the bundled default
    mask_checkpoint: ''               # MaskNet checkpoint prefix; '' = the bundled default
    mask_source: learned              # learned | topic | kinematic | none (masks marked absent)
    # the arm's own model (docs/node.md): mask_source kinematic, ee_pose_source kinematic, plan_type
    # joint_trajectory. Posed by joint_state_topic, seen from camera_pose or the /tf_static chain
    robot_model: ''                   # URDF or MJCF file of the arm (MuJoCo compiles both; meshes STL / OBJ);
                                      # '' = the URDF robot_state_publisher latches on robot_description_topic
    robot_description_topic: /robot_description  # std_msgs/String, subscribed transient local
    robot_package_path: ''            # ':'-separated folders holding ROS packages, searched first for package://
                                      # meshes; then $AMENT_PREFIX_PATH (share/) and $ROS_PACKAGE_PATH
    robot_mesh_dir: ''                # URDF meshes ('' = meshes/ beside or above the URDF, else the URDF's folder)
    robot_geometry: visual            # visual | collision: which URDF geometry makes the mask (collision: lighter
                                      # meshes, or a description installed without its visual meshes)
    robot_root_body: ''               # body whose subtree is the robot ('' = all bodies of the model)
    joint_name_map: ''                # 'state_name:model_joint, ...' ('' = the JointState uses the model's names)
    camera_pose: ''                   # 'x y z qx qy qz qw': camera optical frame (x right, y down, z forward) in
                                      # the model's root frame: the numbers of a static transform root -> optical;
                                      # '' = looked up on tf_static_topic (needs tf2_msgs, as a ROS install has)
    tf_static_topic: /tf_static       # tf2_msgs/TFMessage, subscribed transient local
    camera_frame: ''                  # optical frame for that lookup ('' = the colour images' header.frame_id)
    ee_pose_source: topic             # topic (ee_pose_topic) | kinematic (forward kinematics of ee_link from the
                                      # joint states: no EE pose topic needed)
    ee_link: ''                       # the end-effector link of the model (ee_pose_source kinematic,
                                      # plan_type joint_trajectory)
    future_masks: predicted           # mask guidance of the imagined frames: predicted (the model's own) |
                                      # rendered (the arm's model at a joint_trajectory plan's positions,
                                      # mask_source kinematic; other plans stay predicted)
    mask_occlusion_m: 0.03            # drop robot pixels the observed depth puts this much nearer (0 = off)
    device: cpu                       # cpu | cuda
    torch_threads: 1                  # intra-op threads of the model (0 = torch default); 1 leaves a core to the
                                      # callbacks on small CPUs (measured 2.3x faster in the node on 2 cores)
    decode_on_demand: false           # keep raw colour / depth Images (header checked on receipt) and decode only
                                      # the T0 frames a request uses, in the worker, not every frame in the
                                      # callbacks; range / validity warnings then come only for frames used.
                                      # CompressedImage inputs are always decoded on receipt
    stream_frames: true               # publish step j's frames (every sample) as soon as step j is imagined,
                                      # rollout_info after the last one (step-major order): the near future
                                      # arrives before the far one is imagined. false: rollout_info first, then
                                      # the whole rollout sample-major (docs/node.md, outputs)
    inference_process: true           # run the world model in a child process (spawned at start-up, loads the
                                      # checkpoint itself): the callbacks and the rollout then no longer share
                                      # one interpreter lock (28-49% faster rollouts in the 30 Hz soak).
                                      # Restarted by the next request if it dies. false: a worker thread
                                      # (serving/inference_process.py; bench/RESULTS.md, issue 13)
    inference_nice: 10                # niceness added to that child (0 .. 19): the callbacks get the CPU first
                                      # when camera frames arrive, the rollout takes the rest (without it the
                                      # starved callbacks lose 4x more best-effort frames on 2 cores)
    compiled_decode: false            # torch.compile the one-token decode step at start-up (warm-up 15-45 s on
                                      # the 2-core CPU, needs a C++ compiler; eager fallback, logged, if it fails).
                                      # ~1.3-1.5x faster rollouts; logits differ from eager by float rounding
                                      # (~1e-6), so a sampled token may rarely differ (docs/node.md, speed)
    decode_passes: -1                 # -1 (auto): 1 parallel pass per frame where the checkpoint was trained
                                      # with parallel_decoding (the default one is), else token by token.
                                      # 0: token by token (the paper). P > 0: each frame's tokens in P passes
                                      # (MaskGIT-style; refused at start-up for a checkpoint without it).
                                      # Speed and quality per P: bench/RESULTS.md, docs/model.md
    resolution: 64                    # must equal the checkpoint's; checked at start-up (8 .. 1024)
    action_space: ee_pose_gripper     # x y z qx qy qz qw gripper; checked against the checkpoint
    horizon: 8                        # imagined future frames per rollout: 1 .. the checkpoint's max_future_frames
    samples: 1                        # rollouts per request (batched)
    temperature: 1.0                  # sampling temperature (0 = greedy)
    top_k: 100                        # sample among the k most likely tokens (0 = all)
    seed: 0                           # sampling seed; rollout n uses seed + n (in rollout_info)
    rate_hz: 2.0                      # timer-triggered rollouts per second, 0.01 .. 100 (no timer: trigger: plan)
    trigger: both                     # timer | plan | both: what requests a rollout
    no_plan: hold                     # hold (the robot stays where it is) | skip, when no plan is known
    sync_tolerance_s: 0.02            # colour <-> depth / mask stamp tolerance
    state_tolerance_s: 0.05           # colour <-> EE pose / joint state stamp tolerance
    sync_max_wait_s: 0.2              # how long a colour frame waits for its partners (message time)
    max_obs_age_s: 1.0                # newest observation older than this (vs the node clock): stale, no rollout
    max_plan_age_s: 2.0               # an older plan is ignored (no_plan applies)
    max_request_age_s: 1.0            # a queued request older than this is dropped
    clock_jump_s: 0.5                 # input stamps going back by more than this reset the history
    depth_scale_m: 0.001              # metres per unit of 16UC1 depth
    max_position_m: 10.0              # workspace bound: an EE pose / plan step with |x|, |y| or |z| beyond (m): rejected
    quat_norm_tol: 0.01               # quaternion norm within 1 +- this: normalized; beyond (zero, garbage): rejected
    max_abs_gripper: 1000.0           # |gripper| of joint states and plans beyond this: rejected (A1 stroke in mm)
    max_depth_m: 20.0                 # depth pixels outside [0, this] m become invalid (NaN); D435i range ~0.3-10 m
    max_future_stamp_s: 1.0           # an input stamped more than this ahead of the node clock: rejected
    health_window_s: 10.0             # bad inputs within this window (s) make /diagnostics WARN
    error_after_failures: 3           # this many failed rollouts in a row make /diagnostics ERROR
    diagnostics_period_s: 1.0         # period of /diagnostics (s)
    log_throttle_s: 5.0               # at most one line per repeated warning per this many seconds
    min_frame_size: 32                # colour / depth / camera_info with a shorter side below this (pixels):
                                      # refused and counted (a 1x1 stream is never predicted on); frames are
                                      # centre-cropped and resized to `resolution`
    max_plan_rate_hz: 100.0           # plans arriving faster than this are a flood: /diagnostics WARN with the
                                      # rate. Plans are coalesced either way (the newest wins; a plan costs its
                                      # parsing, the rollout is built when the worker is free)
    lifecycle: false                  # true: a managed (lifecycle) node: configure loads the model and masks,
                                      # activate subscribes and serves, deactivate pauses (model kept), cleanup
                                      # unloads (`ros2 lifecycle set /rodyn_predictor configure`; docs/node.md)
