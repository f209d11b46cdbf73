from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from biloc_core.bags.writer import BagWriter
from biloc_core.data import CacheSettings, FrameCache, WindowDataset, build_cache, window_indices, window_offsets
from biloc_core.data.cache import bag_key, partial_dir, publish_dir
from biloc_core.errors import CacheError, PoseError
from biloc_core.geometry import quat_from_euler

S = 1_000_000_000
T0 = 1_700_000_000 * S
EXTRINSIC_T = np.array([0.3, 0.0, 1.8])


def write_drive(
    path: Path,
    n_clouds: int = 20,
    drop: tuple[int, ...] = (),
    x0: float = 0.0,
    pose_end_s: float | None = None,
    tf_static: bool = True,
    pose_gap_s: tuple[float, float] | None = None,
) -> None:
    """Clouds at 10 Hz (stamp = sweep start) of a ring of points, odometry at 50 Hz moving +1 m/s in x."""
    az = np.linspace(-np.pi, np.pi, 400, endpoint=False)
    ring = np.arange(400) % 32
    el = np.radians((4 * ring - 92) / 3)
    xyz = np.stack([10 * np.cos(el) * np.cos(az), 10 * np.cos(el) * np.sin(az), 10 * np.sin(el)], 1)
    end = pose_end_s if pose_end_s is not None else n_clouds / 10 + 0.1
    with BagWriter(path) as w:
        if tf_static:
            w.write_tf_static(T0, [("base_link", "velodyne", EXTRINSIC_T, quat_from_euler(0, 0, 0))])
        for k in range(int(end * 50) + 1):
            if pose_gap_s and pose_gap_s[0] < k / 50 < pose_gap_s[1]:
                continue
            st = T0 + k * S // 50
            w.write_odometry(
                "/ground_truth", st, "map", "base_link", np.array([x0 + k / 50, 2.0, 0.0]), quat_from_euler(0, 0, 0)
            )
        for k in range(n_clouds):
            if k in drop:
                continue
            w.write_cloud(
                "/velodyne_points",
                T0 + k * S // 10,
                "velodyne",
                xyz.astype(np.float32),
                np.full(400, float(k)),
                ring,
                np.linspace(0, 0.1, 400),
            )


