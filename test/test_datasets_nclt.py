"""NCLT -> bag: tiny datasets in the published binary/CSV formats, converted and read back value by value.

The expected values below are derived by hand from NCLT's documentation and sample readers (read_vel_sync.py:
``<H x, <H y, <H z, B i, B l``, metres = v * 0.005 - 100; read_vel_hits.py: packet header magic 44444 x 4, <I
count, <Q utime, 4 padding bytes; read_ground_truth.py: "NED (North, East, Down)"), the paper's body -> velodyne
extrinsic (R = Rz Ry Rx, as its ssc_to_homo) and the HDL-32E manual's laser elevation table -- not from the
converter's own constants.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from biloc_core.bags.poses import lookup_transform, read_pose_track, read_static_transforms
from biloc_core.bags.reader import iter_clouds, open_bag, topics
from biloc_core.cli import main
from biloc_core.datasets import common, nclt, splits
from biloc_core.errors import ConfigError, DatasetError
from biloc_core.geometry import euler_from_quat, quat_to_matrix
from biloc_core.sensors import SENSORS

# HDL-32E manual, laser id 0..31 in firing order -> vertical angle (deg): the two banks interleave.
HDL32E_MANUAL_ELEVATIONS = [
    -30.67,
    -9.33,
    -29.33,
    -8.00,
    -28.00,
    -6.67,
    -26.67,
    -5.33,
    -25.33,
    -4.00,
    -24.00,
    -2.67,
    -22.67,
    -1.33,
    -21.33,
    0.00,
    -20.00,
    1.33,
    -18.67,
    2.67,
    -17.33,
    4.00,
    -16.00,
    5.33,
    -14.67,
    6.67,
    -13.33,
    8.00,
    -12.00,
    9.33,
    -10.67,
    10.67,
]
T0 = 1326031000000000  # utime (us) of the first ground-truth row


def ssc_to_homo(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """NCLT's 6-DOF convention (angles rad): H = [Rz(yaw) Ry(pitch) Rx(roll) | t]; maps child into parent."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    h = np.eye(4)
    h[:3, :3] = rz @ ry @ rx
    h[:3, 3] = (x, y, z)
    return h


H_BODY_VEL = ssc_to_homo(0.002, -0.004, -0.957, *np.radians([0.807, 0.166, -90.703]))


def quantize(xyz_m: np.ndarray) -> np.ndarray:
    """Metres -> the stored uint16 (inverse of read_vel_sync.py's convert)."""
    v = np.rint((np.asarray(xyz_m) + 100.0) / 0.005)
    assert v.min() >= 0 and v.max() <= 65535
    return v.astype(np.uint16)


