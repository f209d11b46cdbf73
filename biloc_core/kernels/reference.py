"""Float / NumPy reference implementations of the packed kernels in :mod:`biloc_core.kernels`.

Slow and obvious on purpose: every result of the C kernels is tested bit for bit against these (and against torch).
Signs follow the kernels: sign(0) = +1.
"""

from __future__ import annotations

import numpy as np


def sign(x: np.ndarray) -> np.ndarray:
    """Elementwise sign with sign(0) = +1 (torch.sign(0) is 0): float64 in {-1, +1}, same shape as x."""
    return np.where(np.asarray(x) < 0, -1.0, 1.0)


def pack_rows(x: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
    """(M, K) float -> (M, ceil(K / 64)) uint64 sign bits (bit 1 <=> x - offset < 0), LSB first, zero padding."""
    x = np.asarray(x, dtype=np.float32)
    if offset is not None:
        x = x - np.asarray(offset, dtype=np.float32)
    m, k = x.shape
    kw = (k + 63) // 64
    bits = np.zeros((m, kw * 64), dtype=np.uint8)
    bits[:, :k] = x < 0
    return np.packbits(bits, axis=1, bitorder="little").view(np.uint64).reshape(m, kw)


def binary_matmul(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """sign(x) @ sign(w).T: x (M, K), w (N, K) -> (M, N) float64 (exact integers)."""
    return sign(x) @ sign(w).T


def affine(acc: np.ndarray, scale: np.ndarray | None, bias: np.ndarray | None) -> np.ndarray:
    """The kernels' float output transform in float32 with two roundings: fl(fl(acc * scale) + bias), per column."""
    y = np.asarray(acc, dtype=np.float32)
    if scale is not None:
        y = y * np.asarray(scale, dtype=np.float32)
    if bias is not None:
        y = y + np.asarray(bias, dtype=np.float32)
    return y


def binary_linear(
    x: np.ndarray, w: np.ndarray, scale: np.ndarray | None = None, bias: np.ndarray | None = None,
    offset: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """affine(sign(x - offset) @ sign(w).T): x (M, K), w (N, K) -> (M, N) float32."""
    xs = np.asarray(x, dtype=np.float32)
    if offset is not None:
        xs = xs - np.asarray(offset, dtype=np.float32)
    return affine(binary_matmul(xs, w), scale, bias)


def threshold_bits(acc: np.ndarray, scale: np.ndarray | None, bias: np.ndarray | None) -> np.ndarray:
    """The next layer's sign bits from the float transform: affine(acc) < 0 -> (M, N) bool."""
    return affine(acc, scale, bias) < 0


def levels_matmul(levels: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Quantised attention levels (..., M, N) in {0..L} times sign(v) (..., N, d) -> (..., M, d) float64."""
    return np.asarray(levels, dtype=np.float64) @ sign(v)


def qk(q: np.ndarray, k: np.ndarray) -> np.ndarray:
    """sign(q) @ sign(k)^T over the last two axes: q (..., M, d), k (..., N, d) -> (..., M, N) float64."""
    return sign(q) @ np.swapaxes(sign(k), -1, -2)


def conv2d(
    x: np.ndarray, w: np.ndarray, stride: tuple[int, int] = (1, 1), padding: tuple[int, int] = (0, 0),
    dilation: tuple[int, int] = (1, 1), groups: int = 1,
) -> np.ndarray:  # fmt: skip
    """conv2d of sign(x) (N, C, H, W) with sign(w) (Cout, C / groups, kh, kw), zero padding -> (N, Cout, OH, OW)."""
    xs = np.pad(sign(x), ((0, 0), (0, 0), (padding[0], padding[0]), (padding[1], padding[1])))
    ws = sign(w)
    n, c, h, wd = xs.shape
    cout, cin_g, kh, kw = ws.shape
    oh = (h - dilation[0] * (kh - 1) - 1) // stride[0] + 1
    ow = (wd - dilation[1] * (kw - 1) - 1) // stride[1] + 1
    out = np.zeros((n, cout, oh, ow))
    cout_g = cout // groups
    for g in range(groups):
        xg = xs[:, g * cin_g : (g + 1) * cin_g]
        wg = ws[g * cout_g : (g + 1) * cout_g]
        for i in range(kh):
            for j in range(kw):
                r0, c0 = i * dilation[0], j * dilation[1]
                patch = xg[
                    :, :, r0 : r0 + stride[0] * (oh - 1) + 1 : stride[0], c0 : c0 + stride[1] * (ow - 1) + 1 : stride[1]
                ]
                out[:, g * cout_g : (g + 1) * cout_g] += np.einsum("nchw,oc->nohw", patch, wg[:, :, i, j])
    return out
