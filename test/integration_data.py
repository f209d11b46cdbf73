"""Data of the integration tests (test/test_integration_*.py), built once per pytest run and shared by the modules:
a sim-town dataset, a briefly trained tiny model exported to a deploy file, and a writer of the raw Oxford Radar
RobotCar layout from a sim-town drive.

Each builder caches its result per process (``_CACHE``) under pytest's session base temp, so that every module's
fixture gets the same files however the modules are ordered or selected.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

S = 1_000_000_000
SIM_DRIVES = ("train_00", "test_00")
SIM_SCANS = 30  # per drive: 12 s at 0.4 s
SIM_STRIDE = 4  # sweeps recorded every 4th (0.4 s): the tiny preset at the standard benchmark's period
UTM_EASTING_M = 620_000.0  # a UTM offset of Oxford's size: float32 steps by 0.5 m at the northing
UTM_NORTHING_M = 5_735_000.0
_CACHE: dict[str, Any] = {}


def _once(key: str, tmp_path_factory: Any, build: Any) -> Any:
    if key not in _CACHE:
        _CACHE[key] = build(tmp_path_factory.mktemp(key))
    return _CACHE[key]


def sim_dataset(tmp_path_factory: Any) -> Path:
    """sim-town ``tiny`` at sweep_stride 4 (0.4 s, 512 firings), drives train_00 and test_00, their first 30 scans:
    ``<root>/train_00``, ``<root>/test_00`` (ROS 2 bags with /velodyne_points, /ground_truth, /tf_static)."""

    def build(root: Path) -> Path:
        from biloc_core.sim.generate import generate
        from biloc_core.sim.presets import get_sim_preset

        preset = dataclasses.replace(get_sim_preset("tiny"), sweep_stride=SIM_STRIDE)
        generate(preset, root / "sim", drives=list(SIM_DRIVES), max_scans=SIM_SCANS)
        return root / "sim"

    return _once("sim_dataset", tmp_path_factory, build)


def train_tiny_deploy(bag: Path, out: Path) -> Path:
    """Train the tests' tiny real-valued model (test/synthetic_drives.tiny_recipe: diffloc-t at 16 x 64, one epoch)
    on ``bag`` and export it with ``biloc export`` to ``out/tiny.deploy.safetensors`` (~10 s on one core)."""
    import torch

    from biloc_core.cli import main
    from biloc_core.config import RunConfig
    from biloc_core.train import train

    from synthetic_drives import tiny_recipe

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(RunConfig.from_dict(tiny_recipe([str(bag)], epochs=1)), out / "run")
    finally:
        torch.set_num_threads(threads)
    deploy = out / "tiny.deploy.safetensors"
    assert main(["export", "--checkpoint", str(out / "run"), "--out", str(deploy)]) == 0
    return deploy


def sim_deploy_model(tmp_path_factory: Any) -> Path:
    """The tiny model trained on the sim dataset's train_00, as a deploy file."""
    data = sim_dataset(tmp_path_factory)
    return _once("sim_model", tmp_path_factory, lambda out: train_tiny_deploy(data / "train_00", out))


# -- the raw Oxford layout ---------------------------------------------------------------------------------------------
def oxford_lidar_extrinsic(t_base_sensor: np.ndarray, q_base_sensor: np.ndarray) -> np.ndarray:
    """The ``velodyne_left.txt`` line (x y z roll pitch yaw, the SDK's FRD convention) for which ``biloc convert
    oxford`` writes ``base_link -> velodyne_left`` = (t, q) with a zero ``ins.txt``: the inverse of
    :func:`biloc_core.datasets.oxford.base_to_lidar` (t_b = F (R o + t), R_b = F R fix^T with F = FRD_TO_FLU)."""
    from biloc_core.datasets.common import FRD_TO_FLU
    from biloc_core.datasets.oxford import LIDAR_FIX, LIDAR_ORIGIN
    from biloc_core.geometry import euler_from_quat, quat_from_matrix, quat_to_matrix

    r = FRD_TO_FLU @ quat_to_matrix(q_base_sensor) @ LIDAR_FIX
    t = FRD_TO_FLU @ np.asarray(t_base_sensor, np.float64) - r @ LIDAR_ORIGIN
    return np.concatenate([t, euler_from_quat(quat_from_matrix(r))])


