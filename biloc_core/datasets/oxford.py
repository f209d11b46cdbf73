"""Oxford Radar RobotCar -> ROS 2 bags.

Facts from the dataset's SDK (``python/velodyne.py``, ``transform.py``, ``interpolate_poses.py``,
``build_pointcloud.py``, ``extrinsics/*.txt``):

- ``velodyne_left/<timestamp>.bin``: float32, ``reshape(4, -1)`` -> rows x, y, z, intensity (all x first).
- ``velodyne_left/<timestamp>.png``: 8-bit grey image of 32 + 64 + 2 + 8 rows x N columns: intensities (32 rows,
  uint8), ranges (64 rows = 32 little-endian uint16 per column, x 0.002 m), azimuth (2 rows = one uint16, x 2 pi /
  36000 rad) and a per-column timestamp (8 rows = one int64, microseconds). Row k of ranges/intensities is the laser
  at the SDK elevation ``ELEVATIONS_RAD[k]``; returns at or below 1 m are invalid. The SDK's point:
  ``x = sin(az) cos(e) r, y = -cos(az) cos(e) r, z = sin(e) r - 0.090805`` (z down: ``e = -0.1862`` is the upper
  beam; the origin is the sensor base, 0.090805 m below the firing centre).
- ``velodyne_left.timestamps``: one line per scan, the first field its microsecond stamp.
- ``gps/ins.csv``: header line, then timestamp, ..., northing, easting, down, ..., roll, pitch, yaw; the SDK builds
  each pose with ``build_se3_transform([northing, easting, down, roll, pitch, yaw])`` (R = Rz Ry Rx), a NED world
  and an INS frame x forward, y right, z down, and interpolates (linear position, slerp rotation).
- extrinsics: one line ``x y z roll pitch yaw`` per sensor, the sensor's pose in the stereo camera frame
  (x forward, y right, z down). A lidar point reaches the world as ``T_world_ins inv(E_ins) E_lidar p``.

Output (see :mod:`.common`): clouds in ``velodyne_left`` = ``diag(-1, 1, -1) (p_sdk - (0, 0, -0.090805))``, i.e.
x forward, y left, z up for the SDK's mounting (yaw ~ 180 deg) with the origin at the firing centre, so that
atan2(z, hypot(x, y)) is exactly the beam's elevation; ring = 31 - png row; ``base_link`` = the stereo camera's
vehicle frame in FLU; ``map`` = ENU (x easting, y northing, z up), absolute UTM in float64.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from biloc_core.bags.poses import PoseTrack
from biloc_core.datasets.common import (
    FRD_TO_FLU,
    MAP_FRAME,
    ConversionSummary,
    Scan,
    SequencePlan,
    first_existing,
    frd_extrinsic_to_flu,
    ned_frd_to_enu_flu,
    pose_of,
    rotation_zyx,
    se3,
)
from biloc_core.errors import DatasetError
from biloc_core.geometry import quat_from_euler

RANGE_RESOLUTION_M = 0.002
MIN_RANGE_M = 1.0
FIRE_HEIGHT_M = 0.090805
# The SDK's hdl32e_elevations (rad), indexed by png row; its frame has z down, so row 0 is the highest beam.
ELEVATIONS_RAD = np.array(
    [
        -0.1862,
        -0.1628,
        -0.1396,
        -0.1164,
        -0.0930,
        -0.0698,
        -0.0466,
        -0.0232,
        0.0,
        0.0232,
        0.0466,
        0.0698,
        0.0930,
        0.1164,
        0.1396,
        0.1628,
        0.1862,
        0.2094,
        0.2327,
        0.2560,
        0.2793,
        0.3025,
        0.3259,
        0.3491,
        0.3723,
        0.3957,
        0.4189,
        0.4421,
        0.4655,
        0.4887,
        0.5119,
        0.5353,
    ]
)
PNG_ROWS = 32 + 64 + 2 + 8
# Extrinsics of the SDK's extrinsics/ folder: x y z (m) roll pitch yaw (rad), pose in the stereo camera frame.
DEFAULT_EXTRINSICS: dict[str, tuple[float, ...]] = {
    "velodyne_left": (-0.60072, -0.34077, -0.26837, -0.0053948, -0.041998, -3.1337),
    "velodyne_right": (-0.61153, 0.55676, -0.27023, 0.0027052, -0.041999, -3.1357),
    "ins": (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050),
}
# p_out = LIDAR_FIX @ (p_sdk - LIDAR_ORIGIN): SDK lidar frame (x back, y left, z down) -> x forward, y left, z up.
LIDAR_FIX = np.diag([-1.0, 1.0, -1.0])
LIDAR_ORIGIN = np.array([0.0, 0.0, -FIRE_HEIGHT_M])
# True elevation (rad, z up) of each ring 0 (lowest) .. 31: ring r is png row 31 - r.
RING_ELEVATIONS_RAD = -ELEVATIONS_RAD[::-1]
BIN_RING_TOLERANCE_DEG = 0.3
INS_COLUMNS = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")
LIDARS = ("velodyne_left", "velodyne_right")
SCAN_FORMATS = ("auto", "png", "bin")


@dataclass(frozen=True)
class OxfordLayout:
    """Where one sequence's files are (``timestamps`` None when the .timestamps file is absent)."""

    sequence: str
    folder: Path
    scan_dir: Path
    timestamps: Path | None
    ins: Path


