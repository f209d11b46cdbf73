"""What the dataset converters share: frame changes, the HDL-32E laser order, layout search, and bag writing.

Output conventions (``shared/DESIGN.md``):
- clouds in the sensor frame, z up, x forward, y left (the ROS velodyne driver's frame), ring 0 = lowest beam;
- ``/ground_truth`` nav_msgs/Odometry ``map`` -> ``base_link`` at every scan stamp, ``map`` ENU (REP 103: x east,
  y north, z up), ``base_link`` FLU (x forward, y left, z up);
- ``/tf_static`` ``base_link`` -> sensor.

NCLT and the Oxford SDK write NED worlds (x north, y east, z down) and FRD bodies (x forward, y right, z down).
:data:`NED_TO_ENU` and :data:`FRD_TO_FLU` are the two proper rotations that re-express them:
``p_enu = NED_TO_ENU @ p_ned`` and ``p_flu = FRD_TO_FLU @ p_frd``; a pose ``T_ned_frd`` becomes
``T_enu_flu = NED_TO_ENU @ T_ned_frd @ FRD_TO_FLU.T``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.bags.poses import PoseTrack
from biloc_core.errors import DatasetError
from biloc_core.geometry import (
    compose,
    matrix_to_pose,
    pose_to_matrix,
    quat_conj,
    quat_from_euler,
    quat_from_matrix,
    quat_mul,
    quat_normalize,
    quat_to_matrix,
)
from biloc_core.sensors import get_sensor

# p_enu = NED_TO_ENU @ p_ned: (north, east, down) -> (east, north, up). det = +1 (a 180 deg turn about (1, 1, 0)).
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# p_flu = FRD_TO_FLU @ p_frd: (forward, right, down) -> (forward, left, up). A 180 deg turn about x.
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
Q_NED_TO_ENU = quat_from_matrix(NED_TO_ENU)
Q_FRD_TO_FLU = quat_from_matrix(FRD_TO_FLU)

# HDL-32E laser id (firing order) -> ring (0 = lowest beam). The manual's elevation table interleaves the two
# banks: even laser 2k points at -30.67 + 4k/3 deg (ring k), odd laser 2k+1 at -9.33 + 4k/3 deg (ring 16 + k).
HDL32E_LASER_TO_RING = np.array(get_sensor("hdl32e").laser_to_ring, dtype=np.uint16)
for _const in (NED_TO_ENU, FRD_TO_FLU, Q_NED_TO_ENU, Q_FRD_TO_FLU, HDL32E_LASER_TO_RING):
    _const.setflags(write=False)
del _const

MAP_FRAME = "map"
BASE_FRAME = "base_link"
CLOUD_TOPIC = "/velodyne_points"
GT_TOPIC = "/ground_truth"


def laser_to_ring(laser_id: np.ndarray) -> np.ndarray:
    """HDL-32E laser ids (N,) (any integer or float type, values 0..31) -> rings (N,) uint16, ring 0 lowest.

    Raises:
        DatasetError: an id outside 0..31 or not integral.
    """
    ids = np.asarray(laser_id)
    if ids.size and ids.dtype.kind == "f":
        if not np.all(np.isfinite(ids)) or np.any(ids != np.rint(ids)):
            raise DatasetError("HDL-32E laser ids must be whole numbers 0..31; found non-integral values")
    ids = ids.astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() > 31):
        raise DatasetError(f"HDL-32E laser ids must lie in 0..31; found {int(ids.min())}..{int(ids.max())}")
    return HDL32E_LASER_TO_RING[ids]


def rotation_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (radians) -> (..., 3, 3), the Euler convention of NCLT and the Oxford SDK."""
    return quat_to_matrix(quat_from_euler(roll, pitch, yaw))


