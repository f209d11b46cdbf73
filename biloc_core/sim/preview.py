"""Preview PNGs of sim-town: a bird's-eye map with drive trajectories, and range images of scans.

Uses matplotlib's non-interactive Agg backend; writes files and returns their paths (never shows or prints).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from biloc_core.sim.materials import MATERIALS
from biloc_core.sim.world import World

# display colours of the ground materials (RGB 0-1), by material name
_GROUND_COLOURS = {
    "asphalt": (0.35, 0.35, 0.37),
    "road_marking": (0.95, 0.95, 0.95),
    "concrete": (0.72, 0.71, 0.68),
    "grass": (0.62, 0.78, 0.52),
    "gravel": (0.80, 0.75, 0.62),
}


def _ground_image(world: World, step: int) -> np.ndarray:
    mat = world.ground.material[::step, ::step]
    lut = np.ones((len(MATERIALS), 3))
    for i, m in enumerate(MATERIALS):
        lut[i] = _GROUND_COLOURS.get(m.name, (0.9, 0.9, 0.9))
    return lut[mat]


def save_map(
    world: World,
    trajectories: Sequence[tuple[str, np.ndarray]],
    path: str | Path,
    dpi: int = 110,
) -> Path:
    """Bird's-eye map: ground materials, buildings, trees, parking slots, and each drive's (K, 2) xy trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    g = world.ground
    ext = g.material.shape[1] * g.resolution
    ax.imshow(
        _ground_image(world, 4),
        origin="lower",
        interpolation="nearest",
        extent=(g.origin[0], g.origin[0] + ext, g.origin[1], g.origin[1] + ext),
    )
    polys = [b.corners() for b in world.buildings]
    heights = np.array([b.height for b in world.buildings])
    pc = PolyCollection(polys, array=heights, cmap="copper_r", edgecolors="k", linewidths=0.2)
    ax.add_collection(pc)
    if len(world.trees):
        ax.scatter(world.trees[:, 0], world.trees[:, 1], s=4, c="forestgreen", linewidths=0)
    colours = plt.get_cmap("tab10")
    for k, (name, xy) in enumerate(trajectories):
        ax.plot(xy[:, 0], xy[:, 1], lw=1.1, color=colours(k % 10), label=name)
        ax.plot(xy[0, 0], xy[0, 1], marker="*", ms=8, color=colours(k % 10))
    ax.set_xlim(-270, 270)
    ax.set_ylim(-270, 270)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"sim-town, world seed {world.seed}: buildings by height, trees, drives (star = start)")
    if trajectories:
        ax.legend(loc="upper right", fontsize=6, ncol=2, framealpha=0.8)
    fig.colorbar(pc, ax=ax, fraction=0.035, pad=0.02, label="building height (m)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_range_images(images: Sequence[tuple[str, np.ndarray]], path: str | Path, dpi: int = 100) -> Path:
    """Range (m) and intensity rows of a few raw range images (5, H, W) [range, x, y, z, intensity], empty = 0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    fig, axes = plt.subplots(2 * n, 1, figsize=(10, 1.25 * 2 * n + 0.4))
    axes = np.atleast_1d(axes)
    for k, (title, img) in enumerate(images):
        rng_ch = np.ma.masked_equal(img[0], 0.0)
        inten = np.ma.masked_where(img[0] == 0.0, img[4])
        a0, a1 = axes[2 * k], axes[2 * k + 1]
        a0.imshow(rng_ch, cmap="turbo", vmin=0, vmax=60, aspect="auto", interpolation="nearest")
        a0.set_title(f"{title}: range 0-60 m", fontsize=8)
        a1.imshow(inten, cmap="gray", vmin=0, vmax=80, aspect="auto", interpolation="nearest")
        a1.set_title(f"{title}: intensity 0-80", fontsize=8)
        for a in (a0, a1):
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
