"""Bags: the reader (any rosbag2 MCAP), the writer (CRCs on). No rclpy."""
