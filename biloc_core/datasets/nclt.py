"""NCLT (University of Michigan North Campus Long-Term) -> ROS 2 bags.

Facts from the dataset's own documentation and sample readers (``read_vel_sync.py``, ``read_vel_hits.py``,
``read_ground_truth.py``) and its paper:

- ``velodyne_sync/<utime>.bin``: one revolution, records ``<H x, <H y, <H z, B intensity, B laser_id`` (8 bytes);
  metres = value * 0.005 - 100, the value UNSIGNED (reading it as int16 wraps every coordinate beyond ~63.8 m);
  the stamp is the file name in microseconds.
- ``velodyne_hits.bin``: packets of [4 x <H magic 44444, <I number of hits, <Q utime, 4 bytes padding] followed by
  that many 8-byte records as above.
- ``ground_truth/groundtruth_<date>.csv``: no header; utime, x, y, z, roll, pitch, yaw (m, rad); some rows NaN.
- Frames: world x north, y east, z down (NED); body x forward, y right, z down (FRD); the velodyne frame is the body
  turned by the extrinsic x_body_vel = (0.002, -0.004, -0.957) m, roll 0.807, pitch 0.166, yaw -90.703 deg,
  R = Rz Ry Rx. With yaw ~ -90 deg, the NCLT velodyne frame has x to the left, y forward, z down.

Output (see :mod:`.common`): the cloud in ``velodyne`` = (y, x, -z) of NCLT's velodyne frame (x forward, y left,
z up; a proper rotation); ring = the laser id through :data:`~.common.HDL32E_LASER_TO_RING`; ``/ground_truth``
map (ENU) -> base_link (FLU); ``/tf_static`` base_link -> velodyne with the exact extrinsic.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from biloc_core.bags.poses import PoseTrack
from biloc_core.datasets.common import (
    BASE_FRAME,
    MAP_FRAME,
    ConversionSummary,
    Scan,
    SequencePlan,
    first_existing,
    frd_extrinsic_to_flu,
    laser_to_ring,
    ned_frd_to_enu_flu,
    rotation_zyx,
)
from biloc_core.errors import DatasetError
from biloc_core.geometry import quat_from_euler

SCALE_M = 0.005
OFFSET_M = -100.0
RECORD = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])  # 8 bytes, no padding
HITS_MAGIC = 44444
HITS_HEADER = struct.Struct("<HHHHIQ4x")  # magic x4, number of hits, utime (us), padding: 24 bytes

# x_body_vel of the NCLT paper: translation (m) and roll, pitch, yaw (deg), R = Rz Ry Rx, FRD body.
BODY_TO_VELODYNE_XYZ = (0.002, -0.004, -0.957)
BODY_TO_VELODYNE_RPY_DEG = (0.807, 0.166, -90.703)
# p_out = VELODYNE_FIX @ p_nclt: NCLT velodyne (x left, y forward, z down) -> (x forward, y left, z up).
VELODYNE_FIX = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
SENSOR_FRAME = "velodyne"


@dataclass(frozen=True)
class NcltLayout:
    """Where one date's files are. ``sync_dir`` or ``hits_file`` may be None when absent."""

    date: str
    sync_dir: Path | None
    hits_file: Path | None
    ground_truth: Path


def _date_dirs(root: Path, date: str) -> list[Path]:
    """Folders that may hold a date's velodyne data, in the order they are tried."""
    cands = [
        root / "velodyne_data" / date,
        root / "velodyne_data" / f"{date}_vel" / date,
        root / "velodyne_data" / f"{date}_vel",
        root / date,
        root / f"{date}_vel" / date,
        root / f"{date}_vel",
        root / date / "velodyne_data" / date,
    ]
    if root.name in (date, f"{date}_vel"):
        cands.append(root)
    return cands


