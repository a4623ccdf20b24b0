"""ROS 2 nodes (rclpy): the predictor and the bag / dataset player. Only these modules import rclpy."""
