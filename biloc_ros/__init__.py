"""rclpy layer of BiLoc-ROS: message <-> NumPy conversion and the localizer node."""
