"""The arm's own description: its model (URDF / MJCF, compiled by MuJoCo), forward kinematics, the camera's
place in the TF tree, and the robot mask rendered from them. Used by bag2dataset (bags without a mask topic),
the predictor node (mask_source: kinematic, joint-space plans) and the simulator's bags. No rclpy."""