def locate(root: str | Path, date: str, source: str = "sync") -> NcltLayout:
    """Find a date's velodyne data and ground truth under ``root``.

    Accepted layouts (the download unpacked into ``root``, and the common variants):
    ``velodyne_data/<date>/velodyne_sync/*.bin`` (also ``<date>_vel``), ``<date>/velodyne_sync``, ``root`` being the
    date folder; ``velodyne_hits.bin`` beside ``velodyne_sync``; ``ground_truth/groundtruth_<date>.csv``,
    ``groundtruth_<date>.csv`` in the root or in the date folder.

    Raises:
        DatasetError: nothing found; the message lists every path looked for.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"NCLT root {root} is not a folder")
    if source not in ("sync", "hits"):
        raise DatasetError(f"NCLT scan source must be 'sync' or 'hits'; found {source!r}")
    dirs = _date_dirs(root, date)
    sync_dir: Path | None = None
    hits: Path | None = None
    if source == "sync":
        hits_there = [d / "velodyne_hits.bin" for d in dirs if (d / "velodyne_hits.bin").is_file()]
        hint = f" (found {hits_there[0]}: use --source hits)" if hits_there else ""
        sync_dir = first_existing([d / "velodyne_sync" for d in dirs], f"NCLT velodyne_sync folder of {date}{hint}")
    else:
        hits = first_existing([d / "velodyne_hits.bin" for d in dirs], f"NCLT velodyne_hits.bin of {date}", False)
    name = f"groundtruth_{date}.csv"
    gt_cands = [root / "ground_truth" / name, root / name]
    gt_cands += [d / name for d in dirs] + [d / "ground_truth" / name for d in dirs]
    gt = first_existing(gt_cands, f"NCLT ground truth of {date}", is_dir=False)
    return NcltLayout(date, sync_dir, hits, gt)


def decode_records(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Structured NCLT records (N,) of :data:`RECORD` -> xyz (N, 3) float64 m in NCLT's velodyne frame,
    intensity (N,) uint8, laser id (N,) uint8."""
    xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=1).astype(np.float64) * SCALE_M + OFFSET_M
    return xyz, raw["i"].copy(), raw["l"].copy()


