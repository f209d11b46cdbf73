"""Training data: the frame cache (:mod:`.cache`) and the one window definition (:mod:`.windows`)."""

from biloc_core.data.cache import BuildReport, CacheSettings, FrameCache, build_cache
from biloc_core.data.windows import WindowDataset, window_indices, window_offsets

__all__ = [
    "BuildReport",
    "CacheSettings",
    "FrameCache",
    "WindowDataset",
    "build_cache",
    "window_indices",
    "window_offsets",
]
