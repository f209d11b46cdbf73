"""Raw PointCloud2 bytes (a ``raw=True`` subscription's CDR) -> header stamp, frame and a decoded
:class:`~biloc_core.pointcloud.Cloud`, or a typed :class:`MalformedCloud` naming the defect.

The CDR is read with rosbags' Jazzy typestore (a NumPy view of the data, ~0.1 ms for 1.5 MB; rclpy's own typed
deserialisation copies the data into an ``array.array``), the points with :func:`biloc_core.pointcloud.decode_message`,
which checks the layout (fields x, y, z present, known datatypes, point_step holding the fields, row_step >= width x
point_step, data long enough). Defect kinds, for the node's counters and warnings:

- ``cdr``: the bytes do not deserialise as a PointCloud2 (cut short, garbage);
- ``huge``: more than ``max_points`` points (height x width), refused before the points are touched;
- ``layout``: the PointCloud2 is well-formed CDR but its fields / steps / data do not describe a cloud.
"""

from __future__ import annotations

from dataclasses import dataclass

from biloc_core.bags.messages import POINTCLOUD2, stamp_to_ns, typestore
from biloc_core.errors import BilocError, PointCloudError
from biloc_core.pointcloud import Cloud, decode_message

DEFECTS = ("cdr", "huge", "layout")


class MalformedCloud(BilocError):
    """A cloud message the node cannot use; ``kind`` is one of :data:`DEFECTS`, ``stamp_ns`` / ``frame_id`` are
    known when the CDR header could be read."""

    def __init__(self, kind: str, detail: str, stamp_ns: int | None = None, frame_id: str = "") -> None:
        super().__init__(detail)
        self.kind = kind
        self.stamp_ns = stamp_ns
        self.frame_id = frame_id


@dataclass(frozen=True)
class CloudHeader:
    """What the node needs before decoding the points: header stamp (ns), frame_id and the message itself."""

    stamp_ns: int
    frame_id: str
    msg: object  # rosbags sensor_msgs/msg/PointCloud2 dataclass (data is a NumPy view of the received bytes)


def read_header(raw: bytes) -> CloudHeader:
    """Deserialise the CDR of a PointCloud2; raises :class:`MalformedCloud` (``cdr``) when it does not parse."""
    try:
        msg = typestore().deserialize_cdr(raw, POINTCLOUD2)
    except Exception as err:  # rosbags raises struct / index / value errors on bytes that are not this type
        raise MalformedCloud("cdr", f"not a PointCloud2 ({len(raw)} bytes): {type(err).__name__}: {err}") from err
    return CloudHeader(stamp_to_ns(msg.header.stamp), str(msg.header.frame_id), msg)


def decode_points(header: CloudHeader, max_points: int) -> Cloud:
    """The points of a deserialised cloud; raises :class:`MalformedCloud` (``huge`` or ``layout``)."""
    msg = header.msg
    n = int(msg.height) * int(msg.width)  # type: ignore[attr-defined]
    if n > max_points:
        raise MalformedCloud(
            "huge",
            f"{msg.height} x {msg.width} = {n} points > max_cloud_points {max_points}",  # type: ignore[attr-defined]
            header.stamp_ns,
            header.frame_id,
        )
    try:
        return decode_message(msg)
    except PointCloudError as err:
        raise MalformedCloud("layout", str(err), header.stamp_ns, header.frame_id) from err
