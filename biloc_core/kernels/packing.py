"""Bit packing: {-1, +1} signs and {0, 1} planes packed into ``uint64`` words, LSB first (bit 1 <=> value < 0;
padding bits 0), and the packed weight panels the GEMM reads."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.kernels import _bitkernels as _bk
from biloc_core.kernels.dispatch import _f32_2d, _pid, _run, _vec


def words(nbits: int) -> int:
    """Number of 64-bit words holding ``nbits`` bits."""
    return (int(nbits) + 63) // 64


def pack_rows(x: np.ndarray, offset: np.ndarray | None = None, *, path: str | None = None) -> np.ndarray:
    """Packs the signs of each row of ``x``: (M, K) float -> (M, words(K)) uint64; bit = (x - offset) < 0.

    ``offset`` (K,) is an optional per-column threshold (a learnable bias / RSign folded into the packing).
    """
    buf, sm, sk, _ = _f32_2d(x, "x")
    m, k = np.shape(x)
    out = np.empty((m, words(k)), dtype=np.uint64)
    _run(_bk.pack_rows, buf, m, k, sm, sk, _vec(offset, k, "offset"), out, words(k), _pid(path))
    return out


def pack_levels(q: np.ndarray, planes: int) -> np.ndarray:
    """Integer levels ``q`` in {0..planes} (M, K) -> {0,1} planes (planes, M, words(K)) uint64, plane p = [q >= p+1].

    BHViT's 2-bit attention matrix (levels 0..3) is the sum of its three planes; BinaryViT's 1-bit one has one plane.
    """
    buf, sm, sk, _ = _f32_2d(q, "q")
    m, k = np.shape(q)
    out = np.empty((int(planes), m, words(k)), dtype=np.uint64)
    _bk.pack_levels(buf, m, k, sm, sk, int(planes), out, words(k), m * words(k))
    return out


@dataclass(frozen=True)
class PackedMatrix:
    """The right operand of a binary GEMM (N output columns over K contraction bits) in the kernels' panel layout.

    ``panels``: uint64, shape (ceil(N / 8) * words(K) * 8,): word k of column 8 p + r at ``(p * words(K) + k) * 8 + r``.
    """

    panels: np.ndarray
    n: int
    k: int

    @property
    def kw(self) -> int:
        return words(self.k)

    def __post_init__(self) -> None:
        want = (self.n + 7) // 8 * self.kw * 8
        if self.panels.dtype != np.uint64 or self.panels.shape != (want,) or not self.panels.flags.c_contiguous:
            raise KernelError(
                f"PackedMatrix: expected contiguous uint64 panels of shape ({want},), "
                f"found {self.panels.dtype} {self.panels.shape}"
            )


def pack_weights(w: np.ndarray) -> PackedMatrix:
    """Packs the signs of ``w`` (N, K) float (a Linear weight: N outputs, K inputs) into panels; bit = w < 0.

    A transposed view is read in place (``pack_weights(v.T)`` packs V of shape (tokens, d) as d columns over tokens).
    """
    buf, sn, sk, _ = _f32_2d(w, "w")
    n, k = np.shape(w)
    panels = np.empty(((n + 7) // 8 * words(k) * 8,), dtype=np.uint64)
    _bk.pack_panels_f32(buf, n, k, sn, sk, panels)
    return PackedMatrix(panels=panels, n=n, k=k)


def pack_weight_bits(rows: np.ndarray, k: int) -> PackedMatrix:
    """Packed rows (N, words(K)) uint64 (e.g. from :func:`pack_rows`) -> a :class:`PackedMatrix`."""
    rows = np.ascontiguousarray(rows, dtype=np.uint64)
    if rows.ndim != 2 or rows.shape[1] < words(k):
        raise KernelError(f"rows: expected (N, >= {words(k)}) uint64, found {rows.shape}")
    n = rows.shape[0]
    panels = np.empty(((n + 7) // 8 * words(k) * 8,), dtype=np.uint64)
    _bk.pack_panels(rows, n, words(k), rows.shape[1], panels)
    return PackedMatrix(panels=panels, n=n, k=int(k))


def unpack_bits(bits: np.ndarray, n: int) -> np.ndarray:
    """Packed sign bits (..., words) uint64 -> (..., n) float32 in {-1, +1} (bit 1 -> -1)."""
    b = np.ascontiguousarray(bits, dtype=np.uint64)
    as_bytes = b.view(np.uint8).reshape(*b.shape[:-1], b.shape[-1] * 8)
    flat = np.unpackbits(as_bytes, axis=-1, bitorder="little")[..., : int(n)]
    return (1.0 - 2.0 * flat).astype(np.float32)
