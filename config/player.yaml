# rodyn_ros player: defaults of every parameter (ros2 run rodyn_ros player SOURCE --ros-args -p name:=value, or
# --params-file). SOURCE (a rosbag2 folder / .mcap, or a clip store .zarr) is the one positional argument.
# Types, descriptions and ranges: rodyn_ros/serving/params.py (PlayerParams); topic defaults:
# rodyn_ros/conventions.py. The former flags (--rate, --loop, --no-restamp, --start-delay, --topics,
# --plan-topic, --plan-horizon, --plan-dt, --episode, --*-topic, --gripper-joint) still work as shorthands.
/**:
  ros__parameters:
    episode: -1                       # clip-store episode to play; -1 = episode 0 of a .zarr (bags play as is)
    rate: 1.0                         # playback speed factor (1 = real time), 0.01 .. 100
    loop: false                       # play the source again and again until stopped
    restamp: true                     # shift header stamps to now (false: recorded stamps, stale for the predictor)
    start_delay_s: 1.0                # wait this long for subscribers before the first play (loops restart at once)
    wait_for_subscribers: 0           # then wait until every image topic and the plan topic have this many matched
                                      # subscriptions (0: do not wait); no message is lost to late discovery
    topics: ''                        # bag topics to play, comma or space separated ('' = all)
    plan_topic: /rodyn/action_plan    # std_msgs/Float32MultiArray [H, 8] plans from the recorded future poses
    plan_horizon: 8                   # actions per plan (0: publish no plan)
    plan_dt_s: 0.05                   # seconds between plan steps (the model rate)
    color_topic: /camera/camera/color/image_raw                       # clip-store episodes publish here
    depth_topic: /camera/camera/aligned_depth_to_color/image_raw      # 16UC1 mm
    camera_info_topic: /camera/camera/color/camera_info                # episodes: at the stored resolution
    ee_pose_topic: /end_effector_pose # bags: read for plans; episodes: published (PoseStamped)
    joint_state_topic: /joint_states_host  # bags: read for plans (gripper); episodes: published
    gripper_joint: gripper            # name of the gripper joint in that JointState