def _ins_rows(track: Any) -> list[tuple[int, float, float, float, float, float, float]]:
    """Ground truth (base_link in an ENU map, FLU) -> INS rows (us, northing, easting, down, roll, pitch, yaw) of an
    FRD body in NED, with the UTM offset added: the inverse of ``datasets.common.ned_frd_to_enu_flu``."""
    from biloc_core.datasets.common import NED_TO_ENU, Q_FRD_TO_FLU, Q_NED_TO_ENU
    from biloc_core.geometry import euler_from_quat, quat_conj, quat_mul

    t_enu = track.t + np.array([UTM_EASTING_M, UTM_NORTHING_M, 0.0])
    t_ned = t_enu @ NED_TO_ENU  # NED_TO_ENU is its own inverse (a symmetric signed permutation)
    q_ned = quat_mul(quat_mul(quat_conj(Q_NED_TO_ENU), track.q), Q_FRD_TO_FLU)
    rpy = euler_from_quat(q_ned)
    assert (track.stamps_ns % 1000 == 0).all(), "the INS file holds microseconds"
    return [
        (int(s // 1000), float(n), float(e), float(d), float(r), float(p), float(y))
        for s, (n, e, d), (r, p, y) in zip(track.stamps_ns, t_ned, rpy, strict=True)
    ]


def _png_columns(cloud: Any, stamp_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One png column per point (a column holds one laser's return, the others 0 = invalid): ranges (32, N) uint16
    x 2 mm, intensities (32, N) uint8, azimuths (N,) uint16 x 0.01 deg, column stamps (N,) int64 us. The inverse of
    ``oxford.raw_to_scan``: x = -sin(az) cos(e) r, y = -cos(az) cos(e) r, z = -sin(e) r, png row = 31 - ring."""
    from biloc_core.datasets.oxford import MIN_RANGE_M, RANGE_RESOLUTION_M

    xyz = np.asarray(cloud.xyz, np.float64)
    r = np.linalg.norm(xyz, axis=1)
    keep = np.isfinite(r) & (r > MIN_RANGE_M + 0.01) & (r < 65535 * RANGE_RESOLUTION_M)
    xyz, r, ring = xyz[keep], r[keep], np.asarray(cloud.ring)[keep].astype(np.int64)
    n = len(r)
    az = np.mod(np.arctan2(-xyz[:, 0], -xyz[:, 1]), 2 * math.pi)
    ranges = np.zeros((32, n), np.uint16)
    inten = np.zeros((32, n), np.uint8)
    cols = np.arange(n)
    ranges[31 - ring, cols] = np.round(r / RANGE_RESOLUTION_M).astype(np.uint16)
    inten[31 - ring, cols] = np.clip(np.round(np.asarray(cloud.intensity)[keep]), 0, 255).astype(np.uint8)
    az_raw = np.round(az * 36000 / (2 * math.pi)).astype(np.int64) % 36000
    times = np.asarray(cloud.time, np.float64)[keep]
    return ranges, inten, az_raw, stamp_us + np.round(times * 1e6).astype(np.int64)


def write_oxford_sequence(bag: Path, root: Path, sequence: str) -> None:
    """A sim-town drive written in the raw Oxford layout under ``root``: ``<sequence>-radar-oxford-10k/`` with
    ``velodyne_left/<us>.png`` per scan, ``velodyne_left.timestamps`` and ``gps/ins.csv`` (the ground truth at its
    50 Hz, shifted by the UTM offset); the png and csv writers are test_datasets_oxford's (the SDK's formats)."""
    from test_datasets_oxford import write_ins, write_png, write_timestamps

    from biloc_core.bags.poses import read_pose_track
    from biloc_core.bags.reader import iter_clouds, open_bag

    folder = root / f"{sequence}-radar-oxford-10k"
    (folder / "velodyne_left").mkdir(parents=True)
    (folder / "gps").mkdir()
    stamps = []
    with open_bag(bag) as reader:
        for stamp_ns, _frame, cloud in iter_clouds(reader, "/velodyne_points"):
            assert stamp_ns % 1000 == 0
            us = stamp_ns // 1000
            write_png(folder / "velodyne_left" / f"{us}.png", *_png_columns(cloud, us))
            stamps.append(us)
        track = read_pose_track(reader, "/ground_truth")
    write_timestamps(folder, stamps)
    write_ins(folder, _ins_rows(track))


def write_oxford_extrinsics(bag: Path, folder: Path) -> Path:
    """``ins.txt`` (zero: base_link = the INS) and ``velodyne_left.txt`` reproducing the sim drive's base -> sensor."""
    from biloc_core.bags.poses import lookup_transform, read_static_transforms
    from biloc_core.bags.reader import open_bag

    with open_bag(bag) as reader:
        static = read_static_transforms(reader)
    (t, q) = next(iter(static.values())) if len(static) == 1 else lookup_transform(static, "base_link", "velodyne")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "ins.txt").write_text("0 0 0 0 0 0\n")
    (folder / "velodyne_left.txt").write_text(" ".join(repr(float(v)) for v in oxford_lidar_extrinsic(t, q)) + "\n")
    return folder
