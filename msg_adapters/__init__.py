"""ROS 2 messages <-> numpy arrays (no torch)."""
