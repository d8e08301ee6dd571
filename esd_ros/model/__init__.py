"""Pure-numpy model of the paper's system (no ROS)."""
