"""Benchmarks of the ROS layer (each module runs with ``python -m biloc_ros.benchmarks.<name>``)."""