def ned_frd_to_enu_flu(t_ned: np.ndarray, q_ned_frd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses of an FRD body in a NED world (N, 3), (N, 4) -> poses of the FLU body in the ENU world.

    t_enu = NED_TO_ENU t_ned; q_enu_flu = q(NED_TO_ENU) * q_ned_frd * q(FRD_TO_FLU)^-1 (Hamilton, w first).
    """
    t = np.asarray(t_ned, np.float64) @ NED_TO_ENU.T
    q = quat_mul(quat_mul(Q_NED_TO_ENU, quat_normalize(q_ned_frd)), quat_conj(Q_FRD_TO_FLU))
    return t, quat_normalize(q)


def frd_extrinsic_to_flu(
    t_frd: np.ndarray, r_frd_sensor: np.ndarray, sensor_fix: np.ndarray, sensor_origin: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The base_link (FLU) -> output sensor transform from a dataset's FRD body -> dataset sensor extrinsic.

    Args:
        t_frd: (3,) sensor origin in the FRD body, metres. r_frd_sensor: (3, 3) rotation dataset sensor -> FRD body.
        sensor_fix: (3, 3) proper rotation with ``p_out = sensor_fix @ (p_dataset - sensor_origin)``.
        sensor_origin: (3,) the output frame's origin in dataset-sensor coordinates (default 0).

    Returns:
        (t (3,), q (4,)) mapping output-sensor points into base_link:
        ``p_base = FRD_TO_FLU (R (sensor_fix^T p_out + origin) + t)``.
    """
    origin = np.zeros(3) if sensor_origin is None else np.asarray(sensor_origin, np.float64)
    r = FRD_TO_FLU @ np.asarray(r_frd_sensor, np.float64) @ np.asarray(sensor_fix, np.float64).T
    t = FRD_TO_FLU @ (np.asarray(r_frd_sensor, np.float64) @ origin + np.asarray(t_frd, np.float64))
    return t, quat_from_matrix(r)


def first_existing(candidates: Sequence[Path], what: str, is_dir: bool = True) -> Path:
    """The first path of ``candidates`` that exists; else DatasetError naming everything that was looked for."""
    for c in candidates:
        if c.is_dir() if is_dir else c.is_file():
            return c
    looked = "\n  ".join(str(c) for c in candidates)
    raise DatasetError(f"{what} not found; looked for:\n  {looked}")


@dataclass
class Scan:
    """One scan in the OUTPUT sensor frame (z up, x forward, y left).

    Attributes:
        xyz: (N, 3) float32 metres. intensity: (N,) float32 or None. ring: (N,) uint16, 0 = lowest beam, or None.
        time: (N,) float32 seconds relative to the scan stamp (negative before it), or None.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None


@dataclass
class ConversionSummary:
    """What one sequence's conversion found, wrote and dropped (the CLI prints it; JSON-ready via to_dict)."""

    name: str
    bag: str
    scans_found: int = 0
    scans_written: int = 0
    points_written: int = 0
    poses_read: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    files_read: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    first_stamp_ns: int | None = None
    last_stamp_ns: int | None = None
    skipped_existing: bool = False

    def drop(self, reason: str, count: int = 1) -> None:
        if count:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(count)

    def count_read(self, kind: str) -> None:
        self.files_read[kind] = self.files_read.get(kind, 0) + 1

    @property
    def scans_dropped(self) -> int:
        return int(sum(v for k, v in self.dropped.items() if k.startswith("scan")))

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "bag": self.bag,
            "scans_found": self.scans_found,
            "scans_written": self.scans_written,
            "scans_dropped": self.scans_dropped,
            "points_written": self.points_written,
            "poses_read": self.poses_read,
            "dropped": dict(self.dropped),
            "files_read": dict(self.files_read),
            "notes": list(self.notes),
            "first_stamp_ns": self.first_stamp_ns,
            "last_stamp_ns": self.last_stamp_ns,
            "skipped_existing": self.skipped_existing,
        }


@dataclass(frozen=True)
class SequencePlan:
    """A sequence ready to be written: scan stamps, a scan loader and the ground truth.

    Attributes:
        name: bag name (the date or sequence).
        stamps_ns: (M,) int64 scan stamps, increasing.
        load_scan: index into ``stamps_ns`` -> Scan, or None when the scan file is missing or unreadable.
        track: poses of some frame X in ``map`` (ENU), float64, at their own stamps.
        x_to_base: (t, q) pose of base_link in X (identity when X is base_link); applied after interpolating X.
        base_to_sensor: (t, q) pose of the output sensor frame in base_link (written to /tf_static).
        sensor_frame: frame_id of the clouds.
        max_gap_s: the largest ground-truth gap interpolated across.
    """

    name: str
    stamps_ns: np.ndarray
    load_scan: Callable[[int], Scan | None]
    track: PoseTrack
    x_to_base: tuple[np.ndarray, np.ndarray]
    base_to_sensor: tuple[np.ndarray, np.ndarray]
    sensor_frame: str
    max_gap_s: float