def read_velodyne_sync(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ``velodyne_sync/<utime>.bin`` -> (xyz (N, 3) float64 m NCLT velodyne frame, intensity, laser id).

    Raises:
        DatasetError: a size that is not a whole number of 8-byte records.
    """
    data = Path(path).read_bytes()
    if len(data) % RECORD.itemsize:
        raise DatasetError(
            f"{path}: velodyne_sync files hold 8-byte records (<H x, <H y, <H z, B i, B l); "
            f"found {len(data)} bytes, not a multiple of 8"
        )
    return decode_records(np.frombuffer(data, dtype=RECORD))


def to_output_frame(xyz_nclt: np.ndarray) -> np.ndarray:
    """NCLT velodyne frame (N, 3) -> output sensor frame (x forward, y left, z up), float32."""
    return (np.asarray(xyz_nclt, np.float64) @ VELODYNE_FIX.T).astype(np.float32)


def read_ground_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``groundtruth_<date>.csv`` -> (utime (M,) int64 us, xyz (M, 3) m NED, rpy (M, 3) rad, rows dropped as NaN).

    Rows are sorted by time; repeated stamps keep the first row.

    Raises:
        DatasetError: not 7 comma-separated columns, or no finite row.
    """
    try:
        arr = np.loadtxt(path, delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: expected comma-separated rows utime,x,y,z,roll,pitch,yaw; {err}") from err
    if arr.shape[1] != 7:
        raise DatasetError(f"{path}: expected 7 columns utime,x,y,z,roll,pitch,yaw; found {arr.shape[1]}")
    finite = np.isfinite(arr).all(axis=1)
    arr = arr[finite]
    if arr.shape[0] == 0:
        raise DatasetError(f"{path}: no ground-truth row without NaN")
    utime = np.rint(arr[:, 0]).astype(np.int64)
    utime, first = np.unique(utime, return_index=True)
    arr = arr[first]
    return utime, arr[:, 1:4].copy(), arr[:, 4:7].copy(), int(np.count_nonzero(~finite))


def ground_truth_track(utime: np.ndarray, xyz_ned: np.ndarray, rpy: np.ndarray) -> PoseTrack:
    """NCLT body poses in the NED world -> map (ENU) -> base_link (FLU) track, stamps in ns."""
    t, q = ned_frd_to_enu_flu(xyz_ned, quat_from_euler(rpy[:, 0], rpy[:, 1], rpy[:, 2]))
    return PoseTrack(np.asarray(utime, np.int64) * 1000, t, q, MAP_FRAME, BASE_FRAME)


def base_to_velodyne() -> tuple[np.ndarray, np.ndarray]:
    """base_link (FLU) -> output velodyne frame, from x_body_vel: t = FRD_TO_FLU t_bv,
    R = FRD_TO_FLU R_bv VELODYNE_FIX^T (t = (0.002, 0.004, 0.957) m; R is 1.08 deg from identity)."""
    rpy = np.radians(BODY_TO_VELODYNE_RPY_DEG)
    return frd_extrinsic_to_flu(np.array(BODY_TO_VELODYNE_XYZ), rotation_zyx(*rpy), VELODYNE_FIX)


def _sync_scans(sync_dir: Path, summary: ConversionSummary) -> tuple[np.ndarray, list[Path]]:
    files: list[tuple[int, Path]] = []
    ignored = 0
    for p in sync_dir.iterdir():
        if p.suffix != ".bin":
            continue
        if p.stem.isdigit():
            files.append((int(p.stem), p))
        else:
            ignored += 1
    if ignored:
        summary.notes.append(f"{ignored} .bin files without a numeric microsecond name ignored")
    if not files:
        raise DatasetError(f"{sync_dir}: no <utime>.bin scan files")
    files.sort()
    return np.array([u for u, _ in files], np.int64) * 1000, [p for _, p in files]


def _scan_from_records(raw: np.ndarray, time: np.ndarray | None = None) -> Scan:
    xyz, inten, laser = decode_records(raw)
    return Scan(to_output_frame(xyz), inten.astype(np.float32), laser_to_ring(laser), time)


@dataclass(frozen=True)
class HitsIndex:
    """Packets of ``velodyne_hits.bin``: byte offset of their records, number of hits, utime (us); (P,) each."""

    offsets: np.ndarray
    counts: np.ndarray
    utimes: np.ndarray


def index_velodyne_hits(path: str | Path) -> HitsIndex:
    """Walk the packet headers of ``velodyne_hits.bin``.

    Raises:
        DatasetError: a header without the magic 44444 x 4, or a packet running past the end of the file.
    """
    data = np.memmap(path, dtype=np.uint8, mode="r")
    size = int(data.shape[0])
    buf = memoryview(data)
    offsets, counts, utimes = [], [], []
    pos = 0
    while pos < size:
        if pos + HITS_HEADER.size > size:
            raise DatasetError(f"{path}: truncated packet header at byte {pos} of {size}")
        m0, m1, m2, m3, n, utime = HITS_HEADER.unpack_from(buf, pos)
        if (m0, m1, m2, m3) != (HITS_MAGIC,) * 4:
            raise DatasetError(f"{path}: expected magic {HITS_MAGIC} x 4 at byte {pos}; found {(m0, m1, m2, m3)}")
        start = pos + HITS_HEADER.size
        pos = start + n * RECORD.itemsize
        if pos > size:
            raise DatasetError(f"{path}: packet at byte {start - HITS_HEADER.size} claims {n} hits past the end")
        offsets.append(start)
        counts.append(n)
        utimes.append(utime)
    return HitsIndex(np.array(offsets, np.int64), np.array(counts, np.int64), np.array(utimes, np.int64))


def group_revolutions(path: str | Path, index: HitsIndex) -> tuple[list[np.ndarray], int]:
    """Group packets into revolutions by the sensor's azimuth (one scan per 360 deg turn).

    The azimuth of a packet is that of its first hit in the horizontal plane (packets without hits, or whose first
    hit sits at the origin, are skipped); the rotation sense is taken from the data. The first revolution starts at the
    first packet; a last turn covering under 97% of 360 deg is left out.

    Returns:
        (packet index arrays, one per complete revolution; number of incomplete revolutions left out).
    """
    data = np.memmap(path, dtype=np.uint8, mode="r")
    nz = index.counts > 0
    o = index.offsets[nz]
    x_raw = data[o].astype(np.int64) | (data[o + 1].astype(np.int64) << 8)
    y_raw = data[o + 2].astype(np.int64) | (data[o + 3].astype(np.int64) << 8)
    origin = round(-OFFSET_M / SCALE_M)  # the stored value of 0 m
    az = np.zeros(index.offsets.shape[0])
    have = np.zeros(index.offsets.shape[0], bool)
    az[nz] = np.arctan2(y_raw - origin, x_raw - origin)  # the common scale factor does not change the angle
    have[nz] = (x_raw != origin) | (y_raw != origin)
    pk = np.nonzero(have)[0]
    if pk.size < 2:
        return ([pk] if pk.size else []), 0
    step = np.angle(np.exp(1j * np.diff(az[pk])))
    sense = 1.0 if np.median(step) >= 0 else -1.0
    cum = np.concatenate([[0.0], np.cumsum(step * sense)])
    rev = np.floor(cum / (2 * np.pi)).astype(np.int64)
    groups = [pk[rev == r] for r in np.unique(rev)]
    typical = float(np.median(np.abs(step)))
    cover = cum[rev == rev[-1]]
    if cover[-1] - cover[0] + typical < 0.97 * 2 * np.pi:
        return groups[:-1], 1
    return groups, 0


def plan_date(
    root: str | Path, date: str, *, source: str = "sync", max_gap_s: float = 0.25
) -> tuple[SequencePlan, ConversionSummary]:
    """Everything needed to write one NCLT date as a bag (scans are read lazily while writing).

    Args:
        source: ``sync`` (velodyne_sync, the scans the papers use) or ``hits`` (velodyne_hits.bin, cut into
            revolutions; adds per-point time relative to the stamp = the revolution's last packet).
    """
    layout = locate(root, date, source)
    summary = ConversionSummary(name=date, bag="")
    utime, xyz, rpy, n_nan = read_ground_truth(layout.ground_truth)
    summary.poses_read = int(utime.shape[0])
    summary.drop("ground-truth rows with NaN", n_nan)
    track = ground_truth_track(utime, xyz, rpy)
    if layout.sync_dir is not None:
        stamps, files = _sync_scans(layout.sync_dir, summary)

        def load(i: int) -> Scan | None:
            try:
                data = files[i].read_bytes()
            except OSError:
                return None
            if len(data) % RECORD.itemsize:
                raise DatasetError(f"{files[i]}: {len(data)} bytes is not a whole number of 8-byte records")
            summary.count_read("velodyne_sync")
            return _scan_from_records(np.frombuffer(data, dtype=RECORD))

    elif layout.hits_file is not None:
        hits_path = layout.hits_file
        index = index_velodyne_hits(hits_path)
        groups, n_incomplete = group_revolutions(hits_path, index)
        summary.drop("scans: incomplete last revolution of velodyne_hits.bin", n_incomplete)
        if not groups:
            raise DatasetError(f"{hits_path}: no complete revolution found")
        stamps = np.array([index.utimes[g[-1]] for g in groups], np.int64) * 1000
        summary.notes.append(f"{len(groups)} revolutions cut from {index.offsets.shape[0]} packets of {hits_path}")
        mm = np.memmap(hits_path, dtype=np.uint8, mode="r")

        def load(i: int) -> Scan | None:
            g = groups[i]
            summary.count_read("velodyne_hits revolution")
            recs = [mm[index.offsets[k] : index.offsets[k] + index.counts[k] * RECORD.itemsize].view(RECORD) for k in g]
            times = [np.full(index.counts[k], (index.utimes[k] - index.utimes[g[-1]]) * 1e-6) for k in g]
            return _scan_from_records(np.concatenate(recs), np.concatenate(times).astype(np.float32))

    else:  # pragma: no cover - locate() returns one of the two
        raise DatasetError(f"NCLT {date}: no scan source located")
    identity = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    plan = SequencePlan(date, stamps, load, track, identity, base_to_velodyne(), SENSOR_FRAME, max_gap_s)
    return plan, summary
