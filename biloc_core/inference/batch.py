"""Encoding frames and decoding windows in batches (evaluation, validation), with the noise contract of the online
pipeline: the x_T of a window comes from its own generator seeded by (seed, newest frame's stamp), so an estimate
depends neither on the batch size nor on which other scans were processed or dropped."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from biloc_core.geometry import POSE_DIM
from biloc_core.seeding import mix_seed
from biloc_core.window_rule import WINDOW


def hypothesis_noise(seed: int, stamps_ns: Sequence[int] | np.ndarray, k: int) -> torch.Tensor:
    """x_T of the windows whose newest frames have ``stamps_ns``: (B, K, 3, 6) float32 ~ N(0, I).

    Window b's generator is ``torch.Generator().manual_seed(mix_seed(seed, stamps_ns[b]))``; hypothesis j is its
    (j+1)-th ``randn(3, 6)`` draw, so the first hypotheses do not depend on K: hypothesis 0 of any K is the K = 1
    answer (one ``randn(K, 3, 6)`` would not give that: torch fills large tensors in vectorised blocks)."""
    stamps = np.asarray(stamps_ns, np.int64).reshape(-1)
    out = torch.empty((stamps.shape[0], int(k), WINDOW, POSE_DIM))
    for b, s in enumerate(stamps.tolist()):
        g = torch.Generator().manual_seed(mix_seed(int(seed), int(s)))
        for j in range(int(k)):
            out[b, j] = torch.randn((WINDOW, POSE_DIM), generator=g)
    return out


@torch.no_grad()
def encode_frames(
    encode: Callable[[torch.Tensor], torch.Tensor],
    images: Callable[[np.ndarray], np.ndarray],
    n_frames: int,
    batch_size: int = 32,
) -> torch.Tensor:
    """Every frame encoded once: ``images(indices) -> (n, 5, H, W)`` float32 -> features (n_frames, D)."""
    out = []
    for s in range(0, n_frames, batch_size):
        idx = np.arange(s, min(s + batch_size, n_frames))
        out.append(encode(torch.from_numpy(np.ascontiguousarray(images(idx), dtype=np.float32))).float())
    return torch.cat(out, 0)


@torch.no_grad()
def decode_windows(
    decode: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    features: torch.Tensor,
    windows: np.ndarray,
    stamps_ns: np.ndarray,
    k: int,
    seed: int = 0,
    batch_size: int = 32,
) -> torch.Tensor:
    """Normalised hypotheses of the newest frame of each window.

    Args:
        decode: ``decode(window_features (B, 3, D), x_init (B, K, 3, 6)) -> (B, K, 6)``.
        features: (F, D) per-frame features; windows: (N, 3) frame indices oldest -> newest.
        stamps_ns: (N,) stamp of each window's SCORED (newest) frame: it keys the window's noise
            (:func:`hypothesis_noise`); the feature-use control passes the scored window's stamp with another
            window's features.
        k: hypotheses per window.
    Returns:
        (N, K, 6).
    """
    stamps = np.asarray(stamps_ns, np.int64)
    if stamps.shape[0] != windows.shape[0]:
        raise ValueError(f"one stamp per window: {stamps.shape[0]} stamps for {windows.shape[0]} windows")
    out = []
    for s in range(0, windows.shape[0], batch_size):
        w = torch.from_numpy(np.asarray(windows[s : s + batch_size], np.int64)).to(features.device)
        x = hypothesis_noise(seed, stamps[s : s + batch_size], k).to(device=features.device, dtype=features.dtype)
        out.append(decode(features[w], x))
    return torch.cat(out, 0)