def poses_at(plan: SequencePlan, summary: ConversionSummary) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """map -> base_link poses at the plan's scan stamps; counts the scans that cannot get one.

    Returns:
        t (M, 3), q (M, 4), valid (M,) bool.
    """
    stamps = np.asarray(plan.stamps_ns, np.int64)
    t_x, q_x, valid = plan.track.interpolate(stamps, max_gap_s=plan.max_gap_s)
    if len(plan.track):
        inside = (stamps >= plan.track.stamps_ns[0]) & (stamps <= plan.track.stamps_ns[-1])
    else:
        inside = np.zeros(stamps.shape[0], bool)
    summary.drop("scans outside the ground-truth time range", int(np.count_nonzero(~inside)))
    summary.drop(f"scans in a ground-truth gap > {plan.max_gap_s:g} s", int(np.count_nonzero(inside & ~valid)))
    t = np.full((stamps.shape[0], 3), np.nan)
    q = np.full((stamps.shape[0], 4), np.nan)
    if np.any(valid):
        t_b, q_b = plan.x_to_base
        t[valid], q[valid] = compose(
            t_x[valid],
            q_x[valid],
            np.broadcast_to(t_b, (int(valid.sum()), 3)),
            np.broadcast_to(q_b, (int(valid.sum()), 4)),
        )
    return t, q, valid


def write_plan(
    plan: SequencePlan,
    out_dir: str | Path,
    summary: ConversionSummary,
    *,
    storage: str = "sqlite3",
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> ConversionSummary:
    """Write one sequence as a ROS 2 bag ``out_dir/<plan.name>`` with the lead's BagWriter.

    The bag is first written to ``<name>.partial`` and renamed when complete, so an interrupted run leaves no
    half bag under the final name; an existing complete bag is kept (``skipped_existing``) unless ``overwrite``.
    ``progress(n)`` is called after every n scans handled (the CLI's progress bar).
    """
    from biloc_core.bags.writer import BagWriter

    final = Path(out_dir) / plan.name
    partial = Path(out_dir) / f"{plan.name}.partial"
    summary.bag = str(final)
    summary.scans_found = int(len(plan.stamps_ns))
    if final.exists() and not overwrite:
        summary.skipped_existing = True
        return summary
    if partial.exists():
        shutil.rmtree(partial)
    final.parent.mkdir(parents=True, exist_ok=True)
    t, q, valid = poses_at(plan, summary)
    if not np.any(valid):
        raise DatasetError(
            f"{plan.name}: none of the {len(plan.stamps_ns)} scans gets a ground-truth pose ({summary.dropped}); "
            f"ground truth {_range_text(plan.track.stamps_ns)}, scans {_range_text(plan.stamps_ns)}"
        )
    if progress is not None and np.count_nonzero(~valid):
        progress(int(np.count_nonzero(~valid)))
    first = int(plan.stamps_ns[np.argmax(valid)])
    with BagWriter(partial, storage=storage) as writer:
        t_s, q_s = plan.base_to_sensor
        writer.write_tf_static(first, [(BASE_FRAME, plan.sensor_frame, t_s, q_s)])
        for i in np.nonzero(valid)[0]:
            stamp = int(plan.stamps_ns[i])
            scan = plan.load_scan(int(i))
            if scan is None:
                summary.drop("scans with a missing or unreadable file")
            elif scan.xyz.shape[0] == 0:
                summary.drop("scans with no valid point")
            else:
                write_scan(writer, CLOUD_TOPIC, stamp, plan.sensor_frame, scan)
                writer.write_odometry(GT_TOPIC, stamp, MAP_FRAME, BASE_FRAME, t[i], q[i])
                summary.scans_written += 1
                summary.points_written += int(scan.xyz.shape[0])
                summary.first_stamp_ns = stamp if summary.first_stamp_ns is None else summary.first_stamp_ns
                summary.last_stamp_ns = stamp
            if progress is not None:
                progress(1)
    if summary.scans_written == 0:
        shutil.rmtree(partial, ignore_errors=True)
        raise DatasetError(f"{plan.name}: no scan could be written ({summary.dropped})")
    if final.exists():
        shutil.rmtree(final)
    partial.rename(final)
    return summary


def _range_text(stamps: np.ndarray) -> str:
    if len(stamps) == 0:
        return "empty"
    return f"{int(stamps[0]) * 1e-9:.3f}..{int(stamps[-1]) * 1e-9:.3f} s"


def write_scan(writer: Any, topic: str, stamp_ns: int, frame_id: str, scan: Scan) -> None:
    """One PointCloud2 on ``topic`` in the velodyne driver's layout, without the fields the scan lacks."""
    writer.write_cloud(topic, stamp_ns, frame_id, scan.xyz, scan.intensity, scan.ring, scan.time)


def se3(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    """4x4 transform from a translation (m) and roll, pitch, yaw (rad) with R = Rz Ry Rx."""
    return pose_to_matrix(np.asarray(xyz, np.float64), quat_from_euler(*np.asarray(rpy, np.float64)))


def pose_of(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, q) of a 4x4 transform."""
    return matrix_to_pose(np.asarray(matrix, np.float64))
