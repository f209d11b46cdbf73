"""sensor_msgs/PointCloud2 fields and bytes <-> NumPy arrays, without ROS.

Decoding reads fields by name, offset and datatype through one NumPy structured view of the buffer (no per-point
Python), so any driver's layout works: padding, both endiannesses, all eight PointField datatypes, organised clouds
(height > 1, e.g. Ouster 32 x 1024 with NaNs) and unorganised ones (height 1, e.g. the velodyne driver).

Recognised fields (first match wins):
- position: ``x``, ``y``, ``z`` (required);
- intensity: ``intensity`` or ``i``;
- ring: ``ring`` (any integer or float type). ``l`` (NCLT converters' laser id) is NOT a ring: laser ids are in
  firing order, not elevation order; the NCLT converter maps them;
- per-point time, normalised to float64 seconds relative to the header stamp:
  ``time`` (float seconds, relative: the velodyne driver stamps the LAST packet by default, so its times run about
  -0.1..0), ``t`` (uint32 nanoseconds, relative: Ouster), ``timestamp`` (absolute float64 in seconds or
  nanoseconds; the unit is told apart by comparing with the header stamp).
Points with a non-finite x, y or z are dropped and counted in :attr:`Cloud.n_nonfinite`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from biloc_core.errors import PointCloudError

try:  # C fast path for gathering float32 fields, built by setup.py (biloc_core/_projection.c)
    from biloc_core import _projection as _native
except ImportError:  # pragma: no cover - exercised where the extension is not built
    _native = None

# sensor_msgs/PointField datatype constants -> (numpy kind code, size in bytes)
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, tuple[str, int]] = {
    INT8: ("i1", 1),
    UINT8: ("u1", 1),
    INT16: ("i2", 2),
    UINT16: ("u2", 2),
    INT32: ("i4", 4),
    UINT32: ("u4", 4),
    FLOAT32: ("f4", 4),
    FLOAT64: ("f8", 8),
}
DATATYPE_NAMES = {
    INT8: "INT8",
    UINT8: "UINT8",
    INT16: "INT16",
    UINT16: "UINT16",
    INT32: "INT32",
    UINT32: "UINT32",
    FLOAT32: "FLOAT32",
    FLOAT64: "FLOAT64",
}

INTENSITY_NAMES = ("intensity", "i")
RING_NAMES = ("ring",)
TIME_NAMES = ("time", "t", "timestamp")


@dataclass(frozen=True)
class Field:
    """One sensor_msgs/PointField: byte offset within a point, datatype code (1..8) and element count."""

    name: str
    offset: int
    datatype: int
    count: int = 1

    @property
    def size(self) -> int:
        return DATATYPES[self.datatype][1] * max(self.count, 1)


@dataclass
class Cloud:
    """A decoded scan in the sensor frame.

    Attributes:
        xyz: (N, 3) float32, metres.
        intensity: (N,) float32 in the driver's units, or None.
        ring: (N,) int32 vendor ring number (Velodyne: 0 = lowest beam; Ouster: 0 = highest), or None.
        time: (N,) float64 seconds relative to the header stamp (may be negative), or None.
        row: (N,) int32 row of the organised cloud each point came from (all 0 when height == 1).
        n_nonfinite: points dropped because x, y or z was NaN or inf.
        height, width: the message's layout.
        field_names: names of all fields of the message, in offset order.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    time: np.ndarray | None
    row: np.ndarray
    n_nonfinite: int
    height: int
    width: int
    field_names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def _field_from(obj: Any) -> Field:
    if isinstance(obj, Field):
        return obj
    try:
        return Field(str(obj.name), int(obj.offset), int(obj.datatype), int(obj.count))
    except AttributeError as err:
        raise PointCloudError(f"a PointField needs name, offset, datatype and count; found {obj!r}") from err


def _find(fields: dict[str, Field], names: Sequence[str]) -> Field | None:
    for n in names:
        if n in fields:
            return fields[n]
    return None


def _check_layout(fields: list[Field], point_step: int, row_step: int, height: int, width: int, n_bytes: int) -> None:
    for name, value in (("point_step", point_step), ("row_step", row_step), ("height", height), ("width", width)):
        if value < 0:
            raise PointCloudError(f"{name} must be >= 0; found {value}")
    for f in fields:
        if f.datatype not in DATATYPES:
            raise PointCloudError(
                f"field {f.name!r} has unknown datatype {f.datatype}; expected one of 1..8 "
                f"({', '.join(DATATYPE_NAMES.values())})"
            )
        if f.offset < 0 or f.count < 0:
            raise PointCloudError(f"field {f.name!r} has negative offset or count ({f.offset}, {f.count})")
        end = f.offset + f.size
        if end > point_step:
            raise PointCloudError(
                f"point_step {point_step} is smaller than the fields: field {f.name!r} "
                f"({DATATYPE_NAMES[f.datatype]} x {f.count} at offset {f.offset}) ends at byte {end}"
            )
    if width > 0 and height > 0 and row_step < width * point_step:
        raise PointCloudError(
            f"row_step {row_step} is smaller than width x point_step = {width} x {point_step} = {width * point_step}"
        )
    need = row_step * height
    if n_bytes < need:
        raise PointCloudError(
            f"data has {n_bytes} bytes; expected at least row_step x height = {row_step} x {height} = {need}"
        )


