"""rclpy node shells over esd_ros.core, one node per module."""
