"""Bag I/O with the pure-Python rosbags library: ROS 1 ``.bag`` and ROS 2 bags (sqlite3, mcap).

- :mod:`.messages`: the ROS 2 Jazzy typestore and builders of the messages we write.
- :mod:`.reader`: topics, counts and PointCloud2 iteration.
- :mod:`.poses`: ground-truth tracks from Odometry / PoseStamped / PoseWithCovarianceStamped / TF, static
  extrinsics from /tf_static, interpolation to cloud stamps.
- :mod:`.writer`: :class:`~biloc_core.bags.writer.BagWriter` for tests, the simulator and the converters.
"""
