"""Scan Context: descriptor by hand, ring key, the column shift recovers a yaw rotation, retrieval and pose."""

from __future__ import annotations

import numpy as np
import pytest

from biloc_core.errors import ConfigError
from biloc_core.geometry import euler_from_quat, quat_from_euler, transform_points
from biloc_core.retrieval import (
    ScanContextConfig,
    ScanContextIndex,
    nearest_by_feature,
    points_from_range_image,
    ring_key,
    sc_distance,
    scan_context,
)


def _place(seed: int, n: int = 3000) -> np.ndarray:
    """A random 'place': boxes of random heights around the sensor, as points (n, 3)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-60, 60, size=(25, 2))
    heights = rng.uniform(0.5, 12.0, size=25)
    pts = []
    for c, h in zip(centres, heights, strict=True):
        k = n // 25
        xy = c + rng.uniform(-3, 3, size=(k, 2))
        z = rng.uniform(-2.0, h - 2.0, size=(k, 1))
        pts.append(np.hstack([xy, z]))
    return np.vstack(pts)


def test_descriptor_values_by_hand() -> None:
    cfg = ScanContextConfig(rings=2, sectors=4, max_range_m=10.0, height_offset_m=2.0)
    pts = np.array(
        [
            [1.0, 0.1, 0.5],  # r=1 -> ring 0; theta ~0 -> sector 2; h = 2.5
            [1.0, 0.2, -1.0],  # same bin, lower: max stays 2.5
            [-7.0, -0.1, 3.0],  # r=7 -> ring 1; theta ~ -pi -> sector 0; h = 5
            [0.0, 20.0, 9.0],  # beyond max range: dropped
        ]
    )
    d = scan_context(pts, cfg)
    expected = np.zeros((2, 4), np.float32)
    expected[0, 2] = 2.5
    expected[1, 0] = 5.0
    np.testing.assert_array_equal(d, expected)
    np.testing.assert_array_equal(ring_key(d), [0.25, 0.25])


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -84.0, 180.0])
def test_column_shift_recovers_yaw(yaw_deg: float) -> None:
    cfg = ScanContextConfig()
    pts = _place(0)
    rotated = transform_points(np.zeros(3), quat_from_euler(0.0, 0.0, np.radians(yaw_deg)), pts)
    dist, shift = sc_distance(scan_context(rotated, cfg), scan_context(pts, cfg))
    expected = int(round(yaw_deg / 360.0 * cfg.sectors)) % cfg.sectors
    assert shift == expected
    assert dist < 0.1
    assert ring_key(scan_context(rotated, cfg)) == pytest.approx(ring_key(scan_context(pts, cfg)), abs=0.06)


def test_index_retrieves_the_right_place_and_corrects_heading() -> None:
    cfg = ScanContextConfig()
    places = [_place(s) for s in range(6)]
    t = np.array([[10.0 * i, 0.0, 0.0] for i in range(6)])
    q = quat_from_euler(np.zeros(6), np.zeros(6), np.radians(np.arange(6) * 10.0))
    index = ScanContextIndex(np.stack([scan_context(p, cfg) for p in places]), t, q, cfg)
    # Query: place 4 seen with its points rotated by +30 deg (the sensor turned by -30 deg) and a bit of noise.
    rng = np.random.default_rng(9)
    pts = transform_points(np.zeros(3), quat_from_euler(0.0, 0.0, np.radians(30.0)), places[4])
    pts = pts + rng.normal(0, 0.05, pts.shape)
    t_est, q_est, i, dist = index.estimate_pose(scan_context(pts, cfg))
    assert i == 4
    np.testing.assert_array_equal(t_est, t[4])
    yaw = np.degrees(euler_from_quat(q_est)[2])
    assert yaw == pytest.approx(40.0 - 30.0, abs=1e-9)


def test_points_from_range_image_inverts_normalisation() -> None:
    mean, std = (1.0, 0.5, -0.5, 0.2, 3.0), (2.0, 4.0, 5.0, 1.5, 10.0)
    img = np.zeros((5, 2, 3), np.float32)
    mask = np.zeros((2, 3), bool)
    mask[1, 2] = True
    img[1:4, 1, 2] = [(3.0 - 0.5) / 4.0, (-2.0 + 0.5) / 5.0, (0.7 - 0.2) / 1.5]
    pts = points_from_range_image(img, mask, mean, std)
    np.testing.assert_allclose(pts, [[3.0, -2.0, 0.7]], atol=1e-6)


def test_bad_inputs() -> None:
    with pytest.raises(ConfigError):
        ScanContextConfig(rings=0)
    with pytest.raises(ConfigError, match="empty"):
        ScanContextIndex(np.zeros((0, 20, 60)), np.zeros((0, 3)), np.zeros((0, 4)))
    with pytest.raises(ConfigError, match="differ"):
        sc_distance(np.zeros((2, 3)), np.zeros((2, 4)))


def test_nearest_by_feature_standardises_each_channel_by_the_reference() -> None:
    # channel 0 spans 1000 units, channel 1 spans 1: raw distances follow channel 0 alone
    ref = np.array([[0.0, 0.0], [10.0, 1.0], [1000.0, 0.0], [1000.0, 1.0]])
    query = np.array([[6.0, 0.0], [6.0, 1.0]])
    np.testing.assert_array_equal(nearest_by_feature(query, ref), [0, 1])
    raw = ((query[:, None] - ref[None]) ** 2).sum(-1).argmin(1)
    assert raw.tolist() == [1, 1]  # what an unstandardised search gives
    # a constant reference channel is ignored, not divided by zero
    np.testing.assert_array_equal(nearest_by_feature(np.array([[5.0, 9.0]]), np.array([[5.0, 0.0], [6.0, 0.0]])), [0])
    with pytest.raises(ConfigError, match="reference"):
        nearest_by_feature(np.zeros((2, 3)), np.zeros((4, 2)))
