"""Training clips: bag conversion, the zarr clip store, and the window reader. No rclpy in here."""
