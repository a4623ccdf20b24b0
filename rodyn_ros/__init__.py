"""rodyn_ros: the RoDyn robot-dynamic 2.5D world model, served to a ROS 2 robot stack.

The ML core (`rodyn_ros.data`, `model`, `runtime`, `train`, `eval`, `sim`) never imports rclpy; only
`rodyn_ros.nodes` does. Serving (`serving`, `nodes`) never imports the training code.
"""
__version__ = '0.1.0'
