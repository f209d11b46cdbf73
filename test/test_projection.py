from __future__ import annotations

import numpy as np
import pytest

from biloc_core.bags.reader import default_cloud_topic, iter_clouds, open_bag
from biloc_core.errors import ConfigError, ProjectionError
from biloc_core.projection import ProjectionConfig, project, project_cloud
from biloc_core.sensors import SENSORS, get_sensor, measure_ring_elevations

from conftest import OUSTER, REAL_BAGS, VLP32C

SENSOR_OF = {VLP32C: "vlp32c", **{bag: name for name, bag in OUSTER.items()}}


def point(az_deg: float, el_deg: float, r: float) -> list[float]:
    az, el = np.radians(az_deg), np.radians(el_deg)
    return [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)]


def test_hand_placed_points_land_in_expected_pixels_fov_mode() -> None:
    cfg = ProjectionConfig(height=32, width=512, fov_up_deg=10.0, fov_down_deg=-30.0)
    # column = floor((180 - az) / 360 * 512); row = floor((10 - el) / 40 * 32)
    pts = np.array(
        [
            point(0.3, 0.5, 10.0),  # col floor(179.7/360*512)=255, row floor(9.5*0.8)=7
            point(-90.2, -29.9, 5.0),  # col floor(270.2*512/360)=384, row floor(39.9*0.8)=31
            point(179.9, 9.9, 3.0),  # col 0, row 0
            point(45.0, 40.0, 2.0),
        ],  # above the FOV: clamped to row 0, col floor(135/360*512)=192
        np.float32,
    )
    ri = project(pts, np.array([1.0, 2, 3, 4]), None, cfg, normalise=False)
    assert ri.mask.sum() == 4
    for (row, col), p, inten in zip([(7, 255), (31, 384), (0, 0), (0, 192)], pts, [1, 2, 3, 4], strict=True):
        assert ri.mask[row, col]
        np.testing.assert_allclose(ri.image[1:4, row, col], p)
        np.testing.assert_allclose(ri.image[0, row, col], np.linalg.norm(p) + 1e-5, rtol=1e-6)
        assert ri.image[4, row, col] == inten


def test_nearest_point_wins_and_point_zero_is_kept() -> None:
    cfg = ProjectionConfig()
    pts = np.array([point(10, 0, 8.0), point(10, 0, 3.0), point(10, 0, 5.0), point(-100, -5, 7.0)], np.float32)
    ri = project(pts, np.array([1.0, 2.0, 3.0, 4.0]), None, cfg, normalise=False)
    assert ri.mask.sum() == 2
    r, c = np.argwhere(ri.mask & (ri.image[4] == 2.0))[0]
    np.testing.assert_allclose(ri.image[0, r, c], 3.0, rtol=1e-5)
    # DiffLoc's `proj_idx > 0` would lose the pixel of point index 0; ours keeps it
    only = project(pts[3:4], np.array([9.0]), None, cfg, normalise=False)
    assert only.mask.sum() == 1


def test_normalisation_and_empty_pixels() -> None:
    cfg = ProjectionConfig(mean=(1.0, 2.0, 3.0, 4.0, 5.0), std=(2.0, 2.0, 2.0, 2.0, 10.0))
    pts = np.array([point(0, 0, 9.0)], np.float32)
    ri = project(pts, np.array([25.0]), None, cfg)
    r, c = np.argwhere(ri.mask)[0]
    x, y, z = pts[0]
    np.testing.assert_allclose(
        ri.image[:, r, c], [(9.0 + 1e-5 - 1) / 2, (x - 2) / 2, (y - 3) / 2, (z - 4) / 2, 2.0], rtol=1e-5, atol=1e-6
    )
    assert np.count_nonzero(ri.image[:, ~ri.mask]) == 0


def test_ring_mode_orders_rows_by_elevation_for_both_vendor_conventions() -> None:
    vlp = ProjectionConfig.for_sensor("vlp32c")  # ring 0 lowest -> bottom row
    ous = ProjectionConfig.for_sensor("os1_32_g")  # ring 0 highest -> top row
    assert vlp.ring_rows[0] == 31 and vlp.ring_rows[31] == 0
    assert ous.ring_rows[0] == 0 and ous.ring_rows[31] == 31
    # a 16-ring table spread over 32 rows
    cfg = ProjectionConfig(row_mode="ring", ring_elevations_deg=tuple(np.linspace(-15, 15, 16)))
    assert cfg.ring_rows.tolist() == list(range(30, -1, -2))
    pts = np.array([point(0, 0, 5.0), point(0, 0, 5.0)], np.float32)
    ri = project(pts, None, np.array([3, 40]), cfg)
    assert ri.n_dropped == 1 and ri.mask.sum() == 1 and ri.mask[24].any()


def test_config_roundtrip_and_errors() -> None:
    cfg = ProjectionConfig.for_sensor("hdl32e", row_mode="fov", width=1024)
    back = ProjectionConfig.from_dict(cfg.to_dict())
    assert back == cfg and back.width == 1024 and back.sensor == "hdl32e"
    with pytest.raises(ProjectionError, match="row_mode"):
        ProjectionConfig(row_mode="rings")
    with pytest.raises(ProjectionError, match="ring_elevations_deg"):
        ProjectionConfig(row_mode="ring")
    with pytest.raises(ProjectionError, match="unknown projection settings"):
        ProjectionConfig.from_dict({"hieght": 32})
    with pytest.raises(ProjectionError, match="needs a ring field"):
        project(np.ones((2, 3), np.float32), None, None, ProjectionConfig.for_sensor("hdl32e"))


