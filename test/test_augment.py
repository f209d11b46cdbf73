"""Augmentation: the augmented cloud placed with its new label lands on the same world points."""

from __future__ import annotations

import numpy as np
import pytest

from biloc_core.augment import augment_label, augment_points, sample_augmentation
from biloc_core.errors import ConfigError
from biloc_core.geometry import quat_from_euler, quat_mul, quat_to_matrix, rotation_error_deg, transform_points


def _scene(seed: int = 0):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-30, 30, size=(200, 3)).astype(np.float32)
    t_gt = np.array([5735480.03, 620014.66, -110.65])  # UTM-sized, as Oxford
    q_gt = quat_from_euler(0.02, -0.03, 1.2)
    return rng, points, t_gt, q_gt


def test_consistent_label_places_augmented_cloud_on_the_same_world_points() -> None:
    rng, points, t_gt, q_gt = _scene()
    world = transform_points(t_gt, q_gt, points)
    for _ in range(5):
        t_a, q_a = sample_augmentation(rng, p_translate=1.0, p_rotate=1.0)
        aug = augment_points(points.astype(np.float64), t_a, q_a)
        t2, q2 = augment_label(t_gt, q_gt, t_a, q_a)
        np.testing.assert_allclose(transform_points(t2, q2, aug), world, atol=1e-6)
        # R' = R_gt R_a^T
        np.testing.assert_allclose(quat_to_matrix(q2), quat_to_matrix(q_gt) @ quat_to_matrix(q_a).T, atol=1e-12)


def test_consistent_label_with_extrinsic() -> None:
    rng, points, t_gt, q_gt = _scene(1)
    t_e, q_e = np.array([0.3, 0.0, 1.7]), quat_from_euler(0.0, 0.05, 0.01)  # base_link -> velodyne
    world = transform_points(t_gt, q_gt, transform_points(t_e, q_e, points))
    t_a, q_a = sample_augmentation(rng, p_translate=1.0, p_rotate=1.0)
    aug = augment_points(points.astype(np.float64), t_a, q_a)
    t2, q2 = augment_label(t_gt, q_gt, t_a, q_a, extrinsic=(t_e, q_e))
    np.testing.assert_allclose(transform_points(t2, q2, transform_points(t_e, q_e, aug)), world, atol=1e-6)


def test_pure_translation_moves_the_label_and_yaw_by_hand() -> None:
    _, points, _, _ = _scene()
    t_gt, q_gt = np.array([10.0, 20.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])
    # points shifted by +2 m in x: the sensor moved -2 m in x
    t2, q2 = augment_label(t_gt, q_gt, np.array([2.0, 0.0, 0.0]), np.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(t2, [8.0, 20.0, 0.0])
    # points yawed by +30 deg: the label yaws by -30 deg
    q_a = quat_from_euler(0.0, 0.0, np.radians(30.0))
    _, q3 = augment_label(t_gt, q_gt, np.zeros(3), q_a)
    np.testing.assert_allclose(q3, quat_from_euler(0.0, 0.0, np.radians(-30.0)), atol=1e-12)


def test_diffloc_compatibility_mode_is_its_inconsistent_form() -> None:
    rng, points, t_gt, q_gt = _scene(2)
    t_a, q_a = np.array([1.0, -2.0, -0.5]), quat_from_euler(0.03, 0.0, 0.5)
    t2, q2 = augment_label(t_gt, q_gt, t_a, q_a, mode="diffloc")
    np.testing.assert_array_equal(t2, t_gt)
    assert rotation_error_deg(q2, quat_mul(q_a, q_gt)) < 1e-6
    world = transform_points(t_gt, q_gt, points)
    moved = transform_points(t2, q2, augment_points(points.astype(np.float64), t_a, q_a))
    assert np.abs(moved - world).max() > 1.0  # it does not put the cloud back where it was
    with pytest.raises(ConfigError, match="label mode"):
        augment_label(t_gt, q_gt, t_a, q_a, mode="other")


def test_sample_ranges_and_probabilities() -> None:
    rng = np.random.default_rng(3)
    draws = [sample_augmentation(rng) for _ in range(400)]
    ts = np.array([d[0] for d in draws])
    moved = np.any(ts != 0, axis=1)
    assert 0.4 < moved.mean() < 0.6
    assert np.all(np.abs(ts[:, 0]) <= 5) and np.all(np.abs(ts[:, 1]) <= 3)
    assert np.all(ts[:, 2] <= 0) and np.all(ts[:, 2] >= -1)
    angles = np.array([rotation_error_deg(d[1], np.array([1.0, 0, 0, 0])) for d in draws])
    rotated = angles > 0
    assert 0.4 < rotated.mean() < 0.6
    assert angles.max() <= np.degrees(np.linalg.norm(np.radians([5, 5, 45]))) + 1e-9
    t, q = sample_augmentation(rng, p_translate=0.0, p_rotate=0.0)
    np.testing.assert_array_equal(t, 0)
    np.testing.assert_array_equal(q, [1, 0, 0, 0])


def test_augmented_copies_in_the_cache_keep_points_on_the_world(tmp_path) -> None:
    from biloc_core.augment import build_augmented_copies
    from biloc_core.bags.reader import iter_clouds, open_bag
    from biloc_core.data import CacheSettings, build_cache
    from biloc_core.geometry import compose
    from biloc_core.retrieval import points_from_range_image

    from synthetic_drives import EXTRINSIC_T, write_drive

    bag = tmp_path / "drive"
    write_drive(bag, 6)
    settings = CacheSettings(image_dtype="float32")
    build_cache([bag], tmp_path / "cache", settings)
    params = {"p_translate": 1.0, "p_rotate": 1.0}
    (part,) = build_augmented_copies([bag], tmp_path / "cache", settings, 1, seed=3, params=params)
    assert part.meta["augmentation"]["copy"] == 0 and part.name == "drive-aug0"
    again = build_augmented_copies([bag], tmp_path / "cache", settings, 1, seed=3, params=params)
    np.testing.assert_array_equal(again[0].t, part.t)  # reused, and deterministic
    with open_bag(bag) as reader:
        clouds = [c for _, _, c in iter_clouds(reader, "/velodyne_points")]
    from biloc_core.data import FrameCache

    plain = FrameCache.open(tmp_path / "cache", [bag], settings)
    ext = (EXTRINSIC_T, np.array([1.0, 0.0, 0.0, 0.0]))
    proj = plain.projection
    for i in (0, 5):
        world = transform_points(*compose(plain.t[i], plain.q[i], *ext), clouds[i].xyz)
        img, mask = part.image(i)
        pts = points_from_range_image(img, mask, proj.mean, proj.std)
        placed = transform_points(*compose(part.t[i], part.q[i], *ext), pts)
        d = np.sqrt(((placed[:, None, :] - world[None, :, :]) ** 2).sum(-1)).min(1)
        assert np.quantile(d, 0.99) < 0.05
        assert np.abs(part.t[i] - plain.t[i]).max() > 0.01  # the label did move
    dl = build_augmented_copies([bag], tmp_path / "cache", settings, 1, seed=3, label_mode="diffloc", params=params)
    img, mask = dl[0].image(0)
    pts = points_from_range_image(img, mask, proj.mean, proj.std)
    placed = transform_points(*compose(dl[0].t[0], dl[0].q[0], *ext), pts)
    world = transform_points(*compose(plain.t[0], plain.q[0], *ext), clouds[0].xyz)
    d = np.sqrt(((placed[:, None, :] - world[None, :, :]) ** 2).sum(-1)).min(1)
    assert np.median(d) > 0.3  # DiffLoc's labels put the augmented cloud elsewhere
