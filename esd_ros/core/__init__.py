"""ROS-free core: the paper's math, the per-tick stages, the watchdog and the brake."""
