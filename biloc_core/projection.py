"""Spherical range-image projection with DiffLoc's semantics (and without its index-0 bug).

A cloud becomes a (5, H, W) image of channels [range, x, y, z, intensity] (H x W = 32 x 512 by default):

- depth = |xyz| + 1e-5, yaw = -atan2(y, x), pitch = asin(z / depth);
- column u = floor((yaw + pi) / (2 pi) * W), clamped to [0, W - 1] (horizontal FOV -180..180 deg);
- row, ``row_mode="fov"`` (DiffLoc): v = floor((1 - (pitch - fov_down) / (fov_up - fov_down)) * H), clamped;
  ``row_mode="ring"``: each ring gets the row of its rank in DESCENDING measured elevation (row 0 = highest beam),
  scaled to H when the sensor has another number of rings. This removes the row aliasing the FOV formula shows on
  real sensors (non-uniform or offset beams: two rings in one row, empty rows), and handles vendors numbering rings
  in opposite directions (Velodyne ring 0 = lowest, Ouster row 0 = highest);
- the nearest point wins a pixel;
- normalisation (c - mean_c) / std_c on valid pixels; empty pixels are 0 after normalisation; a validity mask.
  (DiffLoc marks pixels empty with ``proj_idx > 0``, which drops the pixel of point index 0: not copied.)

:class:`ProjectionConfig` is plain data (``to_dict``/``from_dict``) and travels inside model files.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch

from biloc_core.errors import ProjectionError
from biloc_core.pointcloud import Cloud
from biloc_core.sensors import get_sensor

try:  # the C fast path, built by setup.py
    from biloc_core import _projection as _native
except ImportError:  # pragma: no cover - exercised where the extension is not built
    _native = None

CHANNELS = ("range", "x", "y", "z", "intensity")
# DiffLoc's channel statistics (datasets/projection + dataset loaders), order [range, x, y, z, intensity]
OXFORD_MEAN = (5.05, 0.14, -0.77, -0.51, 8.43)
OXFORD_STD = (7.94, 5.12, 7.74, 1.04, 13.72)
NCLT_MEAN = (7.60, 0.55, -0.02, 1.33, 11.24)
NCLT_STD = (5.38, 6.22, 6.43, 1.49, 23.35)
ROW_MODES = ("fov", "ring")


@dataclass(frozen=True)
class ProjectionConfig:
    """Range-image settings.

    Attributes:
        height, width: image size in pixels.
        fov_up_deg, fov_down_deg: vertical field of view of ``row_mode="fov"``, degrees.
        row_mode: "fov" (DiffLoc's formula) or "ring" (rows by ring, ordered by measured elevation).
        ring_elevations_deg: elevation of each ring number (vendor numbering); required for "ring".
        mean, std: per-channel normalisation of [range (m), x, y, z (m), intensity (driver units)].
        sensor: name of the sensor preset these settings came from, if any.
    """

    height: int = 32
    width: int = 512
    fov_up_deg: float = 10.0
    fov_down_deg: float = -30.0
    row_mode: str = "fov"
    ring_elevations_deg: tuple[float, ...] | None = None
    mean: tuple[float, ...] = OXFORD_MEAN
    std: tuple[float, ...] = OXFORD_STD
    sensor: str | None = None
    _ring_rows: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise ProjectionError(f"image size must be positive; found {self.height} x {self.width}")
        if self.row_mode not in ROW_MODES:
            raise ProjectionError(f"row_mode must be one of {ROW_MODES}; found {self.row_mode!r}")
        if not self.fov_up_deg > self.fov_down_deg:
            raise ProjectionError(f"fov_up_deg ({self.fov_up_deg}) must exceed fov_down_deg ({self.fov_down_deg})")
        if len(self.mean) != len(CHANNELS) or len(self.std) != len(CHANNELS):
            raise ProjectionError(f"mean and std need {len(CHANNELS)} values {CHANNELS}; found {self.mean}, {self.std}")
        if any(s <= 0 for s in self.std):
            raise ProjectionError(f"std must be positive; found {self.std}")
        if self.row_mode == "ring":
            if not self.ring_elevations_deg:
                raise ProjectionError("row_mode 'ring' needs ring_elevations_deg (one elevation per ring number)")
            el = np.asarray(self.ring_elevations_deg, np.float64)
            rank = np.empty(el.size, np.int64)
            rank[np.argsort(-el, kind="stable")] = np.arange(el.size)
            object.__setattr__(self, "_ring_rows", (rank * self.height // el.size).astype(np.int32))
        # tuples, so that the frozen config hashes and compares by value
        object.__setattr__(self, "mean", tuple(float(v) for v in self.mean))
        object.__setattr__(self, "std", tuple(float(v) for v in self.std))
        if self.ring_elevations_deg is not None:
            object.__setattr__(self, "ring_elevations_deg", tuple(float(v) for v in self.ring_elevations_deg))

    @property
    def ring_rows(self) -> np.ndarray | None:
        """(n_rings,) row of each ring number in ``row_mode="ring"``."""
        return self._ring_rows

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("_ring_rows")
        for k in ("mean", "std", "ring_elevations_deg"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProjectionConfig:
        names = {f.name for f in fields(cls) if f.init}
        unknown = set(d) - names
        if unknown:
            raise ProjectionError(f"unknown projection settings {sorted(unknown)}; known: {sorted(names)}")
        d = dict(d)
        for k in ("mean", "std", "ring_elevations_deg"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)

    @classmethod
    def for_sensor(cls, name: str, row_mode: str = "ring", **overrides: Any) -> ProjectionConfig:
        """Settings from a sensor preset: its measured ring elevations and the FOV they span."""
        s = get_sensor(name)
        up, down = s.fov_deg()
        kw: dict[str, Any] = dict(
            fov_up_deg=up, fov_down_deg=down, row_mode=row_mode, ring_elevations_deg=s.ring_elevations_deg, sensor=name
        )
        kw.update(overrides)
        return cls(**kw)


@dataclass
class RangeImage:
    """A projected scan.

    Attributes:
        image: (5, H, W) float32 channels [range, x, y, z, intensity], normalised (or raw, see ``project``);
            empty pixels 0.
        mask: (H, W) bool, True where a point landed.
        n_points: points given; n_dropped: points not projected (ring unknown to the ring table).
    """

    image: np.ndarray
    mask: np.ndarray
    n_points: int
    n_dropped: int

    @property
    def valid_fraction(self) -> float:
        return float(self.mask.mean())


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    # NumPy's float32 atan2/asin are scalar loops (~3 ms per 70k points); torch's are vectorised (SLEEF).
    return torch.atan2(torch.from_numpy(y), torch.from_numpy(x)).numpy()


def _asin(a: np.ndarray) -> np.ndarray:
    return torch.asin(torch.from_numpy(a)).numpy()


def pixel_coordinates(
    xyz: np.ndarray, ring: np.ndarray | None, config: ProjectionConfig
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray | None]:
    """Flat pixel index (v * W + u) and depth of each point.

    Args:
        xyz: (N, 3) float32 metres, finite. ring: (N,) ints or None.
    Returns:
        pix (N,) intp, depth (N,) float32 metres, (x, y, z) contiguous (N,) float32 copies, and keep (N,) bool
        (None when every point is kept; in ring mode points whose ring is not in the table are not kept).
    """
    x, y, z = (xyz[:, i].copy() for i in range(3))  # fresh, writable, unit-stride (torch needs both)
    depth = np.sqrt(x * x + y * y + z * z)
    depth += np.float32(1e-5)
    w, h = config.width, config.height
    # u = floor((pi - atan2(y, x)) * W / (2 pi)); truncation equals floor after the clip to [0, W - 1]
    uf = np.float32(np.pi) - _atan2(y, x)
    uf *= np.float32(w / (2 * np.pi))
    u = uf.astype(np.int32)
    np.clip(u, 0, w - 1, out=u)
    keep = None
    if config.row_mode == "ring":
        if ring is None:
            raise ProjectionError("row_mode 'ring' needs a ring field; the cloud has none (use row_mode 'fov')")
        rows = config.ring_rows
        assert rows is not None
        r = np.asarray(ring)
        if r.size and (r.min() < 0 or r.max() >= rows.size):
            keep = (r >= 0) & (r < rows.size)
            r = np.where(keep, r, 0)
        v = rows[r]
    else:
        up, down = np.radians(config.fov_up_deg), np.radians(config.fov_down_deg)
        # v = floor((1 - (pitch - down) / (up - down)) * H) = floor((up - pitch) / (up - down) * H)
        vf = np.float32(up) - _asin(np.clip(z / depth, -1.0, 1.0))
        vf *= np.float32(h / (up - down))
        v = vf.astype(np.int32)
        np.clip(v, 0, h - 1, out=v)
    v *= w
    v += u
    return v, depth, (x, y, z), keep


def project(
    xyz: np.ndarray,
    intensity: np.ndarray | None,
    ring: np.ndarray | None,
    config: ProjectionConfig,
    normalise: bool = True,
) -> RangeImage:
    """Project one scan (through the C extension ``biloc_core._projection`` when it is built, else
    :func:`project_reference`; both give the same image).

    Args:
        xyz: (N, 3) metres in the sensor frame (finite); intensity: (N,) or None (then 0);
        ring: (N,) vendor ring numbers or None; normalise: apply the config's mean/std (else raw values).
    Returns:
        a :class:`RangeImage`; raw images hold 0 at empty pixels too.
    """
    if _native is None:
        return project_reference(xyz, intensity, ring, config, normalise)
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ProjectionError(f"xyz must have shape (N, 3); found {xyz.shape}")
    h, w = config.height, config.width
    rows = None
    if config.row_mode == "ring":
        if ring is None:
            raise ProjectionError("row_mode 'ring' needs a ring field; the cloud has none (use row_mode 'fov')")
        rows = config.ring_rows
    image = np.zeros((5, h, w), np.float32)
    mask = np.zeros((h, w), np.uint8)
    best = np.empty(h * w, np.int32)
    dropped = _native.project(
        xyz,
        None if intensity is None else np.ascontiguousarray(intensity, np.float32),
        None if ring is None or rows is None else np.ascontiguousarray(ring, np.int32),
        rows,
        h,
        w,
        float(np.radians(config.fov_up_deg)),
        float(np.radians(config.fov_down_deg)),
        np.asarray(config.mean, np.float32),
        np.asarray(config.std, np.float32),
        bool(normalise),
        image,
        mask,
        best,
    )
    if normalise and intensity is None:  # the reference's intensity 0 before normalisation
        image[4][mask.view(bool)] = -np.float32(config.mean[4]) / np.float32(config.std[4])
    return RangeImage(image, mask.view(bool), xyz.shape[0], int(dropped))


def project_reference(
    xyz: np.ndarray,
    intensity: np.ndarray | None,
    ring: np.ndarray | None,
    config: ProjectionConfig,
    normalise: bool = True,
) -> RangeImage:
    """NumPy reference of :func:`project` (same arguments and result)."""
    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ProjectionError(f"xyz must have shape (N, 3); found {xyz.shape}")
    n = xyz.shape[0]
    h, w = config.height, config.width
    image = np.zeros((5, h * w), np.float32)
    mask = np.zeros(h * w, bool)
    if n == 0:
        return RangeImage(image.reshape(5, h, w), mask.reshape(h, w), 0, 0)
    pix, depth, (x, y, z), keep = pixel_coordinates(xyz, ring, config)
    n_keep = n if keep is None else int(keep.sum())
    if keep is not None:
        pix[~keep] = h * w  # a sink pixel past the end
    # nearest point wins: the per-pixel minimum depth, then the points that reach it
    best = np.full(h * w + 1, np.inf, np.float32)
    np.minimum.at(best, pix, depth)
    win = np.flatnonzero(depth == best[pix])
    if keep is not None:
        win = win[pix[win] < h * w]
    # on equal depth the FIRST point wins, as in the C kernel: write in reverse so the first write lands last
    win = win[::-1]
    p = pix[win]
    mask[p] = True
    inten = None if intensity is None else np.asarray(intensity, np.float32)
    for c, val in enumerate((depth, x, y, z, inten)):
        row = image[c]  # 1-D views scatter ~5x faster than image[c, p]
        if val is None:
            if normalise:
                row[p] = -np.float32(config.mean[c]) / np.float32(config.std[c])
            continue
        vw = val[win]
        if normalise:
            vw -= np.float32(config.mean[c])
            vw /= np.float32(config.std[c])
        row[p] = vw
    return RangeImage(image.reshape(5, h, w), mask.reshape(h, w), n, n - n_keep)


def project_cloud(cloud: Cloud, config: ProjectionConfig, normalise: bool = True) -> RangeImage:
    """:func:`project` applied to a decoded :class:`~biloc_core.pointcloud.Cloud`."""
    return project(cloud.xyz, cloud.intensity, cloud.ring, config, normalise)
