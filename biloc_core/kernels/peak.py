"""Peak-rate probes: the plain XOR + popcount + ADD streams that measure one core's bit-MAC rate
(``biloc bench kernels``), and the C core's profile of where its block / decode calls spend their time
(``biloc bench model``)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.kernels import _bitkernels as _bk
from biloc_core.kernels.dispatch import _pid, _run


def stream_xor_popcount(a: np.ndarray, b: np.ndarray, reps: int, *, path: str | None = None) -> int:
    """sum over ``reps`` of sum_k popcount(a[k] XOR b[k]) with the path's plain XOR + popcount + ADD stream.

    a, b: (n,) uint64. Used to measure the peak bit-MAC rate of one core (``biloc bench kernels``).
    """
    a = np.ascontiguousarray(a, dtype=np.uint64)
    b = np.ascontiguousarray(b, dtype=np.uint64)
    if a.shape != b.shape or a.ndim != 1:
        raise KernelError(f"stream: expected two (n,) uint64 arrays, found {a.shape} and {b.shape}")
    return int(_run(_bk.stream, a, b, a.shape[0], int(reps), _pid(path)))


#: XOR + popcount + ADD stream variants (see ``bk_stream_variant`` in csrc/bitkernels.h)
STREAM_VARIANTS: tuple[str, ...] = ("portable", "popcnt", "avx2-vpshufb", "avx2+popcnt", "avx512-vpopcntq", "neon-cnt")


def stream_variant(variant: str, a: np.ndarray, b: np.ndarray, reps: int) -> int | None:
    """Like :func:`stream_xor_popcount` for one named variant of :data:`STREAM_VARIANTS`; None where it cannot run."""
    if variant not in STREAM_VARIANTS:
        raise KernelError(f"stream variant: expected one of {STREAM_VARIANTS}, found {variant!r}")
    a = np.ascontiguousarray(a, dtype=np.uint64)
    b = np.ascontiguousarray(b, dtype=np.uint64)
    if a.shape != b.shape or a.ndim != 1:
        raise KernelError(f"stream: expected two (n,) uint64 arrays, found {a.shape} and {b.shape}")
    try:
        return int(_bk.stream_variant(variant, a, b, a.shape[0], int(reps)))
    except RuntimeError:
        return None


#: The C core's profile slots (``BK_PROF_*`` in csrc/bitkernels.h), seconds each: the blocks' binary linears (input
#: packing, XOR GEMM, scale + bias), binary attention products (Q K^T, levels x V, operand packing), binary convs, whole
#: decoder-trunk calls, whole BHViT stage calls, whole DDIM decode calls (their trunks included).
PROFILE_SLOTS: tuple[str, ...] = ("binary_linear", "binary_attention", "binary_conv", "trunk", "blocks", "decode")


@contextmanager
def profile() -> Iterator[dict[str, float]]:
    """Profiles the C block and decode calls of this thread inside the ``with`` block; the yielded dict is filled
    with the seconds of every :data:`PROFILE_SLOTS` slot when the block exits. Two clock reads per timed part."""
    out: dict[str, float] = {}
    _bk.profile_enable(True)
    try:
        yield out
    finally:
        values = _bk.profile_read()
        _bk.profile_enable(False)
        if len(values) != len(PROFILE_SLOTS):
            raise KernelError(f"profile: the C core has {len(values)} slots, expected {len(PROFILE_SLOTS)}")
        out.update(zip(PROFILE_SLOTS, values, strict=True))
