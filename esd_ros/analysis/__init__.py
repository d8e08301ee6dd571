"""ROS-free analysis: verification, figures, the Monte Carlo maths."""