def test_cache_holds_images_poses_and_metadata(tmp_path: Path) -> None:
    bag = tmp_path / "drive_a"
    write_drive(bag, n_clouds=20, pose_end_s=1.5)  # clouds 16..19 lie after the last pose
    report = build_cache([bag], tmp_path / "cache")
    key = bag_key(bag, CacheSettings())
    assert report.built == [key]
    assert report.counts[key]["clouds"] == 20 and report.counts[key]["outside_pose_range"] == 4
    assert report.counts[key]["across_pose_gap"] == 0 and report.counts[key]["frames"] == 16
    cache = FrameCache.open(tmp_path / "cache")
    assert len(cache) == 16
    np.testing.assert_array_equal(cache.stamps_ns, T0 + np.arange(16) * S // 10)
    np.testing.assert_allclose(cache.t[:, 0], np.arange(16) / 10, atol=1e-12)
    assert cache.t.dtype == np.float64
    img, mask = cache.image(3)
    assert img.shape == (5, 32, 512) and img.dtype == np.float32 and mask.shape == (32, 512)
    assert mask.sum() > 300
    meta = cache.bags[0].meta
    assert meta["stamp_convention"] == "start"
    assert meta["extrinsic"]["source"] == "/tf_static" and meta["extrinsic"]["t"] == EXTRINSIC_T.tolist()
    assert meta["scan_period_s"] == pytest.approx(0.1)
    mean, std = cache.pose_statistics()
    np.testing.assert_allclose(mean, [np.arange(16).mean() / 10, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(std, [np.arange(16).std() / 10, 0.0, 0.0], atol=1e-12)


def test_clouds_across_a_pose_gap_are_dropped_and_counted(tmp_path: Path) -> None:
    bag = tmp_path / "gap"
    write_drive(bag, n_clouds=12, pose_gap_s=(0.3, 0.8))  # no pose strictly between 0.3 s and 0.8 s
    counts = next(iter(build_cache([bag], tmp_path / "c", CacheSettings(max_gap_s=0.2)).counts.values()))
    assert counts["across_pose_gap"] == 4 and counts["frames"] == 8  # the clouds at 0.4 .. 0.7 s
    cache = FrameCache.open(tmp_path / "c")
    np.testing.assert_array_equal((cache.stamps_ns - T0) // (S // 10), [0, 1, 2, 3, 8, 9, 10, 11])
    # with a larger allowed gap they are interpolated across it
    counts = next(iter(build_cache([bag], tmp_path / "c2", CacheSettings(max_gap_s=0.6)).counts.values()))
    assert counts["across_pose_gap"] == 0 and counts["frames"] == 12


def test_pose_statistics_merge_over_bags_equals_direct(tmp_path: Path) -> None:
    bags = [tmp_path / "a", tmp_path / "b"]
    write_drive(bags[0], n_clouds=12)
    write_drive(bags[1], n_clouds=7, x0=5_735_480.0)  # UTM-sized offsets stay exact
    build_cache(bags, tmp_path / "cache")
    cache = FrameCache.open(tmp_path / "cache", bags)
    mean, std = cache.pose_statistics()
    np.testing.assert_allclose(mean, cache.t.mean(0), rtol=1e-15, atol=1e-9)
    np.testing.assert_allclose(std, cache.t.std(0), rtol=1e-9)
    mean_b, _ = cache.pose_statistics(["b"])
    np.testing.assert_allclose(mean_b, cache.t[cache.bag_index == 1].mean(0), rtol=1e-15)


def test_cached_bags_are_skipped_and_interrupted_runs_resume(tmp_path: Path) -> None:
    bags = [tmp_path / "a", tmp_path / "b"]
    for b in bags:
        write_drive(b, n_clouds=6)
    root = tmp_path / "cache"
    first = build_cache(bags[:1], root)
    # an interrupted build of bag b leaves a partial directory without meta.json (old name, or a dead process's)
    key = bag_key(bags[1], CacheSettings())
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    partials = [root / f"{key}.partial", root / f"{key}.partial-{int(dead.stdout)}"]
    for partial in partials:
        partial.mkdir()
        (partial / "images-000000.npy").write_bytes(b"garbage")
    second = build_cache(bags, root)
    assert second.skipped == first.built and len(second.built) == 1
    assert not any(p.exists() for p in partials)
    assert len(FrameCache.open(root, bags)) == 12
    # other settings -> another key, rebuilt
    third = build_cache(bags[:1], root, CacheSettings(image_dtype="float32"))
    assert len(third.built) == 1


def test_processes_building_one_cache_at_once_both_succeed(tmp_path: Path) -> None:
    """Two trainings sharing a cache used to write into one ``.partial`` directory, and the slower crashed when
    the faster renamed it away. Each process now writes its own directory; the first to finish publishes."""
    bags = [tmp_path / "a", tmp_path / "b"]
    for b in bags:
        write_drive(b, n_clouds=30)
    root = tmp_path / "cache"
    with ProcessPoolExecutor(2) as pool:
        reports = list(pool.map(build_cache, [bags] * 4, [root] * 4))
    assert sum(len(r.built) for r in reports) >= 2  # every bag built at least once, none failed
    assert sorted(p.name for p in root.iterdir()) == sorted(bag_key(b, CacheSettings()) for b in bags)
    cache = FrameCache.open(root, bags)
    assert len(cache) == 60
    alone = tmp_path / "alone"
    build_cache(bags, alone)
    ref = FrameCache.open(alone, bags)
    for i in (0, 29, 30, 59):
        np.testing.assert_array_equal(cache.image(i)[0], ref.image(i)[0])


def test_publishing_keeps_an_entry_another_process_finished(tmp_path: Path) -> None:
    out = tmp_path / "entry"
    mine, theirs = partial_dir(out), tmp_path / "theirs"
    assert mine.name == f"entry.partial-{os.getpid()}"
    theirs.mkdir()
    (theirs / "meta.json").write_text("{}")
    publish_dir(theirs, out)
    (mine / "meta.json").write_text('{"late": true}')
    publish_dir(mine, out)
    assert (out / "meta.json").read_text() == "{}" and not mine.exists()
    # an entry left without meta.json is incomplete and replaced
    (out / "meta.json").unlink()
    again = partial_dir(out)
    (again / "meta.json").write_text('{"new": true}')
    publish_dir(again, out)
    assert json.loads((out / "meta.json").read_text()) == {"new": True}


def test_missing_extrinsic_and_uncached_bags_are_errors(tmp_path: Path) -> None:
    bag = tmp_path / "a"
    write_drive(bag, n_clouds=3, tf_static=False)
    with pytest.raises(PoseError, match="no static transform base_link -> velodyne"):
        build_cache([bag], tmp_path / "c1")
    with pytest.raises(CacheError, match="not cached"):
        FrameCache.open(tmp_path / "c1", [bag])
    s = CacheSettings(extrinsic=(0, 0, 2.0, 1, 0, 0, 0))
    build_cache([bag], tmp_path / "c2", s)
    meta = json.loads(next((tmp_path / "c2").glob("*/meta.json")).read_text())
    assert meta["extrinsic"] == {"t": [0.0, 0.0, 2.0], "q": [1.0, 0.0, 0.0, 0.0], "source": "setting"}


def test_windows_by_time_with_a_dropped_cloud_and_clamped_start() -> None:
    stamps = T0 + np.array([0, 1, 2, 3, 4, 6, 7, 8, 9, 10]) * S // 10  # frame at 0.5 s dropped
    idx, valid = window_offsets(stamps, 0.1)
    # frame 0..3: older targets before the bag's start are clamped to frame 0
    assert idx[0].tolist() == [0, 0, 0] and idx[1].tolist() == [0, 0, 1] and idx[3].tolist() == [0, 1, 3]
    assert valid[:5].all()
    # frame at 0.7 s (index 6): target 0.5 s is missing -> nearest is 0.1 s away > P/2 -> invalid
    assert not valid[6]
    # frame at 0.9 s (index 8): targets 0.5 (missing) -> invalid; frame at 1.0 s: 0.6 and 0.8 exist
    assert not valid[8] and valid[9] and idx[9].tolist() == [5, 7, 9]
    # frame at 0.6 s (index 5): targets 0.2 and 0.4 exist
    assert valid[5] and idx[5].tolist() == [2, 4, 5]


def test_window_dataset_never_crosses_bags(tmp_path: Path) -> None:
    bags = [tmp_path / "a", tmp_path / "b"]
    write_drive(bags[0], n_clouds=8)
    write_drive(bags[1], n_clouds=8, drop=(4,))
    build_cache(bags, tmp_path / "cache")
    cache = FrameCache.open(tmp_path / "cache", bags)
    windows, invalid = window_indices(cache)
    assert invalid == 1  # the frame of bag b at 0.6 s needs the dropped 0.4 s cloud
    for w in windows:
        assert len(set(cache.bag_index[w].tolist())) == 1
        assert w[0] <= w[1] <= w[2]
    ds = WindowDataset(cache)
    assert len(ds) == 8 + 7 - 1
    item = ds[9]
    assert item["images"].shape == (3, 5, 32, 512) and item["t"].shape == (3, 3) and item["q"].shape == (3, 4)
    assert item["bag"] == 1
    f = item["frames"].numpy()
    np.testing.assert_allclose(item["t"].numpy(), cache.t[f])
    # the images are the frames' own: intensity channel encodes the cloud number
    inten = item["images"][:, 4].numpy()
    mean, std = cache.projection.mean[4], cache.projection.std[4]
    k = np.round(inten[item["masks"].numpy()].reshape(3, -1)[:, 0] * std + mean)
    np.testing.assert_array_equal(k, np.round((cache.stamps_ns[f] - T0) / (S // 10)))
    # it batches with torch's DataLoader
    from torch.utils.data import DataLoader

    batch = next(iter(DataLoader(ds, batch_size=4, shuffle=False)))
    assert batch["images"].shape == (4, 3, 5, 32, 512) and batch["t"].dtype == torch.float64
