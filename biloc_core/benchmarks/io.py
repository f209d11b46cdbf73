"""Data-path throughput: PointCloud2 decoding, range-image projection and frame-cache building.

Usage: ``python -m biloc_core.benchmarks.io [--json OUT] [--repeats N]``. Single thread (torch and NumPy). The scan is
an HDL-32E-like sweep of ~70k XYZIRT points in firing order (32 lasers x 2,170 azimuth steps, ranges from a
street-like profile), the size the issue's targets refer to; the real VLP-32C bag is timed too.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def hdl32e_like_scan(n_az: int = 2170, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (N, 3) float32, intensity, ring, time) of one synthetic sweep in firing order, N = 32 * n_az."""
    from biloc_core.sensors import get_sensor

    rng = np.random.default_rng(seed)
    el = np.radians(np.asarray(get_sensor("hdl32e").ring_elevations_deg))
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
    azg, elg = np.meshgrid(az, el, indexing="ij")  # firing order: azimuth-major
    # ground below the sensor at 1.8 m, walls 8-25 m away elsewhere
    wall = 8 + 17 * (0.5 + 0.5 * np.sin(3 * azg))
    r = np.where(elg < 0, np.minimum(1.8 / np.maximum(np.sin(-elg), 1e-3), wall), wall / np.cos(elg))
    r = np.minimum(r, 90.0) + rng.normal(0, 0.02, r.shape)
    xyz = np.stack([r * np.cos(elg) * np.cos(azg), r * np.cos(elg) * np.sin(azg), r * np.sin(elg)], -1)
    ring = np.broadcast_to(np.arange(32), azg.shape)
    t = np.broadcast_to(np.linspace(0, 0.1, n_az, endpoint=False)[:, None], azg.shape)
    return (
        xyz.reshape(-1, 3).astype(np.float32),
        rng.uniform(0, 255, r.size).astype(np.float32),
        ring.reshape(-1).astype(np.uint16),
        t.reshape(-1).astype(np.float32),
    )


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def run(repeats: int = 200, cache_frames: int = 100) -> dict:
    import torch

    from biloc_core.bags.reader import iter_clouds, open_bag
    from biloc_core.bags.writer import BagWriter
    from biloc_core.data import CacheSettings, build_cache
    from biloc_core.geometry import quat_from_euler
    from biloc_core.pointcloud import decode_pointcloud2, encode_xyzirt
    from biloc_core.projection import ProjectionConfig, project, project_cloud

    torch.set_num_threads(1)
    xyz, inten, ring, t = hdl32e_like_scan()
    n = xyz.shape[0]
    fields, step, data = encode_xyzirt(xyz, inten, ring, t)
    raw = data.tobytes()
    res: dict = {"machine": platform.processor() or platform.machine(), "points": n, "threads": 1}

    def dec() -> object:
        return decode_pointcloud2(fields, raw, point_step=step, row_step=step * n, height=1, width=n)

    res["decode_ms"] = median_ms(dec, repeats)
    cloud = dec()
    for mode in ("fov", "ring"):
        cfg = ProjectionConfig.for_sensor("hdl32e", row_mode=mode)
        res[f"project_{mode}_ms"] = median_ms(
            lambda cfg=cfg: project(cloud.xyz, cloud.intensity, cloud.ring, cfg), repeats
        )

    # naive NumPy reference of DiffLoc's projection (sort by depth, write all): the baseline the issue quotes
    def naive() -> object:
        depth = np.linalg.norm(cloud.xyz, axis=1)
        yaw, pitch = -np.arctan2(cloud.xyz[:, 1], cloud.xyz[:, 0]), np.arcsin(cloud.xyz[:, 2] / depth)
        u = np.clip(np.floor((yaw + np.pi) / (2 * np.pi) * 512), 0, 511).astype(int)
        up, down = np.radians(10.0), np.radians(-30.0)
        v = np.clip(np.floor((1 - (pitch - down) / (up - down)) * 32), 0, 31).astype(int)
        order = np.argsort(depth)[::-1]
        img = np.full((5, 32, 512), -1.0, np.float32)
        img[:, v[order], u[order]] = np.concatenate(
            [depth[order, None], cloud.xyz[order], cloud.intensity[order, None]], 1
        ).T
        return img

    res["project_naive_numpy_ms"] = median_ms(naive, max(repeats // 4, 10))

    from biloc_core.sensors import SENSORS  # the real VLP-32C scans

    vlp = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "vlp32c_garage"
    if vlp.exists():
        with open_bag(vlp) as r:
            real = [c for _, _, c in iter_clouds(r, "/velodyne_points")]
        cfg = ProjectionConfig.for_sensor("vlp32c")
        res["vlp32c_points"] = len(real[0])
        res["vlp32c_project_ring_ms"] = median_ms(lambda: project_cloud(real[0], cfg), repeats)
        assert "vlp32c" in SENSORS

    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bench_drive"
        with BagWriter(bag) as w:
            w.write_tf_static(0, [("base_link", "velodyne", np.array([0, 0, 1.8]), quat_from_euler(0, 0, 0))])
            for k in range(cache_frames * 5 + 6):
                w.write_odometry(
                    "/ground_truth",
                    10**9 + k * 2 * 10**7,
                    "map",
                    "base_link",
                    np.array([k * 0.2, 0.0, 0.0]),
                    quat_from_euler(0, 0, 0),
                )
            for k in range(cache_frames):
                w.write_cloud("/velodyne_points", 10**9 + k * 10**8, "velodyne", xyz, inten, ring, t)
        size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 2**20
        t0 = time.perf_counter()
        build_cache([bag], Path(tmp) / "cache", CacheSettings(projection=ProjectionConfig.for_sensor("hdl32e")))
        dt = time.perf_counter() - t0
        res["cache_frames"] = cache_frames
        res["cache_frames_per_s"] = cache_frames / dt
        res["cache_bag_mb_per_s"] = size_mb / dt
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers to this file")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--cache-frames", type=int, default=100)
    args = ap.parse_args(argv)
    res = run(args.repeats, args.cache_frames)
    for k, v in res.items():
        print(f"{k:>26}: {v:.3f}" if isinstance(v, float) else f"{k:>26}: {v}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
