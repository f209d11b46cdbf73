"""Range-image channel statistics computed as DiffLoc computes its Oxford / NCLT image mean and std.

DiffLoc's loaders project each scan with ``RangeProjection`` (32 x 512, FOV up 10 / down -30 deg for the upright
HDL-32E of Oxford) into channels [range, x, y, z, intensity], filling pixels no point reaches with -1, and
normalise with fixed per-channel ``image_mean`` / ``image_stds``. Those constants are the per-channel mean and
(population) standard deviation over every pixel of the projected images, empty pixels included at -1; this module
computes the same over a set of scans: :func:`channel_statistics`. The statistics over valid pixels only and the
valid-pixel fraction are reported beside them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from biloc_core.projection import NCLT_MEAN, NCLT_STD, OXFORD_MEAN, OXFORD_STD, ProjectionConfig, project

EMPTY_VALUE = -1.0  # DiffLoc's fill for pixels without a point


@dataclass
class ChannelStatistics:
    """Per-channel [range, x, y, z, intensity] statistics over ``frames`` range images.

    Attributes:
        mean, std: (5,) over all pixels, empty = -1 (DiffLoc's definition).
        valid_mean, valid_std: (5,) over valid pixels only. valid_fraction: share of pixels with a point.
    """

    frames: int
    mean: np.ndarray
    std: np.ndarray
    valid_mean: np.ndarray
    valid_std: np.ndarray
    valid_fraction: float


def diffloc_projection() -> ProjectionConfig:
    """DiffLoc's Oxford projection: 32 x 512, FOV +10 / -30 deg, rows by the FOV formula."""
    return ProjectionConfig(height=32, width=512, fov_up_deg=10.0, fov_down_deg=-30.0, row_mode="fov")


def channel_statistics(
    scans: Iterable[tuple[np.ndarray, np.ndarray]], config: ProjectionConfig | None = None
) -> ChannelStatistics:
    """Statistics over scans of (xyz (N, 3) metres in the sensor frame, intensity (N,)).

    Each scan is projected raw (no normalisation); empty pixels count as -1 in every channel for ``mean``/``std``.
    """
    config = config or diffloc_projection()
    s_all = np.zeros(5)
    q_all = np.zeros(5)
    s_val = np.zeros(5)
    q_val = np.zeros(5)
    n_pix = 0
    n_val = 0
    frames = 0
    for xyz, inten in scans:
        img = project(xyz, inten, None, config, normalise=False)
        x = img.image.reshape(5, -1).astype(np.float64)
        m = img.mask.reshape(-1)
        v = x[:, m]
        s_val += v.sum(1)
        q_val += (v * v).sum(1)
        n_empty = int((~m).sum())
        s_all += v.sum(1) + EMPTY_VALUE * n_empty
        q_all += (v * v).sum(1) + EMPTY_VALUE**2 * n_empty
        n_pix += m.size
        n_val += int(m.sum())
        frames += 1
    if frames == 0:
        raise ValueError("channel_statistics needs at least one scan; found none")
    mean = s_all / n_pix
    std = np.sqrt(np.maximum(q_all / n_pix - mean**2, 0.0))
    vmean = s_val / max(n_val, 1)
    vstd = np.sqrt(np.maximum(q_val / max(n_val, 1) - vmean**2, 0.0))
    return ChannelStatistics(frames, mean, std, vmean, vstd, n_val / n_pix)


REFERENCE_STATISTICS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "oxford": (OXFORD_MEAN, OXFORD_STD),
    "nclt": (NCLT_MEAN, NCLT_STD),
}


def relative_deviation(value: np.ndarray, reference: tuple[float, ...]) -> np.ndarray:
    """|value - reference| / |reference| per channel."""
    ref = np.asarray(reference, np.float64)
    return np.abs(np.asarray(value, np.float64) - ref) / np.abs(ref)
