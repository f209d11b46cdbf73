"""Small synthetic drives written as real ROS 2 bags (shared by the training / evaluation tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from biloc_core.bags.writer import BagWriter
from biloc_core.geometry import invert, quat_from_euler, transform_points

S = 1_000_000_000
T0 = 1_700_000_000 * S
EXTRINSIC_T = np.array([0.3, 0.0, 1.8])


def world_points(seed: int = 0, n_boxes: int = 40, per_box: int = 60) -> np.ndarray:
    """A fixed 'town': points on random boxes over a 120 x 40 m strip, (n, 3) metres in the map frame."""
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n_boxes):
        c = np.array([rng.uniform(-10, 110), rng.uniform(-20, 20)])
        h = rng.uniform(1.0, 8.0)
        xy = c + rng.uniform(-2, 2, size=(per_box, 2))
        z = rng.uniform(0.0, h, size=(per_box, 1))
        pts.append(np.hstack([xy, z]))
    ground = np.column_stack([rng.uniform(-10, 110, 800), rng.uniform(-20, 20, 800), np.zeros(800)])
    return np.vstack(pts + [ground])


def write_drive(
    path: Path, n_clouds: int = 24, x0: float = 0.0, speed: float = 4.0, yaw0: float = 0.0, world_seed: int = 0
) -> None:
    """Clouds at 10 Hz of the world seen from a car driving +x (speed m/s), odometry at 50 Hz, tf_static."""
    world = world_points(world_seed)
    q_ext = np.array([1.0, 0.0, 0.0, 0.0])
    end = n_clouds / 10 + 0.2

    def pose(ts: float) -> tuple[np.ndarray, np.ndarray]:
        yaw = yaw0 + 0.2 * np.sin(ts)
        return np.array([x0 + speed * ts, 1.5 * np.sin(0.5 * ts), 0.0]), quat_from_euler(0.0, 0.0, yaw)

    with BagWriter(path) as w:
        w.write_tf_static(T0, [("base_link", "velodyne", EXTRINSIC_T, q_ext)])
        for k in range(int(end * 50) + 1):
            t, q = pose(k / 50)
            w.write_odometry("/ground_truth", T0 + k * S // 50, "map", "base_link", t, q)
        for k in range(n_clouds):
            t, q = pose(k / 10)
            ti, qi = invert(*_compose(t, q, EXTRINSIC_T, q_ext))
            local = transform_points(ti, qi, world)
            keep = np.linalg.norm(local[:, :2], axis=1) < 40.0
            xyz = local[keep].astype(np.float32)
            w.write_cloud("/velodyne_points", T0 + k * S // 10, "velodyne", xyz, np.full(len(xyz), 10.0))


def _compose(t_a, q_a, t_b, q_b):
    from biloc_core.geometry import compose

    return compose(t_a, q_a, t_b, q_b)


def tiny_recipe(bags: list[str], **train: object) -> dict:
    """A recipe dict for a tiny real-valued model on 16 x 64 images (seconds per epoch on one core)."""
    d = {
        "name": "tiny",
        "data": {"bags": bags, "projection": {"height": 16, "width": 64}},
        "model": {
            "preset": "diffloc-t",
            "overrides": {
                "image_hw": [16, 64],
                "backbone": {
                    "kwargs": {"dim": 16, "depth": 1, "heads": 2, "mlp_ratio": 2.0, "stem": "patch", "drop_path": 0.0}
                },
                "decoder": {
                    "d_model": 16,
                    "layers": 1,
                    "heads": 2,
                    "ffn_dim": 32,
                    "head_hidden": 16,
                    "time_dim": 16,
                    "time_out": 16,
                    "dropout": 0.1,
                },
            },
            "ddim_steps": 3,
        },
        "train": {
            "stage": "teacher",
            "epochs": 3,
            "batch_size": 8,
            "warmup_epochs": 1.0,
            "lr": 1e-3,
            "val_every": 0,
            "seed": 0,
        },
    }
    d["train"].update(train)
    return d
