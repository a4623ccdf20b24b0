# rodyn bag2dataset: how recorded demos become training clips. Every key is optional; these are the defaults.
# Topic names follow realsense-ros (camera name `camera`) and the GALAXEA A1 driver (see docs/dataset_format.md).
topics:
  color: /camera/camera/color/image_raw              # sensor_msgs/Image (rgb8/bgr8/rgba8/bgra8/mono8) or
                                                     # CompressedImage; "<topic>/compressed" is tried if absent
  depth: /camera/camera/aligned_depth_to_color/image_raw  # Image 16UC1 (mm, 0 = no data) or 32FC1 (m), or
                                                     # "<topic>/compressedDepth"; must be aligned to colour
  camera_info: /camera/camera/color/camera_info      # CameraInfo of the colour stream (intrinsics)
  ee_pose: /end_effector_pose                        # PoseStamped / Pose / TransformStamped of the end effector
  gripper: /joint_states_host                        # JointState that carries `gripper_joint`
  robot_mask: /rodyn/robot_mask                      # optional mono8 robot mask; null or absent: masks marked absent
  object_mask: null                                  # optional mono8 mask of the manipulated object
gripper_joint: gripper        # name of the gripper joint inside the JointState
gripper_field: position       # position | velocity | effort
depth_scale_m: 0.001          # metres per unit of 16UC1 depth (REP 118: millimetres)
sync:
  stamp_source: header        # header: header.stamp (REP 117); receive: the bag's log (receive) time
  receive_time_fallback: true # use the receive time where a header stamp is zero (unset by the driver)
  depth_tolerance_s: 0.02     # max |colour stamp - depth stamp| for a frame to be kept
  state_tolerance_s: 0.03     # max |colour stamp - pose/gripper stamp|
  mask_tolerance_s: 0.02      # max |colour stamp - mask stamp|; unmatched frames get mask_valid = false
  clock_jump_s: 1.0           # a colour stamp this much earlier than its predecessor starts a new episode
rate_hz: 10.0                 # frames are resampled to this rate (nearest colour frame to each grid time); (0, 1000]
resolution: [64, 64]          # [width, height] after centre crop to that aspect and resize ([256, 256] for GPUs); 8..4096
depth_min_valid_fraction: 0.5 # a downsampled depth pixel is NaN unless this fraction of its source is valid
split_gap_s: 1.0              # kept frames further apart than this start a new episode; null: never split
min_episode_frames: 10        # shorter episodes are dropped (counted in the report)
drop_all_invalid_depth: true  # drop frames whose depth has no valid pixel at all
chunk_frames: 16              # zarr chunk length (frames) of image arrays: the unit a training window reads
workers: 2                    # bags converted in parallel processes
allow_duplicates: false       # true (or --allow-duplicates): a bag already in the store is converted and committed
                              # again as a new copy (own uid and `copy` id, the original's split); false: skipped
robot:                        # the arm's own model: robot masks for bags without a mask topic, FK for the EE pose
  masks: auto                 # auto: render masks where the bag has no robot_mask topic | always: render them even
                              #   where it has one | never: masks absent without a topic (the converter before this)
  model: null                 # URDF or MJCF file of the arm; null: the bag's robot_description topic
  description_topic: /robot_description   # std_msgs/String URDF (robot_state_publisher latches it: record it)
  tf_static_topic: /tf_static # tf2_msgs/TFMessage: the chain from the model's root link to the camera frame
  joint_states: null          # JointState topic with the arm's joints; null: topics.gripper (the A1 driver's
                              #   /joint_states_host carries arm joints and gripper in one message)
  joint_name_map: ''          # 'state_name:model_joint, ...' where the JointState names differ from the model's
  root_body: ''               # body whose subtree is the robot ('' = every body of the model)
  package_path: []            # folders holding ROS packages (for package:// meshes), searched first; then the
                              #   bag's description/ folder, the bag folder and its parent, $AMENT_PREFIX_PATH/share,
                              #   $ROS_PACKAGE_PATH
  mesh_dir: null              # a folder to look up mesh files by name first (a URDF whose meshes moved)
  geometry: visual            # visual | collision: which URDF geometry makes the mask (collision: lighter meshes,
                              #   or a description package installed without its visual meshes)
  camera_frame: null          # camera optical frame; null: the colour images' header.frame_id
  camera_pose: null           # 'x y z qx qy qz qw' of the optical frame in the model's root frame; null: /tf_static
  ee_link: null               # link whose pose is the EE pose where topics.ee_pose is not recorded (forward
                              #   kinematics from the joint states); null: a bag without the pose topic is an error
  occlusion_m: 0.03           # drop rendered robot pixels the observed depth puts this much nearer (an occluder)
