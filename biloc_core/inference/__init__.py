"""The inference seam: from a decoded point cloud to a pose with covariance, without ROS and without training code.

- :func:`load_localizer`: any model file (run folder, checkpoint, model file, deploy file) -> model + ModelInfo;
- :class:`LocalizerSettings`: the one settings schema of ``biloc localize`` and the ROS node;
- :class:`OnlineLocalizer`: ``from_file(path, settings)``, ``push(cloud, stamp_ns) -> Estimate | NoEstimate``,
  ``reset()``; :class:`DropReason` names why a scan got no estimate;
- :func:`hypothesis_stats`: K hypotheses -> mean pose + 6x6 covariance in ROS's convention;
- :func:`encode_frames`, :func:`decode_windows`, :func:`hypothesis_noise`: the batched form evaluation uses, with
  the same noise contract.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> submodule; imported on first use (PEP 562), so that ``settings`` (the CLI's and the node's parameter schema)
# loads without torch: ``biloc --help`` builds every subcommand's flags, ``biloc localize``'s from setting_specs()
_SUBMODULE = {
    "decode_windows": "batch",
    "encode_frames": "batch",
    "hypothesis_noise": "batch",
    "FLOOR_M2": "hypotheses",
    "FLOOR_RAD2": "hypotheses",
    "hypothesis_stats": "hypotheses",
    "pose_error_vector": "hypotheses",
    "spread_m": "hypotheses",
    "file_format": "loader",
    "kernel_path": "loader",
    "load_localizer": "loader",
    "resolve_checkpoint": "loader",
    "DropReason": "online",
    "Estimate": "online",
    "NoEstimate": "online",
    "OnlineLocalizer": "online",
    "LocalizerSettings": "settings",
    "SettingSpec": "settings",
    "setting_specs": "settings",
}


def __getattr__(name: str) -> Any:
    if name not in _SUBMODULE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_SUBMODULE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_SUBMODULE))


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
