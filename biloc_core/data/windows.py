"""Windows over cached recordings: the rule itself is :mod:`biloc_core.window_rule` (shared with the node).

A window ends at frame t and holds the frames nearest to stamp(t) - 4P, stamp(t) - 2P and stamp(t) (oldest first),
with P the recording's nominal scan period ("three frames with a stride of two"). The pose of frame t, the newest,
is the one predicted and scored (DiffLoc's centred [-2, 0, +2] indexing scores its last frame: the same window).

- Frames are matched by TIME, so a dropped cloud does not silently stretch the window: a matched frame more than
  P/2 away from its target stamp makes the window invalid (counted, not used).
- Windows never cross bags (DiffLoc clamps over the concatenated dataset, so its windows do; not copied).
- At the start of a bag, targets before the first frame are clamped to the bag's first frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from biloc_core.data.cache import FrameCache
from biloc_core.window_rule import WINDOW_STRIDES, select_window


def window_offsets(
    stamps_ns: np.ndarray, period_s: float, strides: Sequence[int] = WINDOW_STRIDES
) -> tuple[np.ndarray, np.ndarray]:
    """Windows over ONE recording, every frame as the newest once (:func:`biloc_core.window_rule.select_window`).

    Args:
        stamps_ns: (N,) int64 increasing stamps of the recording's frames. period_s: nominal scan period P.
    Returns:
        idx (N, len(strides)) int64 local frame indices (oldest first, the last column is the frame itself) and
        valid (N,) bool.
    """
    stamps = np.asarray(stamps_ns, np.int64)
    if stamps.shape[0] == 0:
        return np.zeros((0, len(strides)), np.int64), np.zeros(0, bool)
    return select_window(stamps, stamps, period_s, strides=strides)


def window_indices(
    cache: FrameCache, bags: Sequence[int] | None = None, period_s: float | None = None
) -> tuple[np.ndarray, int]:
    """Valid windows of the cache's bags (default all) as (M, 3) GLOBAL frame indices, and the invalid count.

    ``period_s``: the P of the window rule; default each bag's own nominal period (training). Evaluation passes the
    model's period, so that a model sees windows spanning the times it was trained on, as the online pipeline does.
    """
    out, invalid = [], 0
    for b in range(len(cache.bags)) if bags is None else bags:
        part = cache.bags[b]
        idx, valid = window_offsets(part.stamps_ns, part.scan_period_s if period_s is None else period_s)
        out.append(idx[valid] + cache.offsets[b])
        invalid += int((~valid).sum())
    return (np.concatenate(out) if out else np.zeros((0, 3), np.int64)), invalid


class WindowDataset(Dataset):
    """A torch map-style Dataset of windows (use it with ``torch.utils.data.DataLoader``).

    Item ``i``: dict with
        images (3, 5, H, W) float32 tensor, oldest first; masks (3, H, W) bool tensor;
        t (3, 3) float64 tensor (metres, map frame) and q (3, 4) float64 tensor (w, x, y, z): base poses;
        frames (3,) int64 global frame indices (so a batch can encode a frame shared by windows once);
        bag int.
    """

    def __init__(self, cache: FrameCache, bags: Sequence[int] | None = None) -> None:
        self.cache = cache
        self.windows, self.n_invalid = window_indices(cache, bags)

    def __len__(self) -> int:
        return int(self.windows.shape[0])

    def __getitem__(self, i: int) -> dict[str, Any]:
        frames = self.windows[i]
        pairs = [self.cache.image(int(f)) for f in frames]
        return {
            "images": torch.from_numpy(np.stack([p[0] for p in pairs])),
            "masks": torch.from_numpy(np.stack([p[1] for p in pairs])),
            "t": torch.from_numpy(self.cache.t[frames]),
            "q": torch.from_numpy(self.cache.q[frames]),
            "frames": torch.from_numpy(frames.copy()),
            "bag": int(self.cache.bag_index[frames[-1]]),
        }
