"""Conventions defined once: the time unit and the default topic names of the robot stack.

Defaults follow realsense-ros (camera name `camera`) and the GALAXEA A1 driver (DESIGN.md section 2); every
node, the converter, the player, the simulator's bags and the benchmarks take them from here, and every one
of them can be changed by a parameter or a config key.
"""
from __future__ import annotations

NS = 1_000_000_000   # nanoseconds per second: ROS stamps and bag times are integer nanoseconds

# Inputs: RealSense colour / aligned depth / camera_info, A1 feedback and plan.
COLOR_TOPIC = '/camera/camera/color/image_raw'
DEPTH_TOPIC = '/camera/camera/aligned_depth_to_color/image_raw'
CAMERA_INFO_TOPIC = '/camera/camera/color/camera_info'
EE_POSE_TOPIC = '/end_effector_pose'
JOINT_STATE_TOPIC = '/joint_states_host'
PLAN_TOPIC = '/arm_target_trajectory'   # the A1 driver's planned EE trajectory (PoseArray)
ACTION_PLAN_TOPIC = '/rodyn/action_plan'  # Float32MultiArray [H, 8] plan (the predictor's default input)
GRIPPER_JOINT = 'gripper'

# Outputs of the predictor node.
FUTURE_TOPICS = {'image': '/rodyn/future_image', 'depth': '/rodyn/future_depth', 'mask': '/rodyn/future_mask'}
OUTPUT_CAMERA_INFO_TOPIC = '/rodyn/camera_info'
ROLLOUT_INFO_TOPIC = '/rodyn/rollout_info'
UNCERTAINTY_TOPIC = '/rodyn/future_uncertainty'    # 32FC1: per-pixel std of depth over the samples (samples > 1)
CANDIDATE_PLANS_TOPIC = '/rodyn/candidate_plans'   # Float32MultiArray [K, H, 8]: plans to score
PLAN_SCORES_TOPIC = '/rodyn/plan_scores'           # Float32MultiArray [K, 2]: predicted return, spread
ROBOT_DESCRIPTION_TOPIC = '/robot_description'   # std_msgs/String URDF, transient local (robot_state_publisher)
TF_STATIC_TOPIC = '/tf_static'
TF_TOPIC = '/tf'
WORLD_FRAME = 'world'
CAMERA_LINK_FRAME = 'camera_link'                  # realsense-ros' body frame (x forward, y left, z up)
CAMERA_OPTICAL_FRAME = 'camera_color_optical_frame'  # REP 103 optical frame: x right, y down, z forward
ROBOT_MASK_TOPIC = '/rodyn/robot_mask'  # mono8 robot mask from an external segmentation node (mask_source: topic)
