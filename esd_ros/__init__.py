"""esd_ros: CBF safety-critical control for robotic ESD."""
