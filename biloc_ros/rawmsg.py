"""Raw (serialized CDR) messages between rosbags and rclpy: message classes by type name, PointCloud2 CDR bytes,
bag QoS -> rclpy QoS, and the Fast DDS large shared-memory profile shipped with the package.

rclpy publishes ``bytes`` as they are (``Publisher.publish(raw)``) and a ``raw=True`` subscription hands the received
CDR bytes unchanged, so a ROS 2 bag's payloads go on the wire untouched; ``create_publisher`` / ``create_subscription``
still need the message class, which :func:`import_message_type` finds from the ``pkg/msg/Type`` name bags and the ROS
graph use.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from biloc_core.errors import BilocError

PACKAGE = "biloc_ros"
SHM_PROFILE_NAME = "fastdds_shm.xml"


class MessageTypeError(BilocError):
    """A message type whose Python package cannot be imported here (for example tf2_msgs on a pip-only install)."""


def import_message_type(typename: str) -> Any:
    """The rclpy message class of ``typename`` (``pkg/msg/Name``, as bags and ``get_topic_names_and_types`` spell it).

    Raises :class:`MessageTypeError` naming the missing package when it does not import.
    """
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise MessageTypeError(f"message type {typename!r}: expected 'package/msg/Name'")
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
    except ImportError as err:
        raise MessageTypeError(
            f"message type {typename}: its package {pkg!r} is not installed here (import {pkg}.{kind} failed: {err})"
        ) from err
    cls = getattr(module, name, None)
    if cls is None:
        raise MessageTypeError(f"message type {typename}: package {pkg!r} has no {kind} {name!r}")
    return cls


def cloud_cdr(
    stamp_ns: int,
    frame_id: str,
    xyz: Any,
    intensity: Any = None,
    ring: Any = None,
    time_s: Any = None,
) -> bytes:
    """A sensor_msgs/PointCloud2 as ROS 2 CDR bytes (what ``Publisher.publish(bytes)`` sends), in the velodyne
    driver's layout: xyz (N, 3) metres, intensity / ring / time_s (N,) (time in seconds after the stamp) or None
    (a None field is left out of the cloud). Built with the core's encoder (biloc_core.pointcloud.encode_xyzirt)."""
    from biloc_core.bags.messages import POINTCLOUD2, make_pointcloud2, typestore
    from biloc_core.pointcloud import encode_xyzirt

    fields, step, data = encode_xyzirt(xyz, intensity, ring, time_s)
    msg = make_pointcloud2(stamp_ns, frame_id, fields, step, data)
    return bytes(typestore().serialize_cdr(msg, POINTCLOUD2))


def qos_from_bag(profiles: Sequence[Any], default_depth: int = 10) -> Any:
    """The rclpy QoSProfile to replay a topic with, from the rosbags ``offered_qos_profiles`` it was recorded with.

    No recorded profile (ROS 1 bags, bags written without QoS): reliable, volatile, KEEP_LAST ``default_depth``.
    Otherwise: best effort if any recorded publisher was best effort (a reliable subscriber then never matched it
    either), transient local only if every recorded publisher was (``/tf_static``-style latched topics), and the
    largest recorded KEEP_LAST depth (``default_depth`` where none was recorded).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not profiles:
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=default_depth,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
    best_effort = any(p.reliability.name == "BEST_EFFORT" for p in profiles)
    latched = all(p.durability.name == "TRANSIENT_LOCAL" for p in profiles)
    depths = [int(p.depth) for p in profiles if p.history.name == "KEEP_LAST" and int(p.depth) > 0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(depths) if depths else default_depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def qos_to_bag(profile: Any) -> Any:
    """The rosbags ``Qos`` record of an rclpy QoSProfile (what ``record`` stores as the topic's offered QoS)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=int(profile.depth),
        reliability=(
            QosReliability.BEST_EFFORT if profile.reliability.name == "BEST_EFFORT" else QosReliability.RELIABLE
        ),
        durability=(
            QosDurability.TRANSIENT_LOCAL if profile.durability.name == "TRANSIENT_LOCAL" else QosDurability.VOLATILE
        ),
        deadline=zero,
        lifespan=zero,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=zero,
        avoid_ros_namespace_conventions=False,
    )


def shm_profile_path() -> Path | None:
    """The installed ``share/biloc_ros/config/fastdds_shm.xml`` (found through the ament index), else the source
    tree's ``config/fastdds_shm.xml``; None when neither exists."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            cand = Path(get_package_share_directory(PACKAGE)) / "config" / SHM_PROFILE_NAME
            if cand.is_file():
                return cand
        except (PackageNotFoundError, OSError, ValueError):
            pass
    except ImportError:
        pass
    cand = Path(__file__).resolve().parents[1] / "config" / SHM_PROFILE_NAME
    return cand if cand.is_file() else None


def use_shm_profile_by_default() -> Path | None:
    """Point Fast DDS at the large shared-memory profile unless the user chose a profile or another middleware.

    Must run before ``rclpy.init``. Returns the profile now in use by this process's choice, None when it left the
    environment alone (``FASTRTPS_DEFAULT_PROFILES_FILE`` / ``FASTDDS_DEFAULT_PROFILES_FILE`` already set, or
    ``RMW_IMPLEMENTATION`` naming a non-Fast-DDS rmw, or no profile installed).
    """
    if os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        return None
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") not in ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp"):
        return None
    path = shm_profile_path()
    if path is not None:
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
    return path
