"""rclpy node shells over esd_ros.model, one node per module."""