def locate(root: str | Path, sequence: str, lidar: str = "velodyne_left") -> OxfordLayout:
    """Find a sequence: ``<root>/<seq>-radar-oxford-10k``, ``<root>/<seq>``, or ``root`` itself; inside it
    ``<lidar>/`` scans, ``<lidar>.timestamps`` and ``gps/ins.csv`` (or ``ins.csv``).

    Raises:
        DatasetError: nothing found; the message lists every path looked for.
    """
    root = Path(root)
    if lidar not in LIDARS:
        raise DatasetError(f"Oxford lidar must be one of {LIDARS}; found {lidar!r}")
    cands = [root / f"{sequence}-radar-oxford-10k", root / sequence]
    if root.name in (sequence, f"{sequence}-radar-oxford-10k"):
        cands.append(root)
    folder = first_existing([c / lidar for c in cands], f"Oxford {lidar} scan folder of {sequence}").parent
    ins = first_existing([folder / "gps" / "ins.csv", folder / "ins.csv"], f"Oxford INS of {sequence}", False)
    ts = folder / f"{lidar}.timestamps"
    return OxfordLayout(sequence, folder, folder / lidar, ts if ts.is_file() else None, ins)


def read_timestamps(path: str | Path) -> np.ndarray:
    """``<lidar>.timestamps`` -> (M,) int64 microseconds (first field of each non-empty line), sorted."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            out.append(int(parts[0]))
        except ValueError as err:
            raise DatasetError(f"{path}:{n}: expected '<microseconds> <chunk>'; found {line!r}") from err
    return np.unique(np.array(out, np.int64))


def read_ins(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``gps/ins.csv`` -> (utime (M,) int64, northing/easting/down (M, 3) float64, roll/pitch/yaw (M, 3) rad,
    rows dropped as non-finite). Columns are found by their header names.

    Raises:
        DatasetError: a missing column or an unparsable value.
    """
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in INS_COLUMNS if c not in header]
        if missing:
            raise DatasetError(f"{path}: INS header lacks {missing}; expected {list(INS_COLUMNS)}, found {header}")
        idx = [header.index(c) for c in INS_COLUMNS]
        rows = []
        for n, row in enumerate(reader, 2):
            if not row:
                continue
            try:
                rows.append([float(row[i]) for i in idx])
            except (ValueError, IndexError) as err:
                raise DatasetError(f"{path}:{n}: cannot read {list(INS_COLUMNS)} from {row}") from err
    arr = np.array(rows, np.float64).reshape(-1, 7)
    finite = np.isfinite(arr).all(axis=1)
    arr = arr[finite]
    if arr.shape[0] == 0:
        raise DatasetError(f"{path}: no INS row")
    utime, first = np.unique(np.rint(arr[:, 0]).astype(np.int64), return_index=True)
    arr = arr[first]
    return utime, arr[:, 1:4].copy(), arr[:, 4:7].copy(), int(np.count_nonzero(~finite))


