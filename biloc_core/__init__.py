"""BiLoc core: ROS-free model, kernels, projection, bag I/O, training and evaluation."""
