"""Packed 1-bit kernels: XNOR/XOR-popcount GEMM, attention products and binary conv2d on NumPy arrays.

Pure functions over NumPy arrays, backed by the C core in ``csrc/`` (binding ``_bitkernels``, built by setup.py).
Float/NumPy references of every function are in :mod:`biloc_core.kernels.reference`.

Conventions (see ``csrc/bitkernels.h``):

- A {-1, +1} value is packed as bit 1 <=> value < 0, so sign(0) = +1; {0, 1} planes as bit 1 <=> 1. Rows are packed
  along the contraction axis into ``uint64`` words, LSB first; padding bits are 0 and never change a result.
- ``x . w = K - 2 popcount(x XOR w)`` for {-1, +1} vectors; ``a . w = popcount(a) - 2 popcount(a AND w_neg)`` for a
  {0, 1} vector ``a`` (equal to BHViT's ``2 popcount(a AND w+) - popcount(a)``), summed over attention planes.
- Output transforms, fused into the kernel: ``int32`` (the exact integer dot products), ``float32``
  (``fl(fl(acc * scale) + bias)``, two roundings as torch's ``acc * scale + bias``), ``bits`` (packed sign bits of the
  next binary layer from exact integer thresholds: ``bit = (acc < thr) XOR flip``).

Dispatch: ``path`` is one of :data:`PATHS` or ``None`` (the ``BILOC_KERNEL_PATH`` environment variable when set, else
the best path this CPU supports). A path the CPU lacks raises :class:`~biloc_core.errors.KernelError`; it is never
executed. ``threads`` splits the output tiles over POSIX threads (default 1).

Modules (this package re-exports their public names):

- :mod:`~biloc_core.kernels.dispatch`: the paths this build and CPU run, the path / thread arguments.
- :mod:`~biloc_core.kernels.packing`: sign and plane packing, packed weight panels.
- :mod:`~biloc_core.kernels.gemm`: the GEMM and its output transforms, the binary linear layer, the attention
  products, RPReLU.
- :mod:`~biloc_core.kernels.conv`: binary conv2d.
- :mod:`~biloc_core.kernels.plans`: the model-specific block plans (one C call per block / decode).
- :mod:`~biloc_core.kernels.peak`: the peak-rate stream probes.
"""

from biloc_core.kernels.conv import PackedConv, binary_conv2d, conv_out_dim, pack_conv_weights
from biloc_core.kernels.dispatch import ENV_PATH, PATHS, available_paths, best_path, compiled_paths, resolve_path
from biloc_core.kernels.gemm import LinearPlan, attn_v, binary_linear, gemm, qk, rprelu, thresholds_from_affine
from biloc_core.kernels.packing import (
    PackedMatrix,
    pack_levels,
    pack_rows,
    pack_weight_bits,
    pack_weights,
    unpack_bits,
    words,
)
from biloc_core.kernels.peak import PROFILE_SLOTS, STREAM_VARIANTS, profile, stream_variant, stream_xor_popcount
from biloc_core.kernels.plans import (
    DEC_FIELDS,
    GC_MAX_DIL,
    MS_FIELDS,
    TL_INT_FIELDS,
    TL_LIN_FIELDS,
    TL_LINEARS,
    TL_OPTIONAL,
    TL_VEC_FIELDS,
    DecoderPlan,
    MSGDCPlan,
    TransformerPlan,
)

__all__ = [
    "DEC_FIELDS",
    "ENV_PATH",
    "GC_MAX_DIL",
    "MS_FIELDS",
    "PATHS",
    "PROFILE_SLOTS",
    "STREAM_VARIANTS",
    "TL_INT_FIELDS",
    "TL_LIN_FIELDS",
    "TL_LINEARS",
    "TL_OPTIONAL",
    "TL_VEC_FIELDS",
    "DecoderPlan",
    "LinearPlan",
    "MSGDCPlan",
    "PackedConv",
    "PackedMatrix",
    "TransformerPlan",
    "attn_v",
    "available_paths",
    "best_path",
    "binary_conv2d",
    "binary_linear",
    "compiled_paths",
    "conv_out_dim",
    "gemm",
    "pack_conv_weights",
    "pack_levels",
    "pack_rows",
    "pack_weight_bits",
    "pack_weights",
    "profile",
    "qk",
    "resolve_path",
    "rprelu",
    "stream_variant",
    "stream_xor_popcount",
    "thresholds_from_affine",
    "unpack_bits",
    "words",
]
