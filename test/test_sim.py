"""sim-town: determinism, bag contents, the HDL-32E model, ray casting, and the round trip through the frame cache."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from biloc_core.bags.poses import read_pose_track, read_static_transforms
from biloc_core.bags.reader import iter_clouds, open_bag, topics
from biloc_core.evaluate import seen_mask, training_passes
from biloc_core.geometry import quat_from_euler, quat_to_matrix
from biloc_core.sensors import SENSORS, measure_ring_elevations
from biloc_core.sim import materials as mats
from biloc_core.sim.drives import Trajectory
from biloc_core.sim.generate import EXTRINSIC_T, generate, operating_area, plan_drives
from biloc_core.sim.meshes import MeshBuilder
from biloc_core.sim.presets import SIM_PRESETS, get_sim_preset
from biloc_core.sim.raycast import SceneCaster, intersect_boxes
from biloc_core.sim.sensor import HDL32E_LASER_ELEVATIONS_DEG, LidarModel, SweepSimulator
from biloc_core.sim.world import DriveConditions, build_scene, build_world

PUBLISHED_HDL32E = (
    -30.67,
    -29.33,
    -28.00,
    -26.67,
    -25.33,
    -24.00,
    -22.67,
    -21.33,
    -20.00,
    -18.67,
    -17.33,
    -16.00,
    -14.67,
    -13.33,
    -12.00,
    -10.67,
    -9.33,
    -8.00,
    -6.67,
    -5.33,
    -4.00,
    -2.67,
    -1.33,
    0.00,
    1.33,
    2.67,
    4.00,
    5.33,
    6.67,
    8.00,
    9.33,
    10.67,
)


def _hash_tree(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("simtown") / "tiny"
    summary = generate(get_sim_preset("tiny"), out, world_seed=0, drive_seed=0)
    return out, summary


@pytest.fixture(scope="module")
def world():
    return build_world(0)


def test_tiny_is_byte_identical_for_the_same_seeds(tiny, tmp_path):
    out, _ = tiny
    again = tmp_path / "again"
    generate(get_sim_preset("tiny"), again, world_seed=0, drive_seed=0)
    first, second = _hash_tree(out), _hash_tree(again)
    assert sorted(first) == sorted(second)
    assert any(k.endswith(".db3") for k in first)
    assert first == second


def test_splits_name_existing_bags(tiny):
    out, summary = tiny
    splits = yaml.safe_load((out / "splits.yaml").read_text())
    assert splits["dataset"] == "simtown"
    assert splits["train"] == ["train_00"] and splits["test"] == ["test_00"] and splits["validation"] == ["val_00"]
    assert splits["world_seed"] == 0 and splits["drive_seed"] == 0 and splits["validation_seed"] == 1
    assert splits["scan_period_s"] == pytest.approx(0.6)
    for name in splits["train"] + splits["validation"] + splits["test"]:
        assert (out / name / "metadata.yaml").exists()
        assert splits["drives"][name]["scans"] == next(d.scans for d in summary.drives if d.name == name)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert size < 30e6


def test_bag_topics_types_and_counts(tiny):
    out, summary = tiny
    assert summary.drives
    for d in summary.drives:
        with open_bag(out / d.name) as reader:
            info = {t.name: t for t in topics(reader)}
            assert set(info) == {"/velodyne_points", "/ground_truth", "/tf_static"}
            assert info["/velodyne_points"].msgtype == "sensor_msgs/msg/PointCloud2"
            assert info["/ground_truth"].msgtype == "nav_msgs/msg/Odometry"
            assert info["/tf_static"].msgtype == "tf2_msgs/msg/TFMessage"
            assert info["/velodyne_points"].count == d.scans >= 20
            assert info["/tf_static"].count == 1
            # 50 Hz ground truth over the whole drive
            assert info["/ground_truth"].count == pytest.approx(d.duration_s * 50.0, abs=2)
            static = read_static_transforms(reader)
            t, q = static[("base_link", "velodyne")]
            np.testing.assert_allclose(t, EXTRINSIC_T)
            assert 1.7 <= t[2] <= 2.0
            track = read_pose_track(reader, "/ground_truth", "map", "base_link")
            assert track.rate_hz >= 50.0 - 1e-6
            stamps = []
            for stamp, frame, cloud in iter_clouds(reader, "/velodyne_points"):
                assert frame == "velodyne"
                stamps.append(stamp)
                assert cloud.ring is not None and cloud.time is not None and cloud.intensity is not None
                assert cloud.ring.min() >= 0 and cloud.ring.max() <= 31
                assert cloud.time.min() >= 0.0 and cloud.time.max() < 0.1
                assert 0.0 <= cloud.intensity.min() and cloud.intensity.max() <= 255.0
                np.testing.assert_array_equal(cloud.intensity, np.round(cloud.intensity))
                r = np.linalg.norm(cloud.xyz, axis=1)
                assert r.min() >= 0.9 and r.max() <= 100.0
            # a pose at every cloud: interpolation valid, a ground-truth sample within 20 ms of each stamp
            _, _, valid = track.interpolate(np.array(stamps), max_gap_s=0.05)
            assert valid.all()
            nearest = np.abs(track.stamps_ns[np.searchsorted(track.stamps_ns, stamps)] - np.array(stamps))
            assert nearest.max() <= 20_000_000
            assert np.all(np.diff(track.t[:, 2]) == 0.0)  # flat district: base_link stays on the ground


def test_ring_zero_is_lowest_and_elevations_match_the_published_table(tiny):
    out, _ = tiny
    with open_bag(out / "train_00") as reader:
        clouds = [(c.xyz, c.ring) for _, _, c in iter_clouds(reader, "/velodyne_points")]
    xyz = np.concatenate([c[0] for c in clouds]).astype(np.float64)
    ring = np.concatenate([c[1] for c in clouds])
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    table = np.array(PUBLISHED_HDL32E)
    assert np.abs(el - table[ring]).max() < 0.01  # every point, not just the means
    measured = measure_ring_elevations(clouds)
    seen = sorted(measured)
    assert len(seen) >= 20  # the ego body hides the lowest rings in most directions
    np.testing.assert_allclose([measured[r] for r in seen], table[seen], atol=0.01)
    assert np.all(np.diff([measured[r] for r in seen]) > 1.2)
    np.testing.assert_allclose(SENSORS["hdl32e"].ring_elevations_deg, PUBLISHED_HDL32E, atol=1e-9)


def test_round_trip_through_the_frame_cache(tiny, tmp_path):
    from biloc_core.data.cache import CacheSettings, FrameCache, build_cache

    out, summary = tiny
    bags = [out / d.name for d in summary.drives]
    report = build_cache(bags, tmp_path / "cache", CacheSettings())
    assert len(report.built) == 3
    for key, counts in report.counts.items():
        assert counts["outside_pose_range"] == 0, key
        assert counts["frames"] == counts["clouds"]
    cache = FrameCache.open(tmp_path / "cache", bags)
    assert len(cache) == summary.scans
    for part in cache.bags:
        assert part.meta["extrinsic"]["source"] != "identity"
        np.testing.assert_allclose(part.meta["extrinsic"]["t"], EXTRINSIC_T)
        assert part.meta["stamp_convention"] == "start"
        assert part.scan_period_s == pytest.approx(0.6, abs=1e-6)
    img, mask = cache.image(0)
    assert img.shape == (5, 32, 512) and 0.3 < mask.mean() < 0.9
    assert np.isfinite(cache.t).all() and np.isfinite(cache.q).all()


def test_sensor_schedule_is_the_hdl32e():
    model = LidarModel()
    t, az, d = model.ray_schedule()
    assert t.shape == (2170, 32) and t.size == 69_440
    assert 0.0 <= t.min() and t.max() < 0.1
    step = np.degrees(az[0, 0] - az[1, 0])
    assert 0.16 < step < 0.2  # clockwise: azimuth decreases
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(sorted(HDL32E_LASER_ELEVATIONS_DEG), PUBLISHED_HDL32E)
    np.testing.assert_array_equal(np.array(PUBLISHED_HDL32E)[model.ring_of_laser], HDL32E_LASER_ELEVATIONS_DEG)
    assert model.with_firings(512).firing_period_s == pytest.approx(0.1 / 512)


def test_embree_and_box_intersection_agree():
    mb = MeshBuilder()
    mb.add_box((10.0, 2.0), (4.0, 2.0, 1.5), 0.4, 0.2, 3, bottom=True)
    v, f, _ = mb.arrays()
    caster = SceneCaster(v.astype(np.float32), f.astype(np.int32))
    rng = np.random.default_rng(0)
    target = np.array([10.0, 2.0, 0.95]) + rng.uniform(-1.0, 1.0, (500, 3)) * [1.5, 0.8, 0.6]
    o = np.zeros((500, 3)) + [0.0, 0.0, 1.0]
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    de, pe, ne = caster.cast(o, d)
    zeros = np.zeros(1)
    db, bi, nb = intersect_boxes(
        o,
        d,
        np.zeros(500),
        np.array([[10.0, 2.0, 0.95]]),
        np.zeros((1, 3)),
        np.array([0.4]),
        zeros,
        np.array([[2.0, 1.0, 0.75]]),
    )
    hit = pe >= 0
    assert hit.mean() > 0.9
    np.testing.assert_array_equal(hit, bi == 0)
    np.testing.assert_allclose(db[hit], de[hit], atol=1e-3)
    np.testing.assert_allclose(np.abs((nb[hit] * ne[hit]).sum(1)), 1.0, atol=1e-4)
    # a box moving at 5 m/s along x: rays later in time see it further away
    tt = np.linspace(0.0, 0.1, 500)
    dm, _, _ = intersect_boxes(
        o[:1].repeat(500, 0),
        np.tile([1.0, 0.0, 0.0], (500, 1)),
        tt,
        np.array([[10.0, 0.0, 1.0]]),
        np.array([[5.0, 0.0, 0.0]]),
        zeros,
        zeros,
        np.array([[2.0, 1.0, 0.75]]),
    )
    np.testing.assert_allclose(dm, 8.0 + 5.0 * tt, atol=1e-4)


def _wall_sim(noise: float) -> SweepSimulator:
    mb = MeshBuilder()
    mb.add(
        np.array([[-50.0, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]]),
        np.array([[0, 1, 2], [0, 2, 3]]),
        mats.material_id("concrete"),
    )
    mb.add_box((30.0, 0.0), (1.0, 40.0, 10.0), 0.0, 0.0, mats.material_id("plaster"))
    v, f, m = mb.arrays()
    from biloc_core.sim.roads import GroundRaster

    ground = GroundRaster((-1.0, -1.0), 1.0, np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.float32))
    model = LidarModel(range_noise_m=noise)
    return SweepSimulator(
        model,
        SceneCaster(v.astype(np.float32), f.astype(np.int32)),
        m,
        ground,
        0.0,
        np.array([0.0, 0.0, 1.8]),
        np.eye(3),
    )


def test_every_firing_is_cast_from_the_pose_at_its_own_time():
    sim = _wall_sim(noise=0.0)
    t = np.arange(0.0, 2.0, 0.005)
    still = Trajectory(t, np.zeros((t.size, 2)), *(np.zeros(t.size) for _ in range(3)), np.zeros(t.size))
    moving = Trajectory(
        t, np.c_[10.0 * t, np.zeros(t.size)], *(np.zeros(t.size) for _ in range(3)), np.full(t.size, 10.0)
    )
    rng = np.random.default_rng(1)
    a = sim.sweep(still, 0.5, [], rng)
    b = sim.sweep(moving, 0.5, [], np.random.default_rng(1))

    # horizontal ring (0 deg) hitting the wall face at x = 29.5 straight ahead
    def front(s):
        sel = (s.ring == 23) & (np.abs(s.xyz[:, 1]) < 3.0) & (s.xyz[:, 0] > 0)
        return s.xyz[sel, 0], s.time[sel]

    xa, ta = front(a)
    xb, tb = front(b)
    assert xa.size > 10 and xb.size > 10
    np.testing.assert_allclose(xa, 29.5, atol=1e-3)
    # the sensor at drive time 0.5 + time has advanced 10 m/s * (0.5 + time): the wall is that much nearer
    np.testing.assert_allclose(xb, 29.5 - 10.0 * (0.5 + tb), atol=2e-3)
    assert 0.04 < tb.mean() < 0.06  # straight ahead is reached half-way through a sweep starting behind
    assert 0.0 <= a.time.min() and a.time.max() < 0.1


def test_materials_give_velodyne_like_intensities():
    table = mats.material_table()
    ids = np.array([mats.material_id(n) for n in ("asphalt", "road_marking", "concrete", "retroreflector")])
    i = mats.intensity(ids, np.ones(4, np.float32), np.zeros(4), table)
    assert 3 <= i[0] <= 15 and 60 <= i[1] <= 120 and 15 <= i[2] <= 40 and i[3] >= 200
    p = mats.dropout_probability(ids[[0, 0, 2]], np.array([0.07, 1.0, 1.0]), np.array([60.0, 10.0, 10.0]), table)
    assert p[0] > 0.9 and p[1] < 0.1 and p[2] < 0.01
    with pytest.raises(KeyError, match="known"):
        mats.material_id("unobtainium")


def test_facades_have_window_panes():
    # a facade facing -x at x = 20: sample it on a 5 cm grid from the ground to 20 m, 100 m along it
    yy, zz = np.meshgrid(np.arange(0.0, 100.0, 0.05), np.arange(0.0, 20.0, 0.05))
    pts = np.c_[np.full(yy.size, 20.0), yy.ravel(), zz.ravel()]
    pane = mats.window_panes(pts, np.tile([-1.0, 0.0, 0.0], (yy.size, 1)))
    assert not pane[pts[:, 2] < mats.WINDOW_SILL_M].any()  # nothing below the first sill
    upper = pts[:, 2] > mats.WINDOW_SILL_M
    share = (mats.WINDOW_HEIGHT_M / mats.FLOOR_HEIGHT_M) * (mats.WINDOW_WIDTH_M / mats.WINDOW_PITCH_M)
    assert abs(pane[upper].mean() - share) < 0.01 and 0.2 < share < 0.35
    table = mats.material_table()
    assert table["windows"][mats.material_id("brick")] and not table["windows"][mats.material_id("concrete")]


def test_seeds_separate_district_and_drives(world):
    tiny_preset = get_sim_preset("tiny")
    a = plan_drives(world, tiny_preset, 0)
    b = plan_drives(world, tiny_preset, 0)
    c = plan_drives(world, tiny_preset, 7)
    assert [p.name for p in a] == ["train_00", "val_00", "test_00"]
    for pa, pb in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa.trajectory.xy, pb.trajectory.xy)
        assert pa.conditions == pb.conditions
    assert not np.array_equal(a[0].trajectory.xy[:50], c[0].trajectory.xy[:50]) or a[0].conditions != c[0].conditions
    # validation drives come from another seed: never equal to a test drive of the same drive seed
    assert a[1].conditions.seed != a[2].conditions.seed
    speeds = np.concatenate([p.trajectory.speed for p in plan_drives(world, get_sim_preset("small"), 0)])
    assert speeds.max() <= 15.0 and speeds.max() > 8.0 and (speeds < 0.05).any()  # stops happen


def _share_seen(plan, refs) -> float:
    """Share of a plan's recorded sweeps that evaluation would call seen (``seen_mask``) against ``refs``' sweeps."""

    def poses(p):
        tr, s = p.trajectory, p.sweep_starts
        xy = np.stack([np.interp(s, tr.t, tr.xy[:, 0]), np.interp(s, tr.t, tr.xy[:, 1]), np.zeros(s.size)], 1)
        yaw = np.interp(s, tr.t, tr.yaw)
        return xy, quat_from_euler(np.zeros_like(yaw), np.zeros_like(yaw), yaw)

    t, q = poses(plan)
    t_ref, q_ref = (np.concatenate(v) for v in zip(*(poses(r) for r in refs), strict=True))
    return float(seen_mask(t, q, t_ref, q_ref).mean())


def test_training_drives_repeat_their_places_and_test_drives_add_novel_ones(world):
    plans = {p.name: p for p in plan_drives(world, get_sim_preset("standard"), 0)}
    train = [plans[f"train_{i:02d}"] for i in range(4)]
    repeat = [_share_seen(p, train[:i]) for i, p in enumerate(train) if i]
    assert min(repeat) > 0.5 and max(repeat) > 0.9  # later training drives repeat the earlier ones' places
    seen = [_share_seen(plans[f"test_{i:02d}"], train) for i in range(2)]
    assert max(seen) > 0.95 and min(seen) < 0.8  # one test drive all seen, one with a novel stretch


def test_validation_drive_leaves_the_training_streets_for_its_novel_share(world):
    """``validation_novel_fraction``: the route first keeps to training streets, then prefers others."""
    std = get_sim_preset("standard")
    plans = {p.name: p for p in plan_drives(world, std, 0)}
    train = [plans[f"train_{i:02d}"] for i in range(std.n_train)]
    val = plans["val_00"]
    assert 0.3 < _share_seen(val, train) < 0.7
    # without the novel share the same validation seed keeps to the training streets all the way
    repeat = {p.name: p for p in plan_drives(world, dataclasses.replace(std, validation_novel_fraction=0.0), 0)}
    assert _share_seen(repeat["val_00"], train) > 0.95
    # the novel share is a tail: the walk's first streets are those of the plain validation route
    assert val.route.edges[:3] == repeat["val_00"].route.edges[:3]
    assert plans["train_03"].route.edges == repeat["train_03"].route.edges  # training drives are unchanged


def _sweep_poses(plan) -> tuple[np.ndarray, np.ndarray]:
    tr, s = plan.trajectory, plan.sweep_starts
    xy = np.stack([np.interp(s, tr.t, tr.xy[:, 0]), np.interp(s, tr.t, tr.xy[:, 1]), np.zeros(s.size)], 1)
    yaw = np.interp(s, tr.t, tr.yaw)
    return xy, quat_from_euler(np.zeros_like(yaw), np.zeros_like(yaw), yaw)


def test_demo_preset_drives_its_operating_area_and_holds_out_other_seeds(world):
    """``demo``: 7 training drives over the operating area, the demo drive on the area's own route (short enough to
    replay in a minute or two), held-out drives from other drive seeds, and most held-out frames passed >= 4 times."""
    demo = get_sim_preset("demo")
    plans = plan_drives(world, demo, 0)
    names = [p.name for p in plans]
    assert names == [f"train_{i:02d}" for i in range(7)] + ["val_00", "demo", "test_00", "test_01"]
    by = {p.name: p for p in plans}
    area = operating_area(world, demo)
    assert area is not None and by["demo"].route.edges == area.edges and by["demo"].split == "test"
    assert 150 <= by["demo"].sweep_starts.size <= 300 and demo.scan_period_s == pytest.approx(0.4)
    # the same seeds give the same plans; another drive seed gives other drives over the same area
    again = plan_drives(world, demo, 0)
    for a, b in zip(plans, again, strict=True):
        np.testing.assert_array_equal(a.trajectory.xy, b.trajectory.xy)
        assert a.conditions == b.conditions
    other = {p.name: p for p in plan_drives(world, demo, 5)}
    assert other["demo"].route.edges == area.edges
    assert other["train_00"].conditions != by["train_00"].conditions
    # held-out drives: other conditions than every training drive (drive seeds 2, 3, 4 for drive seed 0)
    train = [by[f"train_{i:02d}"] for i in range(7)]
    train_conditions = {p.conditions.seed for p in train}
    assert not train_conditions & {by[n].conditions.seed for n in ("demo", "test_00", "test_01", "val_00")}
    assert by["demo"].trajectory.speed.tolist() != train[0].trajectory.speed.tolist()
    refs = [_sweep_poses(p) for p in train]
    for name, least in (("demo", 0.8), ("test_00", 0.8), ("test_01", 0.8)):
        passes = training_passes(*_sweep_poses(by[name]), refs)
        assert (passes >= 4).mean() > least, name
        assert passes.max() == 7


def test_demo_splits_record_the_area_and_the_held_out_seeds(tmp_path):
    out = tmp_path / "demo"
    generate(get_sim_preset("demo"), out, world_seed=0, drive_seed=0, drives=["demo"], max_scans=2)
    splits = yaml.safe_load((out / "splits.yaml").read_text())
    assert splits["preset"] == "demo" and splits["test"] == ["demo"] and splits["drives"]["demo"]["scans"] == 2
    assert splits["test_drive_seeds"] == {"demo": 2}
    assert splits["operating_area"]["area_seed"] == 1 and splits["operating_area"]["driven_by"] == "demo"
    assert 380.0 < splits["operating_area"]["length_m"] < 480.0
    with open_bag(out / "demo") as reader:
        counts = {t.name: t.count for t in topics(reader)}
    assert counts["/velodyne_points"] == 2 and counts["/tf_static"] == 1


def test_world_has_the_district_features(world):
    names = {m.name: i for i, m in enumerate(mats.MATERIALS)}
    used = set(np.unique(world.materials).tolist()) | set(np.unique(world.ground.material).tolist())
    for n in ("asphalt", "road_marking", "concrete", "grass", "glass", "metal", "retroreflector", "vegetation"):
        assert names[n] in used, n
    assert len(world.buildings) > 150 and np.ptp([b.height for b in world.buildings]) > 20
    assert len(world.trees) > 200 and len(world.parking_slots) > 300
    deg = [world.roads.degree(i) for i in range(len(world.roads.nodes))]
    assert 3 in deg and 4 in deg  # T-junctions and crossings
    assert world.roads.degree(world.roads.roundabout) == 4
    extent = np.ptp(world.roads.nodes, axis=0)
    assert np.all(extent > 400) and np.all(extent < 560)
    early = build_scene(world, DriveConditions(chrono=0, season=1.0, parked_fraction=0.2, seed=1))
    late = build_scene(world, DriveConditions(chrono=9, season=0.0, parked_fraction=0.9, seed=1))
    assert early.n_construction == 0 and late.n_construction == len(world.construction) > 0
    assert late.n_parked > 3 * early.n_parked
    assert late.foliage_pass_through > early.foliage_pass_through


def test_presets_registry():
    assert set(SIM_PRESETS) == {"tiny", "small", "standard", "demo"}
    std = get_sim_preset("standard")
    assert (std.n_train, std.n_test) == (4, 2) and std.n_validation >= 1 and std.firings_per_sweep == 2170
    assert std.validation_novel_fraction == 0.5 and get_sim_preset("small").validation_novel_fraction == 0.0
    with pytest.raises(Exception, match="known"):
        get_sim_preset("huge")


def test_cli_simulate(tmp_path, capsys):
    from biloc_core.cli import main

    rc = main(
        [
            "simulate",
            "--preset",
            "tiny",
            "--out",
            str(tmp_path / "o"),
            "--seed",
            "3",
            "--drives",
            "train_00",
            "--max-scans",
            "3",
            "--no-progress",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "scans/s" in text and "train_00" in text
    splits = yaml.safe_load((tmp_path / "o" / "splits.yaml").read_text())
    assert splits["world_seed"] == 3 and splits["drives"]["train_00"]["scans"] == 3
    assert main(["simulate", "--preset", "tiny", "--out", str(tmp_path / "o")]) == 2  # refuses to overwrite


def test_extrinsic_quaternion_matches_the_documented_angles():
    from biloc_core.sim.generate import EXTRINSIC_RPY_DEG, extrinsic

    t, q = extrinsic()
    r, p, y = np.radians(EXTRINSIC_RPY_DEG)
    np.testing.assert_allclose(quat_to_matrix(q), quat_to_matrix(quat_from_euler(r, p, y)))
    assert np.degrees(np.arccos(np.clip(quat_to_matrix(q)[2, 2], -1, 1))) < 2.0
