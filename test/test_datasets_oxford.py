"""Oxford Radar RobotCar -> bag: tiny sequences in the SDK's formats, converted and read back value by value.

Expected values are derived by hand from the SDK's published reading code: ``velodyne.py`` (load_velodyne_binary:
float32 ``reshape(4, -1)``; load_velodyne_raw: rows [0:32] intensities, [32:96] ranges as uint16 x 0.002 m,
[96:98] azimuth as uint16 x 2 pi / 36000, [98:106] int64 timestamps; velodyne_raw_to_pointcloud:
``x = sin(a) cos(e) r, y = -cos(a) cos(e) r, z = sin(e) r - 0.090805``, valid r > 1 m), ``transform.py``
(build_se3_transform: R = Rz(yaw) Ry(pitch) Rx(roll)), ``build_pointcloud.py`` (a point reaches the world as
``T_world_ins inv(E_ins) E_lidar p``) and ``interpolate_poses.py`` (linear position, slerp rotation; note its Python
version floors the fraction with ``//`` while the MATLAB InterpolatePoses.m divides, and we interpolate).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from biloc_core.bags.poses import lookup_transform, read_pose_track, read_static_transforms
from biloc_core.bags.reader import iter_clouds, open_bag
from biloc_core.cli import main
from biloc_core.datasets import common, oxford
from biloc_core.errors import DatasetError
from biloc_core.geometry import euler_from_quat, quat_to_matrix

SEQ = "2019-01-11-14-02-26"
T0 = 1547215346000000  # us
SDK_ELEV = [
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
INS_HEADER = (
    "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,"
    "velocity_east,velocity_down,roll,pitch,yaw"
)


def build_se3(v: list[float] | np.ndarray) -> np.ndarray:
    """The SDK's build_se3_transform([x, y, z, roll, pitch, yaw]): [Rz Ry Rx | t]."""
    x, y, z, r, p, w = (float(a) for a in v)
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(w), -math.sin(w), 0], [math.sin(w), math.cos(w), 0], [0, 0, 1]])
    h = np.eye(4)
    h[:3, :3] = rz @ ry @ rx
    h[:3, 3] = (x, y, z)
    return h


def seq_dir(root: Path, suffix: bool = True) -> Path:
    d = root / (f"{SEQ}-radar-oxford-10k" if suffix else SEQ)
    (d / "velodyne_left").mkdir(parents=True, exist_ok=True)
    (d / "gps").mkdir(exist_ok=True)
    return d


def write_ins(d: Path, rows: list[tuple[int, float, float, float, float, float, float]]) -> None:
    lines = [INS_HEADER]
    for t, n, e, dn, r, p, y in rows:
        lines.append(f"{t},INS_SOLUTION_GOOD,51.76,-1.26,110.0,{n!r},{e!r},{dn!r},30U,0.1,0.2,0.0,{r!r},{p!r},{y!r}")
    (d / "gps" / "ins.csv").write_text("\n".join(lines) + "\n")


def write_timestamps(d: Path, stamps: list[int]) -> None:
    (d / "velodyne_left.timestamps").write_text("".join(f"{s} 1\n" for s in stamps))


def write_bin(path: Path, xyz_sdk: np.ndarray, intensity: np.ndarray) -> None:
    # load_velodyne_binary reads float32 and reshape((4, -1)): all x, then all y, z, intensities
    np.vstack([xyz_sdk.T, intensity[None, :]]).astype("<f4").tofile(path)


def write_png(path: Path, ranges_raw: np.ndarray, intensities: np.ndarray, az_raw: np.ndarray, ts: np.ndarray) -> None:
    """The inverse of load_velodyne_raw: each column's bytes are [32 intensities, 32 <u2 ranges, <u2 azimuth,
    <i8 timestamp] (it views the transposed, contiguous columns as uint16 / int64)."""
    n = ranges_raw.shape[1]
    img = np.zeros((106, n), np.uint8)
    img[:32] = intensities
    img[32:96] = np.ascontiguousarray(ranges_raw.T.astype("<u2")).view(np.uint8).T
    img[96:98] = np.ascontiguousarray(az_raw.astype("<u2")[:, None]).view(np.uint8).T
    img[98:106] = np.ascontiguousarray(ts.astype("<i8")[:, None]).view(np.uint8).T
    Image.fromarray(img).save(path)


