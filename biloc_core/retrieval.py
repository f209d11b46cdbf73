"""Place retrieval: Scan Context (Kim & Kim, IROS 2018), the retrieval baseline of the evaluation, and nearest
neighbours in a network's feature space (:func:`nearest_by_feature`, the training loop's place-information check).

Scan Context is written from the paper:

- descriptor: the plane around the sensor is cut into ``rings`` x ``sectors`` bins (ring = planar range bin of
  ``max_range_m / rings``, sector = azimuth bin of 2 pi / ``sectors``); each bin holds the maximum point height
  (z + ``height_offset_m`` so that the ground is positive; empty bins 0). Rows = rings (near -> far), columns =
  sectors (azimuth -pi -> pi).
- ring key: per ring the fraction of non-empty sectors, ||row||_0 / sectors: rotation invariant, used to pick
  ``candidates`` nearest training scans (L2).
- distance: d(I_q, I_c) = min_n (1 / |J_n|) sum_{j in J_n} (1 - <c_j^q, c_j^c(n)> / (|c_j^q| |c_j^c(n)|)), where
  c^c(n) is the candidate shifted by n columns and J_n the columns non-empty in both. The best shift n* also
  measures the heading change: points rotated by +psi about z move n = psi S / (2 pi) columns.

The pose estimate of a query is the retrieved training pose with its yaw corrected by -n* 2 pi / S (the query
sensor is rotated by -psi relative to the match when its points are rotated by +psi).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biloc_core.errors import ConfigError
from biloc_core.geometry import quat_from_euler, quat_mul


@dataclass(frozen=True)
class ScanContextConfig:
    """Scan Context settings (the paper's: 20 rings, 60 sectors, 80 m)."""

    rings: int = 20
    sectors: int = 60
    max_range_m: float = 80.0
    height_offset_m: float = 2.0
    candidates: int = 10

    def __post_init__(self) -> None:
        if self.rings < 1 or self.sectors < 1 or self.max_range_m <= 0 or self.candidates < 1:
            raise ConfigError(f"invalid Scan Context settings {self}")


def scan_context(points: np.ndarray, config: ScanContextConfig = ScanContextConfig()) -> np.ndarray:
    """Descriptor of one scan: points (N, 3) metres in the sensor frame -> (rings, sectors) float32."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    r = np.hypot(x, y)
    keep = (r < config.max_range_m) & np.isfinite(r) & np.isfinite(z)
    x, y, z, r = x[keep], y[keep], z[keep], r[keep]
    ring = np.minimum((r / config.max_range_m * config.rings).astype(np.int64), config.rings - 1)
    theta = np.arctan2(y, x)
    sector = np.minimum(((theta + np.pi) / (2 * np.pi) * config.sectors).astype(np.int64), config.sectors - 1)
    desc = np.zeros(config.rings * config.sectors, np.float64)
    h = np.maximum(z + config.height_offset_m, 0.0)
    np.maximum.at(desc, ring * config.sectors + sector, h)
    return desc.reshape(config.rings, config.sectors).astype(np.float32)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """(..., rings, sectors) -> (..., rings) share of non-empty sectors per ring."""
    return (np.asarray(desc) > 0).mean(axis=-1).astype(np.float32)


def sc_distance(query: np.ndarray, candidate: np.ndarray) -> tuple[float, int]:
    """Column-shift distance between two descriptors (rings, sectors); returns (distance in [0, 2], best shift n).

    Shift n compares query column j with candidate column j - n (mod sectors). Scans with no shared non-empty
    column are at distance 1 (as far as unrelated columns) with shift 0.
    """
    q = np.asarray(query, np.float64)
    c = np.asarray(candidate, np.float64)
    if q.shape != c.shape:
        raise ConfigError(f"descriptor shapes differ: {q.shape} vs {c.shape}")
    s = q.shape[1]
    qn, cn = np.linalg.norm(q, axis=0), np.linalg.norm(c, axis=0)
    qv, cv = qn > 0, cn > 0
    qu = q / np.where(qv, qn, 1.0)
    cu = c / np.where(cv, cn, 1.0)
    gram = qu.T @ cu  # (S, S): <q_j, c_k>
    j = np.arange(s)
    idx = (j[None, :] - j[:, None]) % s  # row n, column j -> candidate column (j - n) mod S
    sims = gram[j[None, :], idx].sum(axis=1)  # (S,) summed similarity per shift (empty columns contribute 0)
    counts = (qv[None, :] & cv[idx]).sum(axis=1)
    dist = np.where(counts > 0, 1.0 - sims / np.maximum(counts, 1), 1.0)
    n = int(np.argmin(dist))
    return float(dist[n]), n


class ScanContextIndex:
    """Scan Context over a database of training scans with their poses.

    Args:
        descriptors: (M, rings, sectors) database descriptors.
        t: (M, 3) float64 poses of the database scans (metres); q: (M, 4) (w, x, y, z).
        config: the settings the descriptors were made with.
    """

    def __init__(
        self, descriptors: np.ndarray, t: np.ndarray, q: np.ndarray, config: ScanContextConfig = ScanContextConfig()
    ) -> None:
        descriptors = np.asarray(descriptors, np.float32)
        if descriptors.ndim != 3 or descriptors.shape[1:] != (config.rings, config.sectors):
            raise ConfigError(f"expected descriptors (M, {config.rings}, {config.sectors}); found {descriptors.shape}")
        if descriptors.shape[0] == 0:
            raise ConfigError("Scan Context database is empty")
        self.descriptors = descriptors
        self.keys = ring_key(descriptors)
        self.t = np.asarray(t, np.float64)
        self.q = np.asarray(q, np.float64)
        self.config = config

    def query(self, desc: np.ndarray) -> tuple[int, int, float]:
        """Best database match of one descriptor: (index, column shift, distance)."""
        key = ring_key(desc)
        k = min(self.config.candidates, self.keys.shape[0])
        d2 = ((self.keys - key[None, :]) ** 2).sum(axis=1)
        cand = np.argpartition(d2, k - 1)[:k] if k < d2.size else np.arange(d2.size)
        best = (int(cand[0]), 0, np.inf)
        for i in cand:
            dist, shift = sc_distance(desc, self.descriptors[i])
            if dist < best[2] or (dist == best[2] and int(i) < best[0]):
                best = (int(i), shift, dist)
        return best

    def estimate_pose(self, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Pose estimate of a query scan: (t (3,), q (4,), matched index, distance).

        The match's pose with its rotation post-multiplied by Rz(-n* 2 pi / sectors) (heading change of the scan;
        sensor frame assumed z-up, as the descriptor is built about the sensor's z axis).
        """
        i, shift, dist = self.query(desc)
        yaw = -2.0 * np.pi * shift / self.config.sectors
        q = quat_mul(self.q[i], quat_from_euler(0.0, 0.0, yaw))
        return self.t[i].copy(), q, i, dist


def points_from_range_image(
    image: np.ndarray, mask: np.ndarray, mean: tuple[float, ...], std: tuple[float, ...]
) -> np.ndarray:
    """Recover the points a normalised range image holds (one per valid pixel).

    Args:
        image: (5, H, W) normalised channels [range, x, y, z, intensity]; mask: (H, W) bool validity.
        mean, std: the projection's per-channel normalisation.
    Returns:
        (P, 3) float64 x, y, z in metres of the valid pixels.
    """
    img = np.asarray(image, np.float64)
    m = np.asarray(mask, bool)
    xyz = img[1:4][:, m] * np.asarray(std[1:4])[:, None] + np.asarray(mean[1:4])[:, None]
    return xyz.T


def nearest_by_feature(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Index of each query's nearest reference in Euclidean distance after standardising every channel by the
    reference set's mean and std (so that no channel's scale decides alone; a constant channel counts as 0).

    query (Q, D), reference (R, D) float features, R >= 1; returns (Q,) int64 indices into ``reference``.
    """
    q, r = np.asarray(query, np.float64), np.asarray(reference, np.float64)
    if q.ndim != 2 or r.ndim != 2 or q.shape[1] != r.shape[1] or r.shape[0] < 1:
        raise ConfigError(f"expected query (Q, D) and reference (R >= 1, D); got {q.shape}, {r.shape}")
    mean, std = r.mean(axis=0), r.std(axis=0)
    scale = np.where(std > 0, 1.0 / np.where(std > 0, std, 1.0), 0.0)
    qs, rs = (q - mean) * scale, (r - mean) * scale
    d2 = (qs * qs).sum(1)[:, None] - 2.0 * qs @ rs.T + (rs * rs).sum(1)[None, :]
    return d2.argmin(axis=1).astype(np.int64)