def test_hdl32e_table_is_the_published_one() -> None:
    el = get_sensor("hdl32e").ring_elevations_deg
    assert el[0] == -30.67 and el[1] == -29.33 and el[23] == 0.0 and el[31] == 10.67
    assert np.allclose(np.diff(el), 4 / 3, atol=0.011)
    assert get_sensor("hdl32e").fov_deg() == pytest.approx((11.34, -31.34), abs=1e-9)


@pytest.mark.real_bags
@pytest.mark.parametrize("bag", REAL_BAGS, ids=lambda p: p.name)
def test_presets_match_elevations_measured_on_the_real_bags(bag) -> None:
    with open_bag(bag) as r:
        clouds = [(c.xyz, c.ring) for _, _, c in iter_clouds(r, default_cloud_topic(r))]
    measured = measure_ring_elevations(clouds)
    preset = SENSORS[SENSOR_OF[bag]]
    assert sorted(measured) == list(range(preset.n_rings))
    np.testing.assert_allclose([measured[i] for i in range(32)], preset.ring_elevations_deg, atol=0.002)


@pytest.mark.real_bags
@pytest.mark.parametrize("bag", REAL_BAGS, ids=lambda p: p.name)
def test_ring_mode_on_real_bags_one_ring_per_row_monotonic_in_elevation(bag) -> None:
    cfg = ProjectionConfig.for_sensor(SENSOR_OF[bag])
    with open_bag(bag) as r:
        clouds = [c for _, _, c in iter_clouds(r, default_cloud_topic(r))]
    assert clouds, f"{bag} holds no clouds"
    for cloud in clouds:
        ri = project_cloud(cloud, cfg, normalise=False)
        rows = {}
        for ring in np.unique(cloud.ring):
            sel = cloud.ring == ring
            sub = project(cloud.xyz[sel], None, cloud.ring[sel], cfg, normalise=False)
            occupied = np.flatnonzero(sub.mask.any(axis=1))
            assert occupied.size == 1, f"ring {ring} spans rows {occupied}"
            rows[int(ring)] = int(occupied[0])
        assert len(set(rows.values())) == len(rows)  # one ring per row
        el = {k: v for k, v in measure_ring_elevations([(cloud.xyz, cloud.ring)]).items()}
        order = sorted(rows, key=lambda k: rows[k])  # top row first
        assert all(el[a] > el[b] for a, b in zip(order, order[1:], strict=False))
        # the FOV formula aliases rows on these sensors; rows by ring do not
        fov = project_cloud(
            cloud, ProjectionConfig(fov_up_deg=cfg.fov_up_deg, fov_down_deg=cfg.fov_down_deg), normalise=False
        )
        assert ri.mask.any(axis=1).sum() == 32
        assert ri.mask.sum() >= fov.mask.sum() * 0.95


@pytest.mark.parametrize("mode", ["fov", "ring"])
def test_c_kernel_equals_numpy_reference(mode: str) -> None:
    from biloc_core import projection as P

    assert P._native is not None, "the C projection extension is not built"
    rng = np.random.default_rng(7)
    n = 20000
    ring = rng.integers(0, 34, n)  # two ring numbers beyond the table: dropped in ring mode
    el = np.radians(np.where(ring < 32, (4 * np.minimum(ring, 31) - 92) / 3, 0.0)) + rng.normal(0, 0.002, n)
    az = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(1, 80, n)
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1).astype(np.float32)
    xyz[:10] = xyz[10:20]  # exact depth ties: the first point wins in both
    inten = rng.uniform(0, 255, n).astype(np.float32)
    cfg = ProjectionConfig.for_sensor("hdl32e", row_mode=mode)
    for normalise in (True, False):
        for i in (inten, None):
            a = P.project(xyz, i, ring, cfg, normalise)
            b = P.project_reference(xyz, i, ring, cfg, normalise)
            assert a.n_dropped == b.n_dropped == (int((ring >= 32).sum()) if mode == "ring" else 0)
            # the C kernel's atan2 is a 1e-7-accurate polynomial: only points within ~1e-7 rad of a column or row
            # boundary may land one pixel off
            assert (a.mask != b.mask).sum() <= 4
            same = a.mask & b.mask
            close = np.isclose(a.image[:, same], b.image[:, same], rtol=1e-6, atol=1e-6).all(axis=0)
            assert close.mean() > 0.999


def test_hdl32e_firing_order_table_interleaves_the_two_banks() -> None:
    s = get_sensor("hdl32e")
    # HDL-32E manual: laser 0 = -30.67, laser 1 = -9.33, laser 2 = -29.33, ..., laser 30 = -10.67, laser 31 = +10.67
    assert s.laser_elevations_deg()[:4] == (-30.67, -9.33, -29.33, -8.0)
    assert s.laser_elevations_deg()[30:] == (-10.67, 10.67)
    assert sorted(s.laser_to_ring) == list(range(32))
    with pytest.raises(ConfigError, match="no firing-order laser table"):
        get_sensor("vlp32c").laser_elevations_deg()
