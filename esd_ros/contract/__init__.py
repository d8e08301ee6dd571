"""ROS-free contract: topic names, types and QoS as data, node registry, run modes, exit codes."""
