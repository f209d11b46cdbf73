"""The inference seam: from a decoded point cloud to a pose with covariance, without ROS and without training code.

- :func:`load_localizer`: any model file (run folder, checkpoint, model file, deploy file) -> model + ModelInfo;
- :class:`LocalizerSettings`: the one settings schema of ``biloc localize`` and the ROS node;
- :class:`OnlineLocalizer`: ``from_file(path, settings)``, ``push(cloud, stamp_ns) -> Estimate | NoEstimate``,
  ``reset()``; :class:`DropReason` names why a scan got no estimate;
- :func:`hypothesis_stats`: K hypotheses -> mean pose + 6x6 covariance in ROS's convention;
- :func:`encode_frames`, :func:`decode_windows`, :func:`hypothesis_noise`: the batched form evaluation uses, with
  the same noise contract.
"""

from biloc_core.inference.batch import decode_windows, encode_frames, hypothesis_noise
from biloc_core.inference.hypotheses import FLOOR_M2, FLOOR_RAD2, hypothesis_stats, pose_error_vector, spread_m
from biloc_core.inference.loader import file_format, kernel_path, load_localizer, resolve_checkpoint
from biloc_core.inference.online import DropReason, Estimate, NoEstimate, OnlineLocalizer
from biloc_core.inference.settings import LocalizerSettings, SettingSpec, setting_specs

__all__ = [
    "FLOOR_M2",
    "FLOOR_RAD2",
    "DropReason",
    "Estimate",
    "LocalizerSettings",
    "NoEstimate",
    "OnlineLocalizer",
    "SettingSpec",
    "decode_windows",
    "encode_frames",
    "file_format",
    "hypothesis_noise",
    "hypothesis_stats",
    "kernel_path",
    "load_localizer",
    "pose_error_vector",
    "resolve_checkpoint",
    "setting_specs",
    "spread_m",
]
