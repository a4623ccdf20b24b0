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