def records(xyz_m: np.ndarray, intensity: np.ndarray, laser: np.ndarray) -> bytes:
    rec = np.zeros(len(xyz_m), dtype=[("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    q = quantize(xyz_m)
    rec["x"], rec["y"], rec["z"], rec["i"], rec["l"] = q[:, 0], q[:, 1], q[:, 2], intensity, laser
    return rec.tobytes()


def write_gt(path: Path, rows: list[tuple[float, ...]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "".join(",".join("nan" if isinstance(v, float) and math.isnan(v) else repr(v) for v in r) + "\n" for r in rows)
    )


# A static world in NCLT's NED frame: a wall 80 m north (so velodyne x/y values exceed 63.84 m, i.e. stored
# uint16 > 32767), poles around the route, ground points.
WORLD_NED = np.array(
    [[80.0, e, -h] for e in (-10.0, 0.0, 15.0) for h in (0.5, 3.0)]
    + [[20.0, 30.0, -1.0], [35.0, -12.0, -2.5], [5.0, 40.0, 0.2], [-20.0, -25.0, -4.0], [60.0, 45.0, -0.7]]
)
# Body poses (NED): (utime offset us, x, y, z, roll, pitch, yaw).
POSES = [
    (0, 10.0, 20.0, -0.5, 0.02, -0.03, 0.3),
    (100_000, 12.0, 21.5, -0.4, -0.01, 0.02, 0.9),
    (200_000, 15.0, 24.0, -0.6, 0.03, 0.01, -1.2),
]


def make_nclt(root: Path, date: str = "2012-01-22", layout: str = "download") -> dict:
    """velodyne_sync scans of WORLD_NED seen from POSES, and a ground-truth CSV with a NaN row.

    Returns the expected values: per written scan stamp (ns) the world points it saw.
    """
    vel_root = root / "velodyne_data" / date if layout == "download" else root / date
    sync = vel_root / "velodyne_sync"
    sync.mkdir(parents=True)
    gt_rows: list[tuple[float, ...]] = []
    for dt, *p in POSES:
        gt_rows.append((T0 + dt, *p))
    # 100 Hz rows between the poses would interpolate; we only add a NaN row (dropped) and an early row
    gt_rows.insert(1, (T0 + 50_000, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan))
    gt_path = (
        root / "ground_truth" / f"groundtruth_{date}.csv"
        if layout == "download"
        else vel_root / (f"groundtruth_{date}.csv")
    )
    write_gt(gt_path, gt_rows)
    expected = {}
    rng = np.random.default_rng(0)
    for dt, *p in POSES:
        h_world_vel = ssc_to_homo(*p) @ H_BODY_VEL
        pts = (np.linalg.inv(h_world_vel) @ np.c_[WORLD_NED, np.ones(len(WORLD_NED))].T).T[:, :3]
        inten = rng.integers(0, 256, len(pts)).astype(np.uint8)
        laser = rng.integers(0, 32, len(pts)).astype(np.uint8)
        (sync / f"{T0 + dt}.bin").write_bytes(records(pts, inten, laser))
        expected[(T0 + dt) * 1000] = (pts, inten, laser)
    # a scan before the ground truth starts: dropped and counted
    (sync / f"{T0 - 300_000}.bin").write_bytes(records(np.zeros((2, 3)), np.zeros(2, np.uint8), np.zeros(2, np.uint8)))
    return expected


def read_bag(bag: Path) -> tuple[dict[int, object], object, tuple[np.ndarray, np.ndarray], dict]:
    with open_bag(bag) as reader:
        clouds = {stamp: (frame, cloud) for stamp, frame, cloud in iter_clouds(reader, "/velodyne_points")}
        track = read_pose_track(reader, "/ground_truth")
        static = read_static_transforms(reader)
        tops = {t.name: (t.msgtype, t.count) for t in topics(reader)}
    return clouds, track, lookup_transform(static, "base_link", "velodyne"), tops


def test_raw_record_decoding_by_hand(tmp_path: Path) -> None:
    # x = 40000 (> 32767): read_vel_sync.py gives 40000 * 0.005 - 100 = 100.0 m; int16 would give -227.68 m.
    # y = 20400 -> 2.0 m, z = 19000 -> -5.0 m (NCLT z points down: 5 m above the sensor); laser 1 -> -9.33 deg.
    rec = struct.pack("<HHHBB", 40000, 20400, 19000, 77, 1) + struct.pack("<HHHBB", 20000, 20000, 20000, 3, 30)
    f = tmp_path / "1.bin"
    f.write_bytes(rec)
    xyz, inten, laser = nclt.read_velodyne_sync(f)
    np.testing.assert_allclose(xyz, [[100.0, 2.0, -5.0], [0.0, 0.0, 0.0]], atol=1e-12)
    assert inten.tolist() == [77, 3] and laser.tolist() == [1, 30]
    # output frame (x forward, y left, z up) = (y, x, -z) of NCLT's velodyne frame (x left, y forward, z down)
    np.testing.assert_allclose(nclt.to_output_frame(xyz)[0], [2.0, 100.0, 5.0], atol=1e-5)
    # laser 1 (-9.33 deg) has 16 beams below it -> ring 16; laser 30 (-10.67 deg) -> ring 15
    assert common.laser_to_ring(laser).tolist() == [16, 15]
    f.write_bytes(rec[:-3])
    with pytest.raises(DatasetError, match="multiple of 8"):
        nclt.read_velodyne_sync(f)


def test_laser_to_ring_matches_hdl32e_manual_and_preset() -> None:
    manual = np.array(HDL32E_MANUAL_ELEVATIONS)
    rings = common.laser_to_ring(np.arange(32))
    assert sorted(rings.tolist()) == list(range(32))
    # ring order is elevation order, and the sensors.py preset (indexed by ring) has the manual's angle
    assert np.all(np.diff(manual[np.argsort(rings)]) > 0)
    preset = np.array(SENSORS["hdl32e"].ring_elevations_deg)
    np.testing.assert_allclose(preset[rings], manual, atol=0.011)
    assert common.laser_to_ring(np.array([3.0, 4.0])).tolist() == [17, 2]
    with pytest.raises(DatasetError, match="0..31"):
        common.laser_to_ring(np.array([32]))
    with pytest.raises(DatasetError, match="whole numbers"):
        common.laser_to_ring(np.array([1.5]))


def test_ground_truth_ned_to_enu_by_hand(tmp_path: Path) -> None:
    # NED position (north 10, east 20, down -0.5) -> ENU (20, 10, 0.5). Heading 0.3 rad clockwise from north is
    # pi/2 - 0.3 counter-clockwise from east; FRD roll r -> FLU roll r, FRD pitch p (nose up) -> FLU pitch -p.
    gt = tmp_path / "gt.csv"
    write_gt(gt, [(T0, 10.0, 20.0, -0.5, 0.02, -0.03, 0.3), (T0 + 1, math.nan, 0, 0, 0, 0, 0)])
    utime, xyz, rpy, n_nan = nclt.read_ground_truth(gt)
    assert n_nan == 1 and utime.tolist() == [T0]
    track = nclt.ground_truth_track(utime, xyz, rpy)
    np.testing.assert_allclose(track.t[0], [20.0, 10.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(euler_from_quat(track.q[0]), [0.02, 0.03, math.pi / 2 - 0.3], atol=1e-12)
    assert track.stamps_ns[0] == T0 * 1000


def test_extrinsic_by_hand() -> None:
    t, q = nclt.base_to_velodyne()
    # FRD -> FLU flips y and z of (0.002, -0.004, -0.957): the (0.002, 0.004, 0.957) nclt2ros also publishes.
    np.testing.assert_allclose(t, [0.002, 0.004, 0.957], atol=1e-12)
    # the velodyne (x forward, y left, z up) differs from base_link only by the small angles left after the
    # -90 deg yaw: |(0.807, 0.166, 0.703)| = 1.083 deg to first order
    r = quat_to_matrix(q)
    assert abs(np.degrees(np.arccos((np.trace(r) - 1) / 2)) - 1.083) < 0.01
    # exact: R = FLU<-FRD * R_body_vel * (out<-nclt)^T with R_body_vel from ssc_to_homo
    flu = np.diag([1.0, -1.0, -1.0])
    fix = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    np.testing.assert_allclose(r, flu @ H_BODY_VEL[:3, :3] @ fix.T, atol=1e-12)


@pytest.mark.parametrize("layout", ["download", "flat"])
def test_convert_static_world_lands_on_one_map_point(tmp_path: Path, layout: str) -> None:
    root = tmp_path / "nclt"
    expected = make_nclt(root, layout=layout)
    out = tmp_path / "bags"
    rc = main(["convert", "nclt", "--root", str(root), "--date", "2012-01-22", "--out", str(out)])
    assert rc == 0
    clouds, track, (t_bs, q_bs), tops = read_bag(out / "2012-01-22")
    assert tops["/velodyne_points"] == ("sensor_msgs/msg/PointCloud2", 3)
    assert tops["/ground_truth"] == ("nav_msgs/msg/Odometry", 3)
    assert tops["/tf_static"][0] == "tf2_msgs/msg/TFMessage"
    assert sorted(clouds) == sorted(expected)  # the early scan (before the ground truth) is not written
    world_enu = WORLD_NED[:, [1, 0, 2]] * [1, 1, -1]
    assert max(int(quantize(pts).max()) for pts, _, _ in expected.values()) > 32767
    r_bs = quat_to_matrix(q_bs)
    for stamp, (pts, inten, laser) in expected.items():
        frame, cloud = clouds[stamp]
        assert frame == "velodyne"
        assert cloud.field_names == ("x", "y", "z", "intensity", "ring")  # velodyne_sync has no per-point time
        assert cloud.time is None
        # value by value: (y, x, -z) of the quantised NCLT point, intensity, ring from the laser id
        stored = quantize(pts).astype(np.float64) * 0.005 - 100.0
        np.testing.assert_allclose(cloud.xyz, stored[:, [1, 0, 2]] * [1, 1, -1], atol=2e-5)
        np.testing.assert_array_equal(cloud.intensity, inten.astype(np.float32))
        np.testing.assert_array_equal(cloud.ring, np.array([(v // 2) + 16 * (v % 2) for v in laser]))
        # through /tf_static and /ground_truth every scan puts the static world where it is (quantisation 5 mm)
        i = int(np.nonzero(track.stamps_ns == stamp)[0][0])
        p_base = cloud.xyz.astype(np.float64) @ r_bs.T + t_bs
        p_map = p_base @ quat_to_matrix(track.q[i]).T + track.t[i]
        np.testing.assert_allclose(p_map, world_enu, atol=6e-3)
    # the points beyond 63.84 m (stored values > 32767) are there and right
    assert max(np.abs(c.xyz).max() for _, c in clouds.values()) > 64.0
    sp = yaml.safe_load((out / "splits.yaml").read_text())
    assert sp == {"dataset": "nclt", "train": ["2012-01-22"], "test": [], "other": []}


def test_summary_counts_drops_and_resumes(tmp_path: Path) -> None:
    root = tmp_path / "nclt"
    make_nclt(root)
    plan, summary = nclt.plan_date(root, "2012-01-22")
    s = common.write_plan(plan, tmp_path / "out", summary).to_dict()
    assert s["scans_found"] == 4 and s["scans_written"] == 3 and s["scans_dropped"] == 1
    assert s["dropped"] == {"ground-truth rows with NaN": 1, "scans outside the ground-truth time range": 1}
    assert s["files_read"] == {"velodyne_sync": 3}
    assert s["points_written"] == 3 * len(WORLD_NED)
    plan2, summary2 = nclt.plan_date(root, "2012-01-22")
    assert common.write_plan(plan2, tmp_path / "out", summary2).skipped_existing
    assert not (tmp_path / "out" / "2012-01-22.partial").exists()


def test_interpolated_scan_pose_by_hand(tmp_path: Path) -> None:
    # scan 25 ms after the first row, between rows 0 ms and 100 ms with equal roll/pitch: linear position
    # (quarter way) and slerp of a pure heading change (linear in yaw).
    root = tmp_path / "r"
    sync = root / "velodyne_data" / "2012-02-12" / "velodyne_sync"
    sync.mkdir(parents=True)
    write_gt(
        root / "ground_truth" / "groundtruth_2012-02-12.csv",
        [(T0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2), (T0 + 100_000, 4.0, 8.0, -2.0, 0.0, 0.0, 0.6)],
    )
    (sync / f"{T0 + 25_000}.bin").write_bytes(struct.pack("<HHHBB", 22000, 20000, 20000, 1, 0))
    out = tmp_path / "o"
    args = ["convert", "nclt", "--root", str(root), "--date", "2012-02-12", "--out", str(out), "--json"]
    assert main([*args, "--storage", "mcap"]) == 0
    assert list((out / "2012-02-12").glob("*.mcap"))
    _, track, _, _ = read_bag(out / "2012-02-12")
    np.testing.assert_allclose(track.t[0], [2.0, 1.0, 0.5], atol=1e-9)  # NED (1, 2, -0.5) -> ENU (2, 1, 0.5)
    np.testing.assert_allclose(euler_from_quat(track.q[0]), [0, 0, math.pi / 2 - 0.3], atol=1e-9)
    assert yaml.safe_load((out / "splits.yaml").read_text())["test"] == ["2012-02-12"]


def test_ring_order_and_elevations_from_manual_beams(tmp_path: Path) -> None:
    # points on the manual's beams in NCLT's velodyne frame (z down: z = -r sin(elevation)); after conversion
    # each ring's measured elevation atan2(z, hypot(x, y)) is the hdl32e preset's value for that ring.
    root = tmp_path / "r"
    sync = root / "2012-05-11" / "velodyne_sync"
    sync.mkdir(parents=True)
    write_gt(root / "groundtruth_2012-05-11.csv", [(T0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (T0 + 10, 0, 0, 0, 0, 0, 0)])
    laser = np.repeat(np.arange(32), 4).astype(np.uint8)
    az = np.tile(np.radians([10.0, 100.0, 190.0, 280.0]), 32)
    el = np.radians(np.array(HDL32E_MANUAL_ELEVATIONS)[laser])
    r = 30.0
    pts = np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), -r * np.sin(el)]
    (sync / f"{T0}.bin").write_bytes(records(pts, np.full(len(pts), 9, np.uint8), laser))
    out = tmp_path / "o"
    assert main(["convert", "nclt", "--root", str(root), "--date", "2012-05-11", "--out", str(out)]) == 0
    clouds, _, _, _ = read_bag(out / "2012-05-11")
    ((_, cloud),) = clouds.values()
    measured = np.degrees(np.arctan2(cloud.xyz[:, 2], np.hypot(cloud.xyz[:, 0], cloud.xyz[:, 1])))
    preset = np.array(SENSORS["hdl32e"].ring_elevations_deg)
    np.testing.assert_allclose(measured, preset[cloud.ring], atol=0.03)
    assert cloud.ring[np.argmin(measured)] == 0 and cloud.ring[np.argmax(measured)] == 31


def write_hits(path: Path, packets: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """velodyne_hits.bin as read_vel_hits.py reads it: magic x4, <I n, <Q utime, 4 pad bytes, n records."""
    with open(path, "wb") as f:
        for utime, xyz, inten, laser in packets:
            f.write(struct.pack("<HHHHIQ", 44444, 44444, 44444, 44444, len(xyz), utime) + b"\0\0\0\0")
            f.write(records(xyz, inten, laser))


def test_velodyne_hits_revolutions(tmp_path: Path) -> None:
    # 88 packets turning clockwise (seen in NCLT's frame) by 10.3 deg each: revolution k holds the packets whose
    # cumulative turn 10.3 j lies in [360 k, 360 (k + 1)): packets 0..34 and 35..69; packets 70..87 (185 deg) are
    # an incomplete last turn, left out. Stamp = last packet's utime, time = packet utime - stamp (<= 0).
    root = tmp_path / "r"
    d = root / "velodyne_data" / "2012-01-22"
    d.mkdir(parents=True)
    write_gt(
        root / "ground_truth" / "groundtruth_2012-01-22.csv",
        [(T0 - 1_000_000, 0.0, 0, 0, 0, 0, 0), (T0 + 1_000_000, 0.0, 0, 0, 0, 0, 0)],
    )
    packets = []
    for j in range(88):
        a = math.radians(-10.3 * j)
        xyz = np.array([[20 * math.cos(a), 20 * math.sin(a), -1.0], [10 * math.cos(a), 10 * math.sin(a), 1.0]])
        packets.append((T0 + 2000 * j, xyz, np.array([j, j + 1], np.uint8), np.array([0, 31], np.uint8)))
    write_hits(d / "velodyne_hits.bin", packets)
    plan, summary = nclt.plan_date(root, "2012-01-22", source="hits", max_gap_s=5.0)
    assert plan.stamps_ns.tolist() == [(T0 + 2000 * 34) * 1000, (T0 + 2000 * 69) * 1000]
    assert summary.dropped == {"scans: incomplete last revolution of velodyne_hits.bin": 1}
    scan = plan.load_scan(1)
    assert scan is not None and scan.xyz.shape == (70, 3)
    np.testing.assert_allclose(scan.time[::2], (np.arange(35, 70) - 69) * 2000e-6, atol=1e-7)
    assert scan.ring.tolist() == [0, 31] * 35  # laser 0 -> ring 0, laser 31 -> ring 31
    np.testing.assert_array_equal(scan.intensity[::2], np.arange(35, 70))
    common.write_plan(plan, tmp_path / "o", summary)
    clouds, _, _, _ = read_bag(tmp_path / "o" / "2012-01-22")
    assert [len(c) for _, c in clouds.values()] == [70, 70]
    (_, c1) = clouds[(T0 + 2000 * 69) * 1000]
    np.testing.assert_allclose(c1.time, scan.time, atol=1e-7)
    # a broken header is reported with its byte offset
    (d / "velodyne_hits.bin").write_bytes(b"\x01" * 30)
    with pytest.raises(DatasetError, match="magic 44444"):
        nclt.plan_date(root, "2012-01-22", source="hits")


def test_missing_layout_lists_what_was_looked_for(tmp_path: Path) -> None:
    (tmp_path / "velodyne_data").mkdir()
    with pytest.raises(DatasetError, match="looked for") as err:
        nclt.locate(tmp_path, "2012-01-22")
    assert str(tmp_path / "velodyne_data" / "2012-01-22" / "velodyne_sync") in str(err.value)
    rc = main(["convert", "nclt", "--root", str(tmp_path), "--date", "2012-01-22", "--out", str(tmp_path / "o")])
    assert rc == 2  # nothing converted: refused (1 is for some sequences failing beside converted ones)


def test_split_presets() -> None:
    assert splits.split_sequences("nclt", "train") == ("2012-01-22", "2012-02-02", "2012-02-18", "2012-05-11")
    assert splits.split_sequences("nclt", "test") == ("2012-02-12", "2012-02-19", "2012-03-31", "2012-05-26")
    assert len(splits.split_sequences("oxford", "all")) == 8
    assert splits.resolve_sequences("nclt", ["2012-05-26", "2013-01-10"], ["test"])[:2] == ["2012-05-26", "2013-01-10"]
    assert len(splits.resolve_sequences("nclt", ["2012-05-26"], ["test"])) == 4
    with pytest.raises(ConfigError, match="no nclt sequence"):
        splits.resolve_sequences("nclt", [], [])
    with pytest.raises(ConfigError, match="unknown split"):
        splits.split_sequences("oxford", "val")
