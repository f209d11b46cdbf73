"""Raw datasets -> ROS 2 bags in BiLoc's conventions (``shared/DESIGN.md``).

- :mod:`.common`: frame changes (NED -> ENU, FRD -> FLU), the HDL-32E laser order, the one bag-writing path.
- :mod:`.nclt`: NCLT ``velodyne_sync`` / ``velodyne_hits.bin`` + ``groundtruth_<date>.csv``.
- :mod:`.oxford`: Oxford Radar RobotCar ``velodyne_left|right`` (.png raw or .bin) + ``gps/ins.csv`` + extrinsics.
- :mod:`.community`: bags made by community tools (ROS 1 or 2; fields ``i``, ``l``) rewritten to XYZIRT.
- :mod:`.splits`: the papers' train/test splits as named presets.
"""
