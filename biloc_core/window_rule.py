"""The one window rule of the project (training, evaluation, ``biloc localize`` and the node): no torch, no cache.

A window ends at the newest frame t and holds the frames nearest to stamp(t) - 4P, stamp(t) - 2P and stamp(t),
oldest first, with P the recording's nominal scan period ("three frames with a stride of two"). The pose of frame t
is the one predicted and scored.

- Frames are matched by TIME, so a dropped cloud does not silently stretch the window: a matched frame more than
  P/2 from its target stamp makes the window incomplete.
- At the start of a stream (a recording, or a node's stream after a reset) a target more than P/2 before the
  stream's first frame is clamped to that first frame, so the first scans already get a window.
- Ties between two frames equally near a target go to the older one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

WINDOW_STRIDES: tuple[int, ...] = (4, 2, 0)  # in scan periods before the newest frame, oldest first
WINDOW = len(WINDOW_STRIDES)  # frames per window


def select_window(
    stamps_ns: np.ndarray | Sequence[int],
    newest_ns: int | np.ndarray,
    period_s: float,
    first_ns: int | None = None,
    strides: Sequence[int] = WINDOW_STRIDES,
) -> tuple[np.ndarray, np.ndarray]:
    """The window(s) ending at ``newest_ns``.

    Args:
        stamps_ns: (N,) int64 increasing stamps of the frames available (the newest included; frames after it are
            never chosen, since every target lies at or before it).
        newest_ns: the newest frame's stamp (a scalar), or (M,) stamps for M windows at once.
        period_s: nominal scan period P (s).
        first_ns: stamp of the stream's first frame, where targets before it clamp (default ``stamps_ns[0]``; a node
            that keeps only recent frames passes its stream's start).
    Returns:
        idx: (len(strides),) int64 indices into ``stamps_ns``, oldest first (or (M, len(strides)) for M newest
        stamps); valid: bool scalar (or (M,)): every frame lies within P/2 of its target or was clamped.
    """
    stamps = np.asarray(stamps_ns, np.int64)
    newest = np.asarray(newest_ns, np.int64)
    scalar = newest.ndim == 0
    newest = newest.reshape(-1)
    n = stamps.shape[0]
    if n == 0:
        raise ValueError("select_window needs at least one frame")
    start = int(stamps[0]) if first_ns is None else int(first_ns)
    p_ns = period_s * 1e9
    idx = np.empty((newest.shape[0], len(strides)), np.int64)
    valid = np.ones(newest.shape[0], bool)
    for c, k in enumerate(strides):
        target = newest - k * p_ns
        hi = np.clip(np.searchsorted(stamps, target), 0, n - 1)
        lo = np.clip(hi - 1, 0, n - 1)
        nearest = np.where(np.abs(stamps[lo] - target) <= np.abs(stamps[hi] - target), lo, hi)
        before_start = target < start - 0.5 * p_ns
        nearest = np.where(before_start, int(np.searchsorted(stamps, start)), nearest)
        off = np.abs(stamps[nearest] - target)
        valid &= before_start | (off <= 0.5 * p_ns)
        idx[:, c] = nearest
    return (idx[0], valid[0]) if scalar else (idx, valid)
