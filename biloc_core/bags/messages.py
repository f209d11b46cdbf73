"""The ROS 2 Jazzy typestore (rosbags) and builders for the messages BiLoc writes.

rosbags' ``Stores.LATEST`` is Kilted in 0.11: we pin Jazzy. tf2_msgs types exist in this typestore even though
rclpy's tf2_msgs is not on PyPI.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from biloc_core.geometry import as_f64, quat_normalize

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TF_MESSAGE)


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The rosbags typestore of ROS 2 Jazzy (created once; read-only afterwards)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_time(stamp_ns: int) -> Any:
    t = typestore().types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return t(sec=sec, nanosec=nsec)


def make_header(stamp_ns: int, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=make_time(stamp_ns), frame_id=frame_id)


def make_pose(t: np.ndarray, q: np.ndarray) -> Any:
    """geometry_msgs/Pose from translation (3,) and quaternion (w, x, y, z)."""
    types = typestore().types
    t, q = as_f64(t), quat_normalize(q)
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=types["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])),
    )


def make_transform_stamped(stamp_ns: int, parent: str, child: str, t: np.ndarray, q: np.ndarray) -> Any:
    types = typestore().types
    t, q = as_f64(t), quat_normalize(q)
    return types["geometry_msgs/msg/TransformStamped"](
        header=make_header(stamp_ns, parent),
        child_frame_id=child,
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=types["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])),
        ),
    )


def _vector3(v: np.ndarray | None) -> Any:
    v = np.zeros(3) if v is None else as_f64(v)
    return typestore().types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def make_odometry(
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    t: np.ndarray,
    q: np.ndarray,
    linear: np.ndarray | None = None,
    angular: np.ndarray | None = None,
    pose_covariance: np.ndarray | None = None,
) -> Any:
    """nav_msgs/Odometry; twist (m/s, rad/s) is in the child frame as REP 105 says."""
    types = typestore().types
    cov = np.zeros(36) if pose_covariance is None else as_f64(pose_covariance).reshape(36)
    return types[ODOMETRY](
        header=make_header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=make_pose(t, q), covariance=cov),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](
            twist=types["geometry_msgs/msg/Twist"](linear=_vector3(linear), angular=_vector3(angular)),
            covariance=np.zeros(36),
        ),
    )


def make_pose_cov_stamped(stamp_ns: int, frame_id: str, t: np.ndarray, q: np.ndarray, covariance: np.ndarray) -> Any:
    """geometry_msgs/PoseWithCovarianceStamped: pose t (3,) m, q (w, x, y, z) in ``frame_id``; covariance (6, 6)
    in ROS's convention (x, y, z, rotation about the frame's fixed X, Y, Z; m^2, rad^2), written row-major."""
    types = typestore().types
    return types[POSE_COV_STAMPED](
        header=make_header(stamp_ns, frame_id),
        pose=types["geometry_msgs/msg/PoseWithCovariance"](
            pose=make_pose(t, q), covariance=as_f64(covariance).reshape(36)
        ),
    )


def make_pose_array(stamp_ns: int, frame_id: str, t: np.ndarray, q: np.ndarray) -> Any:
    """geometry_msgs/PoseArray of K poses t (K, 3) m, q (K, 4) (w, x, y, z) in ``frame_id``."""
    return typestore().types[POSE_ARRAY](
        header=make_header(stamp_ns, frame_id), poses=[make_pose(ti, qi) for ti, qi in zip(t, q, strict=True)]
    )


def make_pointcloud2(
    stamp_ns: int,
    frame_id: str,
    fields: Any,
    point_step: int,
    data: np.ndarray,
    height: int = 1,
    width: int | None = None,
    is_dense: bool = True,
) -> Any:
    """sensor_msgs/PointCloud2 from packed bytes (see :func:`biloc_core.pointcloud.encode_xyzirt`)."""
    types = typestore().types
    pf = types["sensor_msgs/msg/PointField"]
    data = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    if width is None:
        width = data.size // point_step // max(height, 1)
    return types[POINTCLOUD2](
        header=make_header(stamp_ns, frame_id),
        height=int(height),
        width=int(width),
        fields=[pf(name=f.name, offset=int(f.offset), datatype=int(f.datatype), count=int(f.count)) for f in fields],
        is_bigendian=False,
        point_step=int(point_step),
        row_step=int(point_step) * int(width),
        data=data,
        is_dense=bool(is_dense),
    )