def read_extrinsics(folder: str | Path | None, names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Extrinsics ``x y z roll pitch yaw`` of ``names`` from ``<folder>/<name>.txt``, else the SDK defaults.

    Returns:
        (name -> (6,) float64, notes saying where each came from).
    """
    out: dict[str, np.ndarray] = {}
    notes: list[str] = []
    for name in names:
        path = Path(folder) / f"{name}.txt" if folder is not None else None
        if path is not None and path.is_file():
            first = path.read_text().strip().splitlines()[0] if path.read_text().strip() else ""
            try:
                vals = np.array([float(v) for v in first.replace(",", " ").split()], np.float64)
            except ValueError as err:
                raise DatasetError(f"{path}: expected 'x y z roll pitch yaw'; found {first!r}") from err
            if vals.shape != (6,):
                raise DatasetError(f"{path}: expected 6 numbers x y z roll pitch yaw; found {vals.size}")
            out[name] = vals
            notes.append(f"extrinsic {name} from {path}")
        else:
            if folder is not None:
                raise DatasetError(f"extrinsics folder {folder} has no {name}.txt (expected 'x y z roll pitch yaw')")
            out[name] = np.array(DEFAULT_EXTRINSICS[name], np.float64)
            notes.append(f"extrinsic {name}: SDK default {DEFAULT_EXTRINSICS[name]}")
    return out, notes


def load_velodyne_binary(path: str | Path) -> np.ndarray:
    """``<timestamp>.bin`` -> (4, N) float32 rows x, y, z (SDK lidar frame, m) and intensity.

    Raises:
        DatasetError: a size that is not a whole number of 4 float32 per point.
    """
    data = np.fromfile(path, dtype="<f4")
    if data.size % 4:
        raise DatasetError(f"{path}: expected 4 x N float32 (x..., y..., z..., I...); found {data.size} values")
    return data.reshape(4, -1)


def load_velodyne_raw(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``<timestamp>.png`` -> ranges (32, N) m, intensities (32, N) uint8, azimuths (N,) rad, timestamps (N,) int64 us.

    Raises:
        DatasetError: not an 8-bit grey image with 106 rows.
    """
    from PIL import Image

    with Image.open(path) as img:
        if img.mode != "L":
            raise DatasetError(f"{path}: expected an 8-bit grey png; found mode {img.mode}")
        raw = np.asarray(img, dtype=np.uint8)
    if raw.ndim != 2 or raw.shape[0] != PNG_ROWS:
        raise DatasetError(
            f"{path}: expected {PNG_ROWS} rows (32 intensity, 64 range, 2 azimuth, 8 time); found shape {raw.shape}"
        )
    cols = np.ascontiguousarray(raw.T)  # (N, 106): one column's bytes contiguous
    intensities = raw[:32].copy()
    ranges = cols[:, 32:96].view("<u2").T.astype(np.float64) * RANGE_RESOLUTION_M
    azimuth = cols[:, 96:98].view("<u2")[:, 0].astype(np.float64) * (2 * np.pi / 36000.0)
    stamps = cols[:, 98:106].view("<i8")[:, 0].copy()
    return ranges, intensities, azimuth, stamps


def raw_to_scan(
    ranges: np.ndarray, intensities: np.ndarray, azimuth: np.ndarray, col_stamps_us: np.ndarray, stamp_us: int
) -> Scan:
    """Raw returns -> Scan in the output frame with exact rings and per-point time (valid: range > 1 m)."""
    valid = ranges > MIN_RANGE_M
    row, col = np.nonzero(valid)
    r = ranges[row, col]
    e = ELEVATIONS_RAD[row]
    xy = np.cos(e) * r
    # SDK frame minus the firing-centre origin, then LIDAR_FIX: x = -sin(az) xy, y = -cos(az) xy, z = -sin(e) r.
    xyz = np.stack([-np.sin(azimuth[col]) * xy, -np.cos(azimuth[col]) * xy, -np.sin(e) * r], axis=1)
    time = (col_stamps_us[col] - int(stamp_us)) * 1e-6
    return Scan(
        xyz.astype(np.float32),
        intensities[row, col].astype(np.float32),
        (31 - row).astype(np.uint16),
        time.astype(np.float32),
    )


def sdk_to_output(xyz_sdk: np.ndarray) -> np.ndarray:
    """SDK lidar-frame points (N, 3) -> output frame (N, 3) float64."""
    return (np.asarray(xyz_sdk, np.float64) - LIDAR_ORIGIN) @ LIDAR_FIX.T


def rings_from_elevation(xyz_out: np.ndarray, path: str | Path = "") -> np.ndarray:
    """Rings of output-frame points from their elevation: exact for clouds computed with the SDK's formula.

    Raises:
        DatasetError: a point further than 0.3 deg from every beam (the cloud was not made with the SDK's table).
    """
    el = np.arctan2(xyz_out[:, 2], np.hypot(xyz_out[:, 0], xyz_out[:, 1]))
    d = np.abs(el[:, None] - RING_ELEVATIONS_RAD[None, :])
    ring = np.argmin(d, axis=1)
    worst = float(np.degrees(d[np.arange(ring.size), ring].max())) if ring.size else 0.0
    if worst > BIN_RING_TOLERANCE_DEG:
        raise DatasetError(
            f"{path}: a point lies {worst:.2f} deg from the nearest HDL-32E beam (tolerance "
            f"{BIN_RING_TOLERANCE_DEG} deg), so rings cannot be recovered from elevation; convert the .png scans "
            "or pass --no-bin-rings"
        )
    return ring.astype(np.uint16)


def binary_to_scan(ptcld: np.ndarray, path: str | Path = "", with_rings: bool = True) -> Scan:
    """(4, N) SDK binary cloud -> Scan in the output frame; rings from elevation, no per-point time."""
    xyz = sdk_to_output(ptcld[:3].T)
    ok = np.isfinite(xyz).all(axis=1)
    xyz = xyz[ok]
    ring = rings_from_elevation(xyz, path) if with_rings else None
    return Scan(xyz.astype(np.float32), ptcld[3][ok].astype(np.float32), ring, None)


def ins_track(utime: np.ndarray, ned: np.ndarray, rpy: np.ndarray) -> PoseTrack:
    """INS poses (NED world, FRD INS) -> map (ENU) -> ins (FLU) track, stamps in ns."""
    t, q = ned_frd_to_enu_flu(ned, quat_from_euler(rpy[:, 0], rpy[:, 1], rpy[:, 2]))
    return PoseTrack(np.asarray(utime, np.int64) * 1000, t, q, MAP_FRAME, "ins")


def ins_to_base(ins_extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose of base_link (stereo camera frame, FLU) in the INS frame (FLU): C inv(E_ins) C^T, C = FRD_TO_FLU."""
    c4 = np.eye(4)
    c4[:3, :3] = FRD_TO_FLU
    return pose_of(c4 @ np.linalg.inv(se3(ins_extrinsic[:3], ins_extrinsic[3:])) @ c4.T)


def base_to_lidar(lidar_extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """base_link (FLU) -> output lidar frame: FRD_TO_FLU E_lidar [LIDAR_FIX^T | LIDAR_ORIGIN]."""
    return frd_extrinsic_to_flu(lidar_extrinsic[:3], rotation_zyx(*lidar_extrinsic[3:]), LIDAR_FIX, LIDAR_ORIGIN)


def plan_sequence(
    root: str | Path,
    sequence: str,
    *,
    lidar: str = "velodyne_left",
    scan_format: str = "auto",
    extrinsics_dir: str | Path | None = None,
    bin_rings: bool = True,
    max_gap_s: float = 0.25,
) -> tuple[SequencePlan, ConversionSummary]:
    """Everything needed to write one Oxford sequence as a bag (scans are read lazily while writing).

    Args:
        scan_format: ``png`` (raw scans: exact rings, per-point time), ``bin`` (SDK point clouds; rings from
            elevation), or ``auto`` (png where present, else bin).
        extrinsics_dir: a folder with ``<lidar>.txt`` and ``ins.txt``; None uses the SDK's values.
    """
    if scan_format not in SCAN_FORMATS:
        raise DatasetError(f"scan format must be one of {SCAN_FORMATS}; found {scan_format!r}")
    layout = locate(root, sequence, lidar)
    summary = ConversionSummary(name=sequence, bag="")
    ext, notes = read_extrinsics(extrinsics_dir, (lidar, "ins"))
    summary.notes.extend(notes)
    utime, ned, rpy, n_bad = read_ins(layout.ins)
    summary.poses_read = int(utime.shape[0])
    summary.drop("INS rows with non-finite values", n_bad)
    if layout.timestamps is not None:
        stamps_us = read_timestamps(layout.timestamps)
    else:
        stems = {p.stem for p in layout.scan_dir.iterdir() if p.suffix in (".png", ".bin") and p.stem.isdigit()}
        stamps_us = np.array(sorted(int(s) for s in stems), np.int64)
        summary.notes.append(f"no {lidar}.timestamps: stamps taken from the scan file names")
    if stamps_us.size == 0:
        raise DatasetError(f"{layout.scan_dir}: no scan stamps (no {lidar}.timestamps and no <stamp>.png/.bin)")

    def load(i: int) -> Scan | None:
        stamp = int(stamps_us[i])
        png, binf = layout.scan_dir / f"{stamp}.png", layout.scan_dir / f"{stamp}.bin"
        if scan_format in ("auto", "png") and png.is_file():
            summary.count_read("png")
            ranges, inten, az, col_ts = load_velodyne_raw(png)
            return raw_to_scan(ranges, inten, az, col_ts, stamp)
        if scan_format in ("auto", "bin") and binf.is_file():
            summary.count_read("bin")
            return binary_to_scan(load_velodyne_binary(binf), binf, bin_rings)
        return None

    plan = SequencePlan(
        sequence,
        stamps_us * 1000,
        load,
        ins_track(utime, ned, rpy),
        ins_to_base(ext["ins"]),
        base_to_lidar(ext[lidar]),
        lidar,
        max_gap_s,
    )
    return plan, summary
