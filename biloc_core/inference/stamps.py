"""The stamp convention: whether a cloud's header stamp marks its sweep's start or its end.

A model is trained on poses interpolated at its training clouds' header stamps, so it predicts the pose at the
instant its training stamps marked (``ModelInfo.stamp_convention``). Drivers differ: sim-town and the real VLP-32C
bag stamp the sweep start (per-point times run 0 .. +P), the ROS velodyne driver stamps the last packet (times run
-P .. 0). :class:`StampCorrection` reads the convention from a stream's per-point times once and moves each stamp to
the instant the model was trained for: an end-stamped cloud fed to a start-trained model gets ``stamp + min(time)``,
a start-stamped one fed to an end-trained model ``stamp + max(time)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biloc_core.errors import ConfigError
from biloc_core.modelfile import STAMP_CONVENTIONS
from biloc_core.pointcloud import UNKNOWN_CONVENTION, sweep_convention


@dataclass
class StampCorrection:
    """Per-stream stamp correction towards ``model_convention`` ("start" or "end").

    ``measured`` is decided by the first cloud with finite per-point times and kept (sticky, like the sensor check);
    ``offset_ns(times)`` is then the shift of that cloud's stamp (0 when the conventions agree or are unknown).
    """

    model_convention: str
    measured: str | None = None  # None: no cloud with per-point times seen yet

    def __post_init__(self) -> None:
        if self.model_convention not in STAMP_CONVENTIONS:
            raise ConfigError(
                f"model stamp convention must be one of {STAMP_CONVENTIONS}; found {self.model_convention!r}"
            )

    @property
    def mismatch(self) -> bool:
        """True once the clouds are known to use the other convention than the model's."""
        return self.measured in STAMP_CONVENTIONS and self.measured != self.model_convention

    def observe(self, times_s: np.ndarray | None) -> bool:
        """Decide ``measured`` from a cloud's per-point times (N,) s if not decided yet; True when this call decided
        it (the caller logs the outcome once)."""
        if self.measured is not None or times_s is None:
            return False
        conv = sweep_convention(times_s)
        if conv == UNKNOWN_CONVENTION:
            return False
        self.measured = conv
        return True

    def offset_ns(self, times_s: np.ndarray | None) -> int:
        """Nanoseconds to add to a cloud's header stamp so that it marks the model's instant (0 without a mismatch
        or without finite times in this cloud)."""
        if not self.mismatch or times_s is None:
            return 0
        t = np.asarray(times_s, np.float64)
        t = t[np.isfinite(t)]
        if t.size == 0:
            return 0
        edge = float(t.min()) if self.model_convention == "start" else float(t.max())
        return int(round(edge * 1e9))
