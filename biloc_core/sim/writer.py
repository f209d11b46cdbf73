"""Writing one sim-town drive as a ROS 2 bag through :class:`biloc_core.bags.writer.BagWriter`.

Topics (the project's bag conventions):
- ``/velodyne_points`` sensor_msgs/PointCloud2, frame ``velodyne``, XYZIRT (x, y, z, intensity FLOAT32, ring UINT16,
  time FLOAT32 s after the header stamp = the sweep start);
- ``/ground_truth`` nav_msgs/Odometry, ``map`` -> ``base_link`` (ENU, z up), with twist in base_link;
- ``/tf_static`` base_link -> velodyne (the extrinsic).
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType

import numpy as np

from biloc_core.bags.writer import BagWriter
from biloc_core.geometry import quat_from_euler

CLOUD_TOPIC = "/velodyne_points"
GT_TOPIC = "/ground_truth"
SENSOR_FRAME = "velodyne"
MAP_FRAME = "map"
BASE_FRAME = "base_link"


class DriveBagWriter:
    """A drive's bag being written (context manager).

    Args:
        path: bag directory (must not exist); storage: "sqlite3" or "mcap".
    """

    def __init__(self, path: str | Path, storage: str = "sqlite3") -> None:
        self._bag = BagWriter(path, storage=storage)

    def __enter__(self) -> DriveBagWriter:
        self._bag.__enter__()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._bag.__exit__(exc_type, exc, tb)

    def extrinsic(self, stamp_ns: int, t: np.ndarray, q: np.ndarray) -> None:
        """base_link -> velodyne on /tf_static; t (3,) m, q (4,) (w, x, y, z)."""
        self._bag.write_tf_static(stamp_ns, [(BASE_FRAME, SENSOR_FRAME, t, q)])

    def ground_truth(
        self, stamp_ns: int, xy: np.ndarray, yaw: float, pitch: float, roll: float, speed: float, yaw_rate: float
    ) -> None:
        """One base_link pose in map (z = 0 on the flat district) with its body-frame twist."""
        t = np.array([xy[0], xy[1], 0.0], np.float64)
        q = quat_from_euler(roll, pitch, yaw)
        self._bag.write_odometry(
            GT_TOPIC,
            stamp_ns,
            MAP_FRAME,
            BASE_FRAME,
            t,
            q,
            linear=np.array([speed, 0.0, 0.0]),
            angular=np.array([0.0, 0.0, yaw_rate]),
        )

    def cloud(self, stamp_ns: int, xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray, time: np.ndarray) -> None:
        """One sweep; ``stamp_ns`` = sweep start, ``time`` (N,) s after it."""
        self._bag.write_cloud(CLOUD_TOPIC, stamp_ns, SENSOR_FRAME, xyz, intensity, ring, time)
