"""rodyn_ros: the RoDyn robot-dynamic 2.5D world model, served to a ROS 2 robot stack.

The ML core (`rodyn_ros.data`, and later model / train / eval) never imports rclpy; only the node modules do.
"""
__version__ = '0.1.0'