def structured_dtype(fields: Sequence[Field], point_step: int, is_bigendian: bool) -> np.dtype:
    """A NumPy structured dtype of itemsize ``point_step`` holding ``fields`` at their offsets."""
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        code, _ = DATATYPES[f.datatype]
        fmt = order + code if f.count <= 1 else (order + code, (f.count,))
        names.append(f.name)
        formats.append(fmt)
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _scalar(arr: np.ndarray) -> np.ndarray:
    """The first element of a count > 1 field, else the field itself."""
    return arr[..., 0] if arr.ndim > 1 else arr


def decode_pointcloud2(
    fields: Sequence[Any],
    data: bytes | bytearray | memoryview | np.ndarray,
    *,
    point_step: int,
    row_step: int,
    height: int,
    width: int,
    is_bigendian: bool = False,
    stamp_ns: int | None = None,
) -> Cloud:
    """Decode PointCloud2 contents into a :class:`Cloud`.

    Args:
        fields: PointField-like objects (name, offset, datatype, count).
        data: the message's bytes (``height * row_step`` at least).
        stamp_ns: the header stamp in nanoseconds; needed only to normalise an absolute ``timestamp`` field.

    Raises:
        PointCloudError: missing x/y/z, short data, point_step smaller than the fields, unknown datatype,
            negative sizes, or an absolute time field without a header stamp.
    """
    flist = [_field_from(f) for f in fields]
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    _check_layout(flist, int(point_step), int(row_step), int(height), int(width), buf.size)
    by_name = {f.name: f for f in flist}
    missing = [n for n in ("x", "y", "z") if n not in by_name]
    if missing:
        raise PointCloudError(
            f"PointCloud2 needs fields x, y, z; missing {missing}; found fields {[f.name for f in flist]}"
        )
    f_int = _find(by_name, INTENSITY_NAMES)
    f_ring = _find(by_name, RING_NAMES)
    f_time = _find(by_name, TIME_NAMES)
    wanted = [by_name["x"], by_name["y"], by_name["z"]] + [f for f in (f_int, f_ring, f_time) if f is not None]
    dtype = structured_dtype(wanted, int(point_step), bool(is_bigendian))
    field_names = tuple(f.name for f in sorted(flist, key=lambda f: f.offset))

    n_pts = int(height) * int(width)
    if n_pts == 0:
        empty = np.zeros(0, np.float32)
        return Cloud(
            np.zeros((0, 3), np.float32),
            empty if f_int else None,
            np.zeros(0, np.int32) if f_ring else None,
            np.zeros(0) if f_time else None,
            np.zeros(0, np.int32),
            0,
            int(height),
            int(width),
            field_names,
        )
    rows = buf[: int(row_step) * int(height)].reshape(int(height), int(row_step))
    rows = rows[:, : int(width) * int(point_step)]
    if not rows.flags.c_contiguous:
        rows = np.ascontiguousarray(rows)
    pts = rows.reshape(-1).view(dtype)  # (height * width,) structured view, no copy when tightly packed

    xyz = _xyz(pts, rows.reshape(n_pts, int(point_step)), by_name, bool(is_bigendian))
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    finite = np.isfinite(x + y + z)  # NaN and inf propagate through the sum
    n_bad = int(n_pts - np.count_nonzero(finite))
    keep = None if n_bad == 0 else finite

    def take(a: np.ndarray) -> np.ndarray:
        return a if keep is None else a[keep]

    intensity = take(_scalar(pts[f_int.name]).astype(np.float32)) if f_int else None
    ring = None
    if f_ring is not None:
        r = _scalar(pts[f_ring.name])
        ring = take(np.rint(r).astype(np.int32) if r.dtype.kind == "f" else r.astype(np.int32))
    time = take(_normalise_time(f_time, _scalar(pts[f_time.name]), stamp_ns)) if f_time else None
    row = np.repeat(np.arange(int(height), dtype=np.int32), int(width))
    return Cloud(take(xyz), intensity, ring, time, take(row), n_bad, int(height), int(width), field_names)


def _xyz(pts: np.ndarray, raw: np.ndarray, by_name: dict[str, Field], big: bool) -> np.ndarray:
    """(N, 3) float32 positions; fast paths when x, y, z are native float32 (most drivers)."""
    fx, fy, fz = by_name["x"], by_name["y"], by_name["z"]
    if not big and all(f.datatype == FLOAT32 and f.count == 1 for f in (fx, fy, fz)):
        n, step = raw.shape
        if _native is not None and raw.flags.c_contiguous:
            out = np.empty((n, 3), np.float32)
            _native.gather_f32(raw, n, step, np.array([fx.offset, fy.offset, fz.offset], np.int32), out)
            return out
        if (fy.offset, fz.offset) == (fx.offset + 4, fx.offset + 8):
            return np.ascontiguousarray(raw[:, fx.offset : fx.offset + 12]).view(np.float32)
    return np.stack([_scalar(pts["x"]), _scalar(pts["y"]), _scalar(pts["z"])], axis=1).astype(np.float32)