def sdk_points(ranges_raw: np.ndarray, az_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """velodyne_raw_to_pointcloud, written out: SDK-frame points of the valid returns and their png rows."""
    r = ranges_raw * 0.002
    e = np.array(SDK_ELEV)[:, None]
    a = az_raw[None, :] * 2 * math.pi / 36000
    x, y, z = np.sin(a) * np.cos(e) * r, -np.cos(a) * np.cos(e) * r, np.sin(e) * r - 0.090805
    valid = r > 1.0
    rows = np.nonzero(valid)[0]
    return np.c_[x[valid], y[valid], z[valid]], rows


def read_bag(bag: Path, sensor: str = "velodyne_left") -> tuple[dict, object, tuple[np.ndarray, np.ndarray]]:
    with open_bag(bag) as reader:
        clouds = {stamp: (frame, cloud) for stamp, frame, cloud in iter_clouds(reader, "/velodyne_points")}
        track = read_pose_track(reader, "/ground_truth")
        static = read_static_transforms(reader)
    return clouds, track, lookup_transform(static, "base_link", sensor)


def test_png_scan_by_hand(tmp_path: Path) -> None:
    ranges = np.zeros((32, 3), np.uint16)
    inten = np.zeros((32, 3), np.uint8)
    ranges[8, 0], inten[8, 0] = 5000, 11  # 10 m, SDK elevation 0, azimuth 90 deg
    ranges[0, 1], inten[0, 1] = 10000, 22  # 20 m, SDK elevation -0.1862 (the upper beam), azimuth 0
    ranges[5, 1], inten[5, 1] = 2500, 33  # 5 m, SDK elevation -0.0698 (+4 deg)
    ranges[31, 1], inten[31, 1] = 400, 44  # 0.8 m: invalid (r <= 1 m)
    ranges[31, 2], inten[31, 2] = 1500, 55  # 3 m, SDK elevation 0.5353 (the lowest beam), azimuth 270 deg
    az = np.array([9000, 0, 27000])
    ts = np.array([T0 - 50_000, T0 - 25_000, T0])
    png = tmp_path / f"{T0}.png"
    write_png(png, ranges, inten, az, ts)
    r, i, a, t = oxford.load_velodyne_raw(png)
    np.testing.assert_allclose(r[8, 0], 10.0)
    np.testing.assert_allclose(a, np.radians([90.0, 0.0, 270.0]))
    assert t.tolist() == ts.tolist() and i[5, 1] == 33
    scan = oxford.raw_to_scan(r, i, a, t, T0)
    order = np.argsort(scan.ring)
    # SDK (10, 0, -0.090805) -> origin at the firing centre (10, 0, 0) -> diag(-1, 1, -1): (-10, 0, 0), ring 31 - 8
    # SDK x = 0, y = -20 cos(0.1862), z = -20 sin(0.1862) - h -> (0, -20 cos(0.1862), +20 sin(0.1862)), ring 31
    # row 5 -> ring 26 (+4 deg); row 31 at 270 deg: SDK x = -3 cos(0.5353) -> +3 cos(0.5353), z = -3 sin(0.5353)
    expect = {
        23: ([-10.0, 0.0, 0.0], 11, -0.05),
        26: ([0.0, -5 * math.cos(0.0698), 5 * math.sin(0.0698)], 33, -0.025),
        31: ([0.0, -20 * math.cos(0.1862), 20 * math.sin(0.1862)], 22, -0.025),
        0: ([3 * math.cos(0.5353), 0.0, -3 * math.sin(0.5353)], 55, 0.0),
    }
    assert sorted(scan.ring.tolist()) == [0, 23, 26, 31]
    for k in order:
        xyz, ii, tt = expect[int(scan.ring[k])]
        np.testing.assert_allclose(scan.xyz[k], xyz, atol=2e-6)
        assert scan.intensity[k] == ii
        assert scan.time[k] == pytest.approx(tt, abs=1e-7)
    # measured elevation of each point = the hdl32e elevation of its ring (origin at the firing centre)
    el = np.degrees(np.arctan2(scan.xyz[:, 2], np.hypot(scan.xyz[:, 0], scan.xyz[:, 1])))
    np.testing.assert_allclose(el, (4 * scan.ring.astype(float) - 92) / 3, atol=0.01)


def test_bin_rings_from_elevation_match_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    ranges = rng.integers(600, 40000, (32, 50)).astype(np.uint16)
    az = rng.integers(0, 36000, 50)
    pts, rows = sdk_points(ranges, az)
    binf = tmp_path / "1.bin"
    write_bin(binf, pts, np.arange(len(pts), dtype=np.float32))
    np.testing.assert_allclose(oxford.load_velodyne_binary(binf)[:3].T, pts, atol=1e-4)
    scan = oxford.binary_to_scan(oxford.load_velodyne_binary(binf), binf)
    assert scan.time is None
    np.testing.assert_array_equal(scan.ring, 31 - rows)
    png = tmp_path / "2.png"
    write_png(png, ranges, np.zeros((32, 50), np.uint8), az, np.full(50, T0))
    from_png = oxford.raw_to_scan(*oxford.load_velodyne_raw(png), T0)
    np.testing.assert_array_equal(from_png.ring, scan.ring)  # same (row, column) order: np.nonzero row-major
    np.testing.assert_allclose(from_png.xyz, scan.xyz, atol=1e-4)
    pts[0] = [10.0, 0.0, -10.0 * math.tan(math.radians(0.665)) - 0.090805]  # +0.665 deg: between two beams
    write_bin(binf, pts, np.zeros(len(pts), np.float32))
    with pytest.raises(DatasetError, match="nearest HDL-32E beam"):
        oxford.binary_to_scan(oxford.load_velodyne_binary(binf), binf)
    assert oxford.binary_to_scan(oxford.load_velodyne_binary(binf), binf, with_rings=False).ring is None


def test_ins_interpolation_and_drops_by_hand(tmp_path: Path) -> None:
    root = tmp_path / "oxford"
    d = seq_dir(root)
    ext = tmp_path / "ext"
    ext.mkdir()
    (ext / "ins.txt").write_text("0 0 0 0 0 0\n")  # base_link = the INS frame, so the odometry is the INS pose
    (ext / "velodyne_left.txt").write_text("0 0 0 0 0 0\n")
    write_ins(
        d,
        [
            (T0, 5735480.0, 620014.0, -110.0, 0.01, -0.02, 0.10),
            (T0 + 20_000, 5735481.0, 620014.5, -110.2, 0.01, -0.02, 0.14),
        ],
    )
    ranges = np.zeros((32, 1), np.uint16)
    ranges[8, 0] = 5000
    write_png(
        d / "velodyne_left" / f"{T0 + 5000}.png",
        ranges,
        np.ones((32, 1), np.uint8),
        np.array([0]),
        np.array([T0 + 5000]),
    )
    # T0 - 1000: before the INS starts; T0 + 30000: after it ends; T0 + 10000: listed, no file
    write_timestamps(d, [T0 - 1000, T0 + 5000, T0 + 10_000, T0 + 30_000])
    out = tmp_path / "bags"
    plan, summary = oxford.plan_sequence(root, SEQ, extrinsics_dir=ext)
    s = common.write_plan(plan, out, summary).to_dict()
    assert s["scans_found"] == 4 and s["scans_written"] == 1
    assert s["dropped"] == {
        "scans outside the ground-truth time range": 2,
        "scans with a missing or unreadable file": 1,
    }
    assert s["files_read"] == {"png": 1}
    clouds, track, (t_bs, q_bs) = read_bag(out / SEQ)
    assert list(clouds) == [(T0 + 5000) * 1000]
    # fraction (5000 - 0) / 20000 = 0.25: northing 5735480.25, easting 620014.125, down -110.05, yaw 0.11
    # -> ENU (easting, northing, -down); heading pi/2 - yaw; FLU pitch = -(FRD pitch)
    assert track.t.dtype == np.float64
    np.testing.assert_allclose(track.t[0], [620014.125, 5735480.25, 110.05], rtol=0, atol=1e-6)
    np.testing.assert_allclose(euler_from_quat(track.q[0]), [0.01, 0.02, math.pi / 2 - 0.11], atol=1e-9)
    # zero lidar extrinsic: the output frame is the SDK's turned 180 deg about z, origin 0.090805 m up
    np.testing.assert_allclose(t_bs, [0, 0, 0.090805], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q_bs), np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    ((_, cloud),) = clouds.values()
    assert cloud.field_names == ("x", "y", "z", "intensity", "ring", "time")
    np.testing.assert_allclose(cloud.xyz, [[0.0, -10.0, 0.0]], atol=1e-5)
    assert cloud.ring.tolist() == [23] and cloud.time.tolist() == [0.0]


def test_static_world_lands_on_one_map_point_default_extrinsics(tmp_path: Path) -> None:
    root = tmp_path / "oxford"
    d = seq_dir(root, suffix=False)
    e_ins = build_se3(oxford.DEFAULT_EXTRINSICS["ins"])
    e_lidar = build_se3(oxford.DEFAULT_EXTRINSICS["velodyne_left"])
    n0, e0 = 5735480.0, 620014.0
    rows = [
        (T0, n0, e0, -110.0, 0.01, -0.02, 0.10),
        (T0 + 20_000, n0 + 0.5, e0 + 0.3, -110.1, -0.02, 0.015, 0.50),
        (T0 + 40_000, n0 + 1.0, e0 + 0.6, -110.2, 0.03, 0.01, -0.70),
        (T0 + 60_000, n0 + 1.6, e0 + 0.9, -110.3, 0.03, 0.01, -0.50),  # same roll/pitch as the row before
    ]
    write_ins(d, rows)
    # the true INS pose of a scan at T0 + 50 ms: halfway between the last two rows (heading-only change, so slerp
    # is linear in yaw): northing n0 + 1.3, easting e0 + 0.75, down -110.25, yaw -0.6
    scans = {T0: rows[0][1:], T0 + 20_000: rows[1][1:], T0 + 50_000: (n0 + 1.3, e0 + 0.75, -110.25, 0.03, 0.01, -0.6)}
    world_ned = np.array(
        [[n0 + 30.0, e0 + dy, -110.0 - h] for dy in (-8.0, 0.0, 12.0) for h in (0.5, 2.0)]
        + [[n0 - 15.0, e0 + 20.0, -109.0], [n0 + 5.0, e0 - 25.0, -113.0]]
    )
    for stamp, pose in scans.items():
        h_world_lidar = build_se3(pose) @ np.linalg.inv(e_ins) @ e_lidar
        p = (np.linalg.inv(h_world_lidar) @ np.c_[world_ned, np.ones(len(world_ned))].T).T[:, :3]
        write_bin(d / "velodyne_left" / f"{stamp}.bin", p, np.full(len(p), 7.0))
    write_timestamps(d, sorted(scans) + [T0 + 70_000])  # the last is after the INS range
    out = tmp_path / "bags"
    rc = main(
        [
            "convert",
            "oxford",
            "--root",
            str(root),
            "--sequence",
            SEQ,
            "--out",
            str(out),
            "--format",
            "bin",
            "--no-bin-rings",
        ]
    )
    assert rc == 0
    clouds, track, (t_bs, q_bs) = read_bag(out / SEQ)
    assert sorted(clouds) == [s * 1000 for s in sorted(scans)]
    world_enu = world_ned[:, [1, 0, 2]] * [1, 1, -1]
    r_bs = quat_to_matrix(q_bs)
    for stamp, (frame, cloud) in clouds.items():
        assert frame == "velodyne_left" and cloud.ring is None and cloud.time is None
        i = int(np.nonzero(track.stamps_ns == stamp)[0][0])
        p_map = (cloud.xyz.astype(np.float64) @ r_bs.T + t_bs) @ quat_to_matrix(track.q[i]).T + track.t[i]
        np.testing.assert_allclose(p_map, world_enu, rtol=0, atol=2e-4)
    # the output frame is x forward, y left, z up for the SDK mounting: base_link -> velodyne_left is ~identity
    assert np.degrees(np.arccos((np.trace(r_bs) - 1) / 2)) < 3.0
    np.testing.assert_allclose(t_bs, [-0.60072, 0.34077, 0.26837 + 0.090805], atol=0.03)


def test_layout_and_extrinsics_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="looked for") as err:
        oxford.locate(tmp_path, SEQ)
    assert f"{SEQ}-radar-oxford-10k" in str(err.value)
    d = seq_dir(tmp_path)
    with pytest.raises(DatasetError, match="INS"):
        oxford.locate(tmp_path, SEQ)
    write_ins(d, [(T0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)])
    assert oxford.locate(tmp_path, SEQ).timestamps is None
    ext = tmp_path / "ext"
    ext.mkdir()
    (ext / "velodyne_left.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="6 numbers"):
        oxford.read_extrinsics(ext, ("velodyne_left",))
    with pytest.raises(DatasetError, match="no ins.txt"):
        oxford.read_extrinsics(ext, ("ins",))
    vals, notes = oxford.read_extrinsics(None, ("ins",))
    np.testing.assert_array_equal(vals["ins"], [-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050])
    assert "SDK default" in notes[0]
    (d / "gps" / "ins.csv").write_text("timestamp,northing\n1,2\n")
    with pytest.raises(DatasetError, match="lacks"):
        oxford.read_ins(d / "gps" / "ins.csv")
