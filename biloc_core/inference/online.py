"""The online pipeline: one object from a decoded point cloud to a pose with covariance (the ROS node's core).

``OnlineLocalizer.push(cloud, stamp_ns)`` per scan, in stamp order:

1. the stamp rule: a duplicate stamp, or one older than the newest by less than ``max_gap_s``, is dropped
   (``duplicate_stamp`` / ``out_of_order``); a larger jump back (a bag loop, a restarted /clock) or a forward gap
   beyond ``max_gap_s`` resets the stream: that scan becomes the first frame of a new stream (its window clamps to
   it, as at a recording's start offline) and its estimate says so (``Estimate.reset``: ``"backwards"`` / ``"gap"``);
2. the sensor check over the first clouds: the fields the projection needs, the ring count and the per-ring median
   elevations against the model's (``SENSOR_TOLERANCE_DEG``); a mismatch is sticky (``sensor_mismatch``);
3. projection with the model's settings, rounded to ``image_dtype``, and ONE encoding per scan into a small ring of
   features (the frames of the last ``(max stride + 1) P``);
4. the window by the one rule of :func:`biloc_core.window_rule.select_window` (at a stream's start, targets before
   its first frame clamp to it, as offline evaluation does at a recording's start); an incomplete window is
   ``window_incomplete``;
5. the K hypotheses decoded as one batch from x_T keyed by (seed, stamp) (:func:`~biloc_core.inference.batch.
   hypothesis_noise`), de-normalised in float64, moved to the base frame through the extrinsic, and reduced to a
   mean pose and covariance by :func:`~biloc_core.inference.hypotheses.hypothesis_stats`.

``push(..., decode=False)`` does steps 1-3 only (``superseded``): under load the node encodes every scan it can, so
that the window has no holes, and decodes only the newest.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from biloc_core.errors import ConfigError
from biloc_core.geometry import compose, invert
from biloc_core.inference.batch import hypothesis_noise
from biloc_core.inference.hypotheses import hypothesis_stats, spread_m
from biloc_core.inference.loader import kernel_path, load_localizer
from biloc_core.inference.settings import LocalizerSettings
from biloc_core.modelfile import ModelInfo
from biloc_core.models.localizer import Localizer
from biloc_core.pointcloud import Cloud
from biloc_core.projection import ProjectionConfig, project_cloud
from biloc_core.sensors import get_sensor
from biloc_core.window_rule import WINDOW_STRIDES, select_window

SENSOR_CHECK_CLOUDS = 3  # clouds whose ring elevations are checked against the model's
SENSOR_TOLERANCE_DEG = 1.0  # largest |median measured - model| ring elevation before a sensor mismatch
MIN_RING_POINTS = 20  # points a ring needs in a cloud for its elevation to be checked


class DropReason(str, enum.Enum):
    """Why a scan got no estimate: the pipeline's reasons, then the node's own (its drop counters use this enum)."""

    DUPLICATE_STAMP = "duplicate_stamp"
    OUT_OF_ORDER = "out_of_order"
    SENSOR_MISMATCH = "sensor_mismatch"
    TOO_FEW_POINTS = "too_few_points"
    WINDOW_INCOMPLETE = "window_incomplete"
    SUPERSEDED = "superseded"  # encoded into the window, but a newer scan was decoded instead
    # the node's causes, before a scan reaches the pipeline
    MALFORMED = "malformed"  # the message does not decode as a PointCloud2
    WRONG_FRAME = "wrong_frame"  # frame_id other than sensor_frame_id
    STALE = "stale"  # older than max_scan_age_s on the node's clock when processing starts
    OVERLOAD = "overload"  # replaced in the node's queue before it could even be encoded
    INACTIVE = "inactive"  # received while the node was not active


@dataclass(frozen=True)
class NoEstimate:
    """A scan without an estimate: its stamp, the reason and a human-readable detail."""

    stamp_ns: int
    reason: DropReason
    detail: str = ""


@dataclass(frozen=True)
class Estimate:
    """The pose of the base frame in the model's map frame at a scan's stamp.

    Attributes:
        stamp_ns: the scan's stamp. t: (3,) m float64; q: (4,) (w, x, y, z) float64; covariance: (6, 6) in ROS's
            convention (m^2, rad^2; :mod:`biloc_core.inference.hypotheses`).
        t_hyp, q_hyp: (K, 3), (K, 4) the hypotheses (base frame), hypothesis 0 = the K = 1 answer.
        window_stamps_ns: (3,) stamps of the window's frames, oldest first.
        spread_m: RMS distance of the hypotheses from their mean; ambiguous: spread_m > ambiguity_threshold_m.
        times_s: seconds spent per stage of this scan: "project", "encode", "decode" (decode includes the stats).
        reset: "" normally; "backwards" / "gap" when this scan's stamp reset the stream (it starts the new one).
    """

    stamp_ns: int
    t: np.ndarray
    q: np.ndarray
    covariance: np.ndarray
    t_hyp: np.ndarray
    q_hyp: np.ndarray
    window_stamps_ns: np.ndarray
    spread_m: float
    ambiguous: bool
    times_s: dict[str, float] = field(default_factory=dict)
    reset: str = ""


@dataclass
class _Frame:
    stamp_ns: int
    feature: torch.Tensor  # (D,)


class OnlineLocalizer:
    """Clouds in, poses out (module docstring). Build with :meth:`from_file`; not thread-safe (one worker)."""

    def __init__(self, model: Localizer, info: ModelInfo, settings: LocalizerSettings, source: str = "") -> None:
        self.model = model.eval()
        self.info = info
        self.settings = settings
        self.source = source
        self.kernel_path = kernel_path(model)
        self.k = settings.hypotheses
        self.steps = settings.ddim_steps or info.ddim_steps
        if self.steps > model.schedule.timesteps:
            raise ConfigError(f"ddim_steps must be <= {model.schedule.timesteps}; found {self.steps}")
        self.period_s = info.scan_period_s
        self.max_gap_ns = int(round((settings.max_gap_s or (max(WINDOW_STRIDES) + 1) * self.period_s) * 1e9))
        self.projection, self.sensor = _projection(info, settings.sensor)
        self.warnings: list[str] = []
        if settings.hypotheses == 1:
            self.warnings.append("hypotheses = 1: the covariance is only its floor (no spread to measure)")
        if settings.sensor and settings.sensor != (info.sensor or ""):
            self.warnings.append(
                f"sensor {settings.sensor!r} maps rings to rows instead of the model's {info.sensor!r}: the model "
                "was trained on the other sensor"
            )
        e_model = (np.asarray(info.extrinsic_t), np.asarray(info.extrinsic_q))
        self.extrinsic_source = "model file"
        self._e_actual = e_model
        if settings.extrinsic:
            self._e_actual = (np.asarray(settings.extrinsic[:3]), np.asarray(settings.extrinsic[3:]))
            self.extrinsic_source = "setting"
        self._e_model = e_model
        self._ring: list[_Frame] = []
        self._stream_start: int | None = None
        self._checked = 0
        self._mismatch: str | None = None
        self.resets: collections.Counter[str] = collections.Counter()  # stream resets by cause ("backwards", "gap")

    @classmethod
    def from_file(cls, path: str | os.PathLike, settings: LocalizerSettings | None = None) -> OnlineLocalizer:
        """Load any model file (:func:`~biloc_core.inference.loader.load_localizer`) for online use; sets torch's
        intra-op threads to ``settings.threads``."""
        settings = settings or LocalizerSettings()
        torch.set_num_threads(settings.threads)
        model, info = load_localizer(path, threads=settings.threads)
        return cls(model, info, settings, source=os.fspath(path))

    # --- settings that the node can change at run time ------------------------------------------------------

    def set_extrinsic(self, t: np.ndarray, q: np.ndarray, source: str) -> None:
        """Use base -> sensor (t (3,) m, q (4,) w, x, y, z) from now on (e.g. from /tf_static)."""
        self._e_actual = (np.asarray(t, np.float64), np.asarray(q, np.float64))
        self.extrinsic_source = source

    @property
    def sensor_mismatch(self) -> str | None:
        """Why the clouds do not fit the model's sensor, once the sensor check found so; else None."""
        return self._mismatch

    @property
    def newest_ns(self) -> int | None:
        return self._ring[-1].stamp_ns if self._ring else None

    def reset(self) -> None:
        """Empty the window: the next scan starts a new stream (targets before it clamp to it)."""
        self._ring.clear()
        self._stream_start = None

    # --- the pipeline -----------------------------------------------------------------------------------------

    def push(self, cloud: Cloud, stamp_ns: int, decode: bool = True) -> Estimate | NoEstimate:
        """One scan (in the sensor frame) at ``stamp_ns``: its estimate, or why there is none."""
        stamp_ns = int(stamp_ns)
        newest = self.newest_ns
        reset_reason = None
        if newest is not None:
            d = stamp_ns - newest
            if d == 0:
                return NoEstimate(stamp_ns, DropReason.DUPLICATE_STAMP, "same stamp as the newest scan")
            if d < 0 and -d <= self.max_gap_ns:
                return NoEstimate(stamp_ns, DropReason.OUT_OF_ORDER, f"{-d * 1e-9:.3f} s older than the newest scan")
            if d < 0:
                reset_reason = "backwards"
            elif d > self.max_gap_ns:
                reset_reason = "gap"
        if self._mismatch is None and self._checked < SENSOR_CHECK_CLOUDS:
            self._mismatch = _sensor_mismatch(cloud, self.projection, self.sensor)
            self._checked += 1
        if self._mismatch is not None:
            return NoEstimate(stamp_ns, DropReason.SENSOR_MISMATCH, self._mismatch)
        if len(cloud) < self.settings.min_valid_points:
            return NoEstimate(
                stamp_ns, DropReason.TOO_FEW_POINTS, f"{len(cloud)} finite points < {self.settings.min_valid_points}"
            )
        times: dict[str, float] = {}
        t0 = time.perf_counter()
        image = project_cloud(cloud, self.projection).image
        if self.settings.image_dtype == "float16":
            image = image.astype(np.float16).astype(np.float32)
        t1 = time.perf_counter()
        with torch.inference_mode():
            feature = self.model.encode(torch.from_numpy(image)[None])[0].float()
        t2 = time.perf_counter()
        times["project"], times["encode"] = t1 - t0, t2 - t1
        if reset_reason is not None:
            self.reset()
            self.resets[reset_reason] += 1
        self._append(stamp_ns, feature)
        if not decode:
            return NoEstimate(stamp_ns, DropReason.SUPERSEDED, "encoded; a newer scan was decoded instead")
        out = self._estimate(times)
        return dataclasses.replace(out, reset=reset_reason) if reset_reason and isinstance(out, Estimate) else out

    def _append(self, stamp_ns: int, feature: torch.Tensor) -> None:
        if self._stream_start is None:
            self._stream_start = stamp_ns
        self._ring.append(_Frame(stamp_ns, feature))
        keep_ns = (max(WINDOW_STRIDES) + 1) * self.period_s * 1e9
        while self._ring and self._ring[0].stamp_ns < stamp_ns - keep_ns:
            self._ring.pop(0)

    def _estimate(self, times: dict[str, float]) -> Estimate | NoEstimate:
        t0 = time.perf_counter()
        stamps = np.array([f.stamp_ns for f in self._ring], np.int64)
        newest = int(stamps[-1])
        idx, valid = select_window(stamps, newest, self.period_s, first_ns=self._stream_start)
        if not valid:
            return NoEstimate(newest, DropReason.WINDOW_INCOMPLETE, f"no frame within P/2 of a target (have {stamps})")
        feats = torch.stack([self._ring[int(i)].feature for i in idx])[None]  # (1, 3, D)
        x_init = hypothesis_noise(self.settings.seed, [newest], self.k).to(feats.dtype)
        with torch.inference_mode():
            hyp = self.model.decode(feats, steps=self.steps, k=self.k, x_init=x_init)  # (1, K, 6)
        t_hyp, q_hyp = self.model.denormalize_poses(hyp[0])  # (K, 3), (K, 4) of the model's pose frame
        t_hyp, q_hyp = self._to_base(t_hyp, q_hyp)
        t, q, cov = hypothesis_stats(t_hyp, q_hyp)
        spread = float(spread_m(t_hyp))
        times["decode"] = time.perf_counter() - t0
        return Estimate(
            stamp_ns=newest,
            t=t,
            q=q,
            covariance=cov,
            t_hyp=t_hyp,
            q_hyp=q_hyp,
            window_stamps_ns=stamps[idx],
            spread_m=spread,
            ambiguous=spread > self.settings.ambiguity_threshold_m,
            times_s=times,
        )

    def _to_base(self, t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model-frame poses (K, 3/4) -> base poses in the map: the sensor pose is the model frame's pose composed
        with the model's frame -> sensor offset; the base is the sensor pose composed with the actual extrinsic's
        inverse (the same extrinsic on both sides for a base_link model returns its output unchanged)."""
        same = np.array_equal(self._e_actual[0], self._e_model[0]) and np.array_equal(
            self._e_actual[1], self._e_model[1]
        )
        if not (self.info.pose_frame == "base_link" and same):
            if self.info.pose_frame == "base_link":  # model frame -> sensor through the training extrinsic
                t, q = compose(t, q, *self._e_model)
            t, q = compose(t, q, *invert(*self._e_actual))
        origin = np.asarray(self.info.map_origin, np.float64)
        return (t + origin if origin.any() else t), q


def _projection(info: ModelInfo, sensor: str) -> tuple[ProjectionConfig, str | None]:
    """The model's projection, with the ring -> row mapping of preset ``sensor`` when one is given."""
    proj = info.projection
    if not sensor:
        return proj, proj.sensor
    preset = get_sensor(sensor)
    if proj.row_mode != "ring":
        raise ConfigError(f"sensor {sensor!r} maps rings to rows, but the model's rows come from the FOV formula")
    if preset.n_rings != len(proj.ring_elevations_deg or ()):
        raise ConfigError(
            f"sensor {sensor!r} has {preset.n_rings} rings; the model's images have rows for "
            f"{len(proj.ring_elevations_deg or ())}"
        )
    return dataclasses.replace(proj, ring_elevations_deg=preset.ring_elevations_deg, sensor=sensor), sensor


def _sensor_mismatch(cloud: Cloud, proj: ProjectionConfig, sensor: str | None) -> str | None:
    """Why ``cloud`` does not come from the sensor of ``proj`` (None: it fits as far as one cloud shows)."""
    if cloud.intensity is None:
        return f"the cloud has no intensity field (fields {list(cloud.field_names)}); the model's images need one"
    if proj.row_mode != "ring":
        return None
    if cloud.ring is None:
        return f"the cloud has no ring field (fields {list(cloud.field_names)}); the model maps rings to rows"
    el = np.asarray(proj.ring_elevations_deg, np.float64)
    if len(cloud) == 0:
        return None
    rings = cloud.ring.astype(np.int64)
    if rings.min() < 0 or rings.max() >= el.size:
        return f"ring numbers {int(rings.min())}..{int(rings.max())}: the model's sensor {sensor!r} has {el.size} rings"
    xyz = cloud.xyz.astype(np.float64)
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    worst, worst_ring = 0.0, -1
    for r in np.unique(rings):
        sel = rings == r
        if sel.sum() < MIN_RING_POINTS:
            continue
        dev = abs(float(np.median(elev[sel])) - el[r])
        if dev > worst:
            worst, worst_ring = dev, int(r)
    if worst > SENSOR_TOLERANCE_DEG:
        return (
            f"ring {worst_ring}'s median elevation is {worst:.2f} deg from the model's sensor {sensor!r} "
            f"({el[worst_ring]:+.2f} deg; tolerance {SENSOR_TOLERANCE_DEG} deg): another sensor or a wrong preset"
        )
    return None
