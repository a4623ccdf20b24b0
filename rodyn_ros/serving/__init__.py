"""What the predictor node does, as plain modules without rclpy: typed parameters (`params`), checkpoint checks
(`compat`), input sync, context history, action plans, request gating (`gating`), mask extraction, running the
world model (`predictor_core`), health statistics and /diagnostics assembly (`diagnostics`). The node
(`rodyn_ros.nodes.predictor`) only wires these to topics, parameters, timers and a worker thread."""
