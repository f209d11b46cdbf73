"""Writing ROS 2 bags (rosbag2 version 9, sqlite3 or mcap) with rosbags' own writer."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from biloc_core.bags import messages as m
from biloc_core.errors import BagError
from biloc_core.pointcloud import encode_xyzirt

STORAGES = ("sqlite3", "mcap")


class BagWriter:
    """A ROS 2 bag being written; use as a context manager.

    Args:
        path: bag directory to create (must not exist).
        storage: "sqlite3" (default, what ``ros2 bag record`` writes) or "mcap".

    Stamps are int nanoseconds; the bag's receive time of each message is its header stamp.
    """

    def __init__(self, path: str | Path, storage: str = "sqlite3") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if storage not in STORAGES:
            raise BagError(f"storage must be one of {STORAGES}; found {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"bag path {self.path} already exists; the writer creates a new bag directory")
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        self._connections: dict[str, Any] = {}
        self._open = False

    def __enter__(self) -> BagWriter:
        self._writer.open()
        self._open = True
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        if self._open:
            self._writer.close()
            self._open = False

    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=m.typestore())
            self._connections[topic] = conn
        elif conn.msgtype != msgtype:
            raise BagError(f"topic {topic} was opened with type {conn.msgtype}; cannot write {msgtype} on it")
        return conn

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        """Serialise ``msg`` (a rosbags message dataclass of ``msgtype``) to CDR and write it at ``stamp_ns``."""
        if not self._open:
            raise BagError("BagWriter is not open; use it as a context manager")
        conn = self._connection(topic, msgtype)
        self._writer.write(conn, int(stamp_ns), m.typestore().serialize_cdr(msg, msgtype))

    def write_cloud(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        xyz: np.ndarray,
        intensity: np.ndarray | None = None,
        ring: np.ndarray | None = None,
        time: np.ndarray | None = None,
    ) -> None:
        """A PointCloud2 in the velodyne driver's XYZIRT layout (time in seconds relative to ``stamp_ns``); fields given
        as None are left out of the message."""
        fields, step, data = encode_xyzirt(xyz, intensity, ring, time)
        msg = m.make_pointcloud2(stamp_ns, frame_id, fields, step, data, is_dense=bool(np.isfinite(xyz).all()))
        self.write_raw(topic, m.POINTCLOUD2, stamp_ns, msg)

    def write_odometry(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        child_frame_id: str,
        t: np.ndarray,
        q: np.ndarray,
        linear: np.ndarray | None = None,
        angular: np.ndarray | None = None,
    ) -> None:
        """nav_msgs/Odometry: pose of ``child_frame_id`` in ``frame_id``; q is (w, x, y, z)."""
        msg = m.make_odometry(stamp_ns, frame_id, child_frame_id, t, q, linear, angular)
        self.write_raw(topic, m.ODOMETRY, stamp_ns, msg)

    def write_pose_stamped(self, topic: str, stamp_ns: int, frame_id: str, t: np.ndarray, q: np.ndarray) -> None:
        msg = m.typestore().types[m.POSE_STAMPED](header=m.make_header(stamp_ns, frame_id), pose=m.make_pose(t, q))
        self.write_raw(topic, m.POSE_STAMPED, stamp_ns, msg)

    def write_tf(
        self, stamp_ns: int, transforms: Iterable[tuple[str, str, np.ndarray, np.ndarray]], topic: str = "/tf"
    ) -> None:
        """tf2_msgs/TFMessage of (parent, child, t, q) transforms stamped ``stamp_ns``."""
        tfs = [m.make_transform_stamped(stamp_ns, p, c, t, q) for p, c, t, q in transforms]
        self.write_raw(topic, m.TF_MESSAGE, stamp_ns, m.typestore().types[m.TF_MESSAGE](transforms=tfs))

    def write_tf_static(self, stamp_ns: int, transforms: Iterable[tuple[str, str, np.ndarray, np.ndarray]]) -> None:
        """Static transforms (parent, child, t, q) on /tf_static."""
        self.write_tf(stamp_ns, transforms, topic="/tf_static")
