"""What the predictor node does, as plain modules without rclpy: input sync, context history, action plans,
mask extraction, running the world model, health statistics. The node (`rodyn_ros.nodes.predictor`) only
wires these to topics, parameters, timers and a worker thread."""
