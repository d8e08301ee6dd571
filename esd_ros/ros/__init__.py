"""The rclpy layer: nodes (one per file), the in-process graph, messages, QoS, replay."""