def _normalise_time(field: Field, values: np.ndarray, stamp_ns: int | None) -> np.ndarray:
    """Per-point time -> float64 seconds relative to the header stamp."""
    if field.name == "t":  # Ouster: uint32 nanoseconds since the header stamp
        return values.astype(np.float64) * 1e-9
    if field.name == "time":  # velodyne driver: float seconds relative to the header stamp
        return values.astype(np.float64)
    # 'timestamp': absolute, seconds or nanoseconds
    if stamp_ns is None:
        raise PointCloudError("field 'timestamp' holds absolute times; a header stamp is needed to make them relative")
    v = values.astype(np.float64)
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        return np.full(v.shape, np.nan)
    ref = float(np.median(finite))
    stamp_s = stamp_ns * 1e-9
    if abs(ref - stamp_s) <= abs(ref * 1e-9 - stamp_s):  # seconds
        return v - stamp_s
    return (v - float(stamp_ns)) * 1e-9


UNKNOWN_CONVENTION = "unknown"


def sweep_convention(times_s: np.ndarray) -> str:
    """Whether a header stamp marks the sweep's start or end, from per-point times (s, relative to it, e.g.
    :attr:`Cloud.time`, or per-cloud medians): "start" if they run forward from the stamp (median > 0), "end" if they
    run up to it (median < 0), "unknown" without finite times or at a median of exactly 0."""
    t = np.asarray(times_s, np.float64)
    t = t[np.isfinite(t)]
    if t.size == 0:
        return UNKNOWN_CONVENTION
    med = float(np.median(t))
    return "start" if med > 0 else "end" if med < 0 else UNKNOWN_CONVENTION


def _buffer(data: Any) -> np.ndarray | bytes:
    """The message's bytes without a copy where the container exports a buffer (rclpy: array.array('B'))."""
    if isinstance(data, np.ndarray):
        return data
    try:
        return np.frombuffer(data, np.uint8)
    except TypeError:
        return bytes(data)


def decode_message(msg: Any) -> Cloud:
    """Decode any object with PointCloud2 attributes (a rosbags dataclass or an rclpy message)."""
    try:
        stamp = msg.header.stamp
        stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
        return decode_pointcloud2(
            msg.fields,
            _buffer(msg.data),
            point_step=int(msg.point_step),
            row_step=int(msg.row_step),
            height=int(msg.height),
            width=int(msg.width),
            is_bigendian=bool(msg.is_bigendian),
            stamp_ns=stamp_ns,
        )
    except AttributeError as err:
        raise PointCloudError(f"not a PointCloud2 message: {err}") from err


# The ROS velodyne driver's XYZIRT layout (velodyne_pointcloud PointcloudXYZIRT): tightly packed, 22 bytes.
VELODYNE_FIELDS: tuple[Field, ...] = (
    Field("x", 0, FLOAT32),
    Field("y", 4, FLOAT32),
    Field("z", 8, FLOAT32),
    Field("intensity", 12, FLOAT32),
    Field("ring", 16, UINT16),
    Field("time", 18, FLOAT32),
)
VELODYNE_POINT_STEP = 22


def encode_xyzirt(
    xyz: np.ndarray,
    intensity: np.ndarray | None = None,
    ring: np.ndarray | None = None,
    time: np.ndarray | None = None,
) -> tuple[tuple[Field, ...], int, np.ndarray]:
    """Pack points in the velodyne driver's layout, tightly packed: x, y, z, intensity FLOAT32, ring UINT16,
    time FLOAT32 (22 bytes a point with every field). A field given as None is left out, never filled with zeros:
    a cloud without rings must not claim ring 0.

    Args:
        xyz: (N, 3) metres; intensity: (N,) or None; ring: (N,) or None; time: (N,) seconds relative to the
        header stamp, or None.

    Returns:
        (fields, point_step, data) with data a uint8 array of N * point_step bytes.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PointCloudError(f"xyz must have shape (N, 3); found {xyz.shape}")
    n = xyz.shape[0]
    given = {"intensity": intensity, "ring": ring, "time": time}
    fields, offset = [], 0
    for f in VELODYNE_FIELDS:
        if f.name in given and given[f.name] is None:
            continue
        fields.append(Field(f.name, offset, f.datatype))
        offset += DATATYPES[f.datatype][1]
    out = np.zeros(n, structured_dtype(fields, offset, False))
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    for name, arr in given.items():
        if arr is not None:
            arr = np.asarray(arr)
            if arr.shape != (n,):
                raise PointCloudError(f"{name} must have shape ({n},); found {arr.shape}")
            out[name] = arr
    return tuple(fields), offset, out.view(np.uint8).reshape(-1)
