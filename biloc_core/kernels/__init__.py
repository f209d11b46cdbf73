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
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.kernels import _bitkernels as _bk

PATHS: tuple[str, ...] = ("scalar", "avx2", "avx512", "neon")
ENV_PATH = "BILOC_KERNEL_PATH"
_PATH_IDS = {"auto": 0, "scalar": 1, "avx2": 2, "avx512": 3, "neon": 4}
_OUT_KINDS = {"int32": 0, "float32": 1, "bits": 2}
_OP_XOR, _OP_AND = 0, 1

__all__ = [
    "PATHS",
    "PackedConv",
    "LinearPlan",
    "PackedMatrix",
    "attn_v",
    "available_paths",
    "best_path",
    "binary_conv2d",
    "binary_linear",
    "compiled_paths",
    "gemm",
    "pack_conv_weights",
    "pack_levels",
    "pack_rows",
    "pack_weights",
    "qk",
    "resolve_path",
    "rprelu",
    "stream_variant",
    "stream_xor_popcount",
    "thresholds_from_affine",
    "TransformerPlan",
    "DecoderPlan",
    "DEC_FIELDS",
    "MS_FIELDS",
    "MSGDCPlan",
    "unpack_bits",
    "words",
]


# ----------------------------------------------------------------------------------------------------------- dispatch
def compiled_paths() -> list[str]:
    """Dispatch paths this build holds code for (x86-64: scalar, avx2, avx512; aarch64: scalar, neon)."""
    return list(_path_table()[0])


def available_paths() -> list[str]:
    """Dispatch paths this CPU (and OS) can execute, worst to best."""
    return list(_path_table()[1])


def best_path() -> str:
    """The fastest path this CPU supports."""
    return _path_table()[2]


@lru_cache(maxsize=1)
def _path_table() -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """(compiled, supported, best): facts of this build and CPU, asked once (cpuid is slow inside a VM)."""
    info = {p: _bk.path_info(_PATH_IDS[p]) for p in PATHS}
    return (
        tuple(p for p in PATHS if info[p][1]),
        tuple(p for p in PATHS if info[p][2]),
        str(_bk.path_info(_bk.best_path())[0]),
    )


def resolve_path(path: str | None = None) -> str:
    """Name of the path a call with ``path`` runs on.

    ``None`` or ``"auto"``: ``$BILOC_KERNEL_PATH`` when set, else :func:`best_path`. Raises KernelError for an unknown
    name or a path this CPU cannot execute (e.g. ``"avx512"`` on a CPU without AVX-512 VPOPCNTDQ).
    """
    name = path if path not in (None, "auto") else (os.environ.get(ENV_PATH) or "auto")
    if name not in _PATH_IDS:
        raise KernelError(f"kernel path: expected one of {('auto', *PATHS)}, found {name!r}")
    if name == "auto":
        return best_path()
    if name not in _path_table()[1]:
        raise KernelError(
            f"kernel path {name!r} cannot run here: this CPU/build supports {available_paths()} "
            f"(compiled: {compiled_paths()})"
        )
    return name


def _pid(path: str | None) -> int:
    """Path id for the C core. None -> 0 (auto): the core itself reads $BILOC_KERNEL_PATH, cheaply, on every call."""
    return 0 if path is None else _PATH_IDS[resolve_path(path)]


def _run(fn: Callable[..., Any], *args: Any) -> Any:
    """Calls the binding; its errors (bad sizes, a refused path) become KernelError with the reason."""
    try:
        return fn(*args)
    except (ValueError, RuntimeError) as err:
        resolve_path(None)  # a bad $BILOC_KERNEL_PATH raises its own, clearer KernelError
        raise KernelError(f"{fn.__name__}: {err}") from err


def _threads(threads: int) -> int:
    if int(threads) < 1:
        raise KernelError(f"threads: expected >= 1, found {threads}")
    return int(threads)


# ------------------------------------------------------------------------------------------------------------ packing
def words(nbits: int) -> int:
    """Number of 64-bit words holding ``nbits`` bits."""
    return (int(nbits) + 63) // 64


def _f32_2d(x: np.ndarray, name: str) -> tuple[np.ndarray, int, int, bool]:
    """A float32 2-D view as (buffer, stride0, stride1, transposed) with element strides into a contiguous buffer."""
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise KernelError(f"{name}: expected a 2-D array, found shape {x.shape}")
    if x.flags.c_contiguous:
        return x, x.shape[1], 1, False
    if x.T.flags.c_contiguous:  # a transposed view: read it in place through its strides
        return x.T, 1, x.shape[0], True
    x = np.ascontiguousarray(x)
    return x, x.shape[1], 1, False


def _vec(v: np.ndarray | None, n: int, name: str, dtype: type = np.float32) -> np.ndarray | None:
    if v is None:
        return None
    if type(v) is np.ndarray and v.dtype == dtype and v.shape == (n,) and v.flags.c_contiguous:
        return v  # the common case, kept cheap
    out = np.ascontiguousarray(v, dtype=dtype).reshape(-1)
    if out.shape[0] != n:
        raise KernelError(f"{name}: expected {n} values, found {out.shape[0]}")
    return out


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


# --------------------------------------------------------------------------------------------------------------- GEMM
def thresholds_from_affine(
    scale: np.ndarray | None, bias: np.ndarray | None, n: int, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Exact integer thresholds of the sign of an affine output transform.

    For every integer ``acc`` in [-k, k]: ``((acc < thr) XOR flip) == (fl(fl(acc * scale) + bias) < 0)`` in float32;
    negative scales give ``flip = 1`` (the comparison turns around). Returns thr (n,) int32 and flip (n,) uint8.
    """
    thr = np.empty((int(n),), dtype=np.int32)
    flip = np.empty((int(n),), dtype=np.uint8)
    _bk.thresholds(_vec(scale, n, "scale"), _vec(bias, n, "bias"), int(n), int(k), thr, flip)
    return thr, flip


def gemm(
    a: np.ndarray,
    w: PackedMatrix,
    *,
    op: str = "xor",
    out: str = "int32",
    scale: np.ndarray | None = None,
    bias: np.ndarray | None = None,
    thr: np.ndarray | None = None,
    flip: np.ndarray | None = None,
    corr: np.ndarray | None = None,
    threads: int = 1,
    path: str | None = None,
) -> np.ndarray:
    """Binary GEMM of packed rows ``a`` with packed weights ``w`` and a fused output transform.

    a: (M, >= w.kw) uint64 (``op="xor"``, {-1,+1} rows) or (planes, M, >= w.kw) uint64 (``op="and"``, {0,1} planes
    summed). acc = K - 2 popcount(a XOR w) resp. sum_p popcount(a_p) - 2 popcount(a_p AND w), minus ``corr`` (M, N)
    int32 when given. Returns (M, N) int32 (``out="int32"``), (M, N) float32 ``fl(fl(acc * scale) + bias)``
    (``out="float32"``; scale/bias (N,), None = 1 / 0) or (M, words(N)) uint64 packed bits
    ``(acc < thr) XOR flip`` (``out="bits"``; thr (N,) int32, flip (N,) uint8 or None).
    """
    a = np.asarray(a)
    if a.dtype != np.uint64:
        raise KernelError(f"a: expected uint64 packed rows, found {a.dtype}")
    if op == "xor":
        if a.ndim != 2:
            raise KernelError(f"a: expected (M, words) for op='xor', found shape {a.shape}")
        a3, opid = a[None], _OP_XOR
    elif op == "and":
        if a.ndim != 3:
            raise KernelError(f"a: expected (planes, M, words) for op='and', found shape {a.shape}")
        a3, opid = a, _OP_AND
    else:
        raise KernelError(f"op: expected 'xor' or 'and', found {op!r}")
    a3 = np.ascontiguousarray(a3)
    planes, m, lda = a3.shape
    if lda < w.kw:
        raise KernelError(f"a: expected rows of >= {w.kw} words for K = {w.k}, found {lda}")
    if out not in _OUT_KINDS:
        raise KernelError(f"out: expected one of {tuple(_OUT_KINDS)}, found {out!r}")
    n = w.n
    if out == "bits":
        if thr is None:
            raise KernelError("out='bits': expected thresholds thr (N,) int32, found None")
        res = np.zeros((m, words(n)), dtype=np.uint64)
        ldo = words(n) * 8
    else:
        res = np.empty((m, n), dtype=np.int32 if out == "int32" else np.float32)
        ldo = n
    corr_a = None
    if corr is not None:
        corr_a = np.ascontiguousarray(corr, dtype=np.int32)
        if corr_a.shape != (m, n):
            raise KernelError(f"corr: expected shape {(m, n)}, found {corr_a.shape}")
    _run(
        _bk.gemm,
        opid,
        a3,
        m,
        lda,
        planes,
        m * lda,
        w.panels,
        n,
        w.k,
        w.kw,
        corr_a,
        n,
        _OUT_KINDS[out],
        _vec(scale, n, "scale"),
        _vec(bias, n, "bias"),
        _vec(thr, n, "thr", np.int32),
        _vec(flip, n, "flip", np.uint8),
        res,
        ldo,
        _pid(path),
        _threads(threads),
    )
    return res


def binary_linear(
    x: np.ndarray,
    w: PackedMatrix,
    *,
    scale: np.ndarray | None = None,
    bias: np.ndarray | None = None,
    offset: np.ndarray | None = None,
    out: str = "float32",
    thr: np.ndarray | None = None,
    flip: np.ndarray | None = None,
    threads: int = 1,
    path: str | None = None,
) -> np.ndarray:
    """A binary linear layer on real inputs in one kernel call (packing of x included): (M, K) float -> (M, N).

    ``out="float32"``: ``fl(fl((sign(x - offset) . sign(w)) * scale) + bias)``; ``"int32"``: the dot products;
    ``"bits"``: (M, words(N)) uint64 packed signs of the next layer ``(acc < thr) XOR flip``.
    A one-shot :class:`LinearPlan` (the same checks and the same kernel call).
    """
    plan = LinearPlan(w, scale=scale, bias=bias, offset=offset, out=out, thr=thr, flip=flip, threads=threads, path=path)
    return plan(x)


class LinearPlan:
    """A binary linear layer prepared once (weights packed, transform vectors checked, path resolved), run many times.

    ``plan(x)``: (M, K) float32 -> (M, N) float32 / int32, or (M, words(N)) uint64 bits, exactly as
    :func:`binary_linear` with the same arguments, with the per-call Python work cut to one allocation and one call.
    """

    def __init__(
        self,
        w: PackedMatrix,
        *,
        scale: np.ndarray | None = None,
        bias: np.ndarray | None = None,
        offset: np.ndarray | None = None,
        out: str = "float32",
        thr: np.ndarray | None = None,
        flip: np.ndarray | None = None,
        threads: int = 1,
        path: str | None = None,
    ):
        if out not in _OUT_KINDS:
            raise KernelError(f"out: expected one of {tuple(_OUT_KINDS)}, found {out!r}")
        if out == "bits" and thr is None:
            raise KernelError("out='bits': expected thresholds thr (N,) int32, found None")
        self.w = w
        self.out = out
        self.scale, self.bias = _vec(scale, w.n, "scale"), _vec(bias, w.n, "bias")
        self.offset = _vec(offset, w.k, "offset")
        self.thr, self.flip = _vec(thr, w.n, "thr", np.int32), _vec(flip, w.n, "flip", np.uint8)
        self.threads = _threads(threads)
        resolve_path(path)  # refuse a path this CPU cannot run now, not at the first call
        self.path_id = _pid(path)
        self._dtype = np.float32 if out == "float32" else np.int32

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if type(x) is not np.ndarray or x.dtype != np.float32 or not x.flags.c_contiguous:
            x = np.ascontiguousarray(x, dtype=np.float32)
        w = self.w
        if x.ndim != 2 or x.shape[1] != w.k:
            raise KernelError(f"x: expected (M, {w.k}), found {x.shape}")
        m = x.shape[0]
        if self.out == "bits":
            res, ldo = np.zeros((m, words(w.n)), dtype=np.uint64), words(w.n) * 8
        else:
            res, ldo = np.empty((m, w.n), dtype=self._dtype), w.n
        _run(
            _bk.linear,
            x, m, w.k, w.k, self.offset, w.panels, w.n, _OUT_KINDS[self.out], self.scale, self.bias, self.thr,
            self.flip, res, ldo, self.path_id, self.threads,
        )  # fmt: skip
        return res

    def run_f32(self, x: np.ndarray) -> np.ndarray:
        """``self(x)`` for a plan with ``out="float32"`` on an x the caller guarantees to be a C-contiguous (M, K)
        float32 array (the deploy runtime's hot path: no argument normalisation). The C core still checks sizes."""
        m, w = x.shape[0], self.w
        res = np.empty((m, w.n), dtype=np.float32)
        _run(
            _bk.linear,
            x, m, w.k, w.k, self.offset, w.panels, w.n, 1, self.scale, self.bias, None, None, res, w.n,
            self.path_id, self.threads,
        )  # fmt: skip
        return res


def qk(q: np.ndarray, k: np.ndarray, *, threads: int = 1, path: str | None = None) -> np.ndarray:
    """Binary Q K^T: q (B, M, d), k (B, N, d) float -> (B, M, N) int32 = sign(q) . sign(k)^T per batch entry.

    One kernel call packs q (rows) and k (panels) of every batch entry and runs the XOR-popcount GEMMs.
    """
    q = np.ascontiguousarray(q, dtype=np.float32)
    k = np.ascontiguousarray(k, dtype=np.float32)
    if q.ndim != 3 or k.ndim != 3 or q.shape[0] != k.shape[0] or q.shape[2] != k.shape[2]:
        raise KernelError(f"qk: expected q (B, M, d) and k (B, N, d), found {q.shape} and {k.shape}")
    (b, m, d), n = q.shape, k.shape[1]
    out = np.empty((b, m, n), dtype=np.int32)
    _run(_bk.qk, q, k, b, m, n, d, out, _pid(path), _threads(threads))
    return out


def attn_v(
    levels: np.ndarray, v: np.ndarray, planes: int = 3, *, threads: int = 1, path: str | None = None
) -> np.ndarray:
    """Quantised attention times binary values: levels (B, M, N) in {0..planes}, v (B, N, d) float -> (B, M, d) int32.

    Equals ``levels @ sign(v)``: each level matrix is split into ``planes`` {0,1} planes ([q >= 1], [q >= 2], ...)
    and the planes are summed inside one AND-popcount GEMM (BHViT: planes = 3; BinaryViT: planes = 1).
    """
    levels = np.ascontiguousarray(levels, dtype=np.float32)
    v = np.ascontiguousarray(v, dtype=np.float32)
    if levels.ndim != 3 or v.ndim != 3 or levels.shape[0] != v.shape[0] or levels.shape[2] != v.shape[1]:
        raise KernelError(f"attn_v: expected levels (B, M, N) and v (B, N, d), found {levels.shape} and {v.shape}")
    (b, m, n), d = levels.shape, v.shape[2]
    out = np.empty((b, m, d), dtype=np.int32)
    _run(_bk.attn_v, levels, v, b, m, n, d, int(planes), out, _pid(path), _threads(threads))
    return out


# --------------------------------------------------------------------------------------------------- elementwise
def rprelu(
    y: np.ndarray,
    gamma: np.ndarray,
    slope: np.ndarray,
    zeta: np.ndarray,
    res: np.ndarray | None = None,
    out: np.ndarray | None = None,
    accumulate: bool = False,
    affine: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Per-channel affine + residual add + RPReLU in one pass over (M, C) float32 rows: ``act(norm(y) + res)``.

    ``a = y * s + t`` with ``affine = (s, t)`` (C,) (a folded BatchNorm; None: a = y); ``t = a + res`` (``res``
    (M, P) with C % P == 0 is read repeated along the channels, ``res[i, j mod P]``; None: t = a),
    ``u = t - gamma``, ``v = u if u >= 0 else slope * u``, ``w = v + zeta`` (gamma, slope, zeta (C,));
    ``out = out + w`` with ``accumulate`` else ``w``. Each step is one IEEE float32 operation in that order (no FMA),
    so the result is bit-equal to the same sequence of torch ops. ``out`` may be ``y`` (in place); default: new.
    """
    if y.dtype != np.float32 or y.ndim != 2 or not y.flags.c_contiguous:
        raise KernelError(f"rprelu: expected a C-contiguous (M, C) float32 y, found {y.dtype} {y.shape}")
    m, c = y.shape
    p = c
    if res is not None:
        if res.dtype != np.float32 or res.ndim != 2 or res.shape[0] != m or not res.flags.c_contiguous:
            raise KernelError(f"rprelu: expected a C-contiguous ({m}, P) float32 res, found {res.dtype} {res.shape}")
        p = res.shape[1]
        if p < 1 or c % p:
            raise KernelError(f"rprelu: the residual width {p} must divide the channels {c}")
    if out is None:
        if accumulate:
            raise KernelError("rprelu: accumulate=True needs the out array to add to")
        out = np.empty_like(y)
    elif out.dtype != np.float32 or out.shape != (m, c) or not out.flags.c_contiguous:
        raise KernelError(f"rprelu: expected a C-contiguous ({m}, {c}) float32 out, found {out.dtype} {out.shape}")
    a_s, a_t = (None, None) if affine is None else (_vec(affine[0], c, "affine scale"), _vec(affine[1], c, "shift"))
    _run(
        _bk.rprelu, y, a_s, a_t, res, m, c, p, _vec(gamma, c, "gamma"), _vec(slope, c, "slope"), _vec(zeta, c, "zeta"),
        out, int(bool(accumulate)),
    )  # fmt: skip
    return out


# ------------------------------------------------------------------------------------------------ transformer layers
#: Fields of one layer of the flat description of :class:`TransformerPlan`, in the order of the C core's ``BK_TL_*``
#: enum (``csrc/bitkernels.h``): five integers, then float vectors (None where optional), then six linears.
TL_INT_FIELDS: tuple[str, ...] = ("d", "heads", "ffn", "planes", "mult")
TL_VEC_FIELDS: tuple[str, ...] = (
    "n1_s", "n1_t", "n2_s", "n2_t", "thr_q", "thr_k", "thr_v", "level_alpha", "level_zp",
    "ctx_s", "ctx_t", "ctx_gamma", "ctx_slope", "ctx_zeta", "ls_attn_s", "ls_attn_m", "ls_mlp_s", "ls_mlp_m",
)  # fmt: skip
TL_OPTIONAL: frozenset[str] = frozenset({"ls_attn_s", "ls_attn_m", "ls_mlp_s", "ls_mlp_m", "offset", "bias"})
TL_LINEARS: tuple[str, ...] = ("q", "k", "v", "o", "fc1", "fc2")
TL_LIN_FIELDS: tuple[str, ...] = ("w", "offset", "scale", "bias", "bn_s", "bn_t", "gamma", "slope", "zeta")


#: The extra fields of a BHViT MSMHA block (``BK_MS_*``): integers H, W, wh, ww, shift_taps and float vectors.
MS_FIELDS: tuple[str, ...] = (
    "H", "W", "wh", "ww", "a1", "ln_g", "ln_b", "ln_eps", "parm", "shift_taps", "shift_w", "shift_b",
)  # fmt: skip
_MS_INTS = frozenset({"H", "W", "wh", "ww", "shift_taps"})


class TransformerPlan:
    """Fully binary transformer blocks run by ONE C call (math in ``csrc/bitkernels.h``).

    ``kind="layers"``: pre-norm encoder layers on B sequences of L tokens (``bk_transformer_f32``, the students'
    decoder trunk); ``kind="msmha"``: BHViT MSMHA blocks on B images of an H x W token grid (``bk_msmha_f32``).
    ``layers``: one dict per layer with the integers of :data:`TL_INT_FIELDS` (``mult`` 1 for 1-bit attention, 3
    for BHViT's 2-bit), the float32 vectors of :data:`TL_VEC_FIELDS` ((d,) each, ``level_alpha`` / ``level_zp``
    (heads,); LayerScales None when absent) and, under each name of :data:`TL_LINEARS`, a dict with ``w`` (the
    :class:`PackedMatrix` of the binary weight) and the vectors ``offset`` (K,) or None, ``scale``, ``bias`` (or
    None), ``bn_s``, ``bn_t``, ``gamma``, ``slope``, ``zeta`` (N,); for "msmha" also :data:`MS_FIELDS` (``ln_eps``
    a float, ``shift_w`` (d, shift_taps) or None when ``shift_taps`` is 0). Everything is copied once into three
    flat blobs (float32 values, uint64 weight words, an int64 table of offsets) that the C core checks and reads.
    """

    def __init__(self, layers: list[dict[str, Any]], *, kind: str = "layers", path: str | None = None):
        if kind not in ("layers", "msmha"):
            raise KernelError(f"transformer: kind must be 'layers' or 'msmha', found {kind!r}")
        fields, lin0, lin_fields, ms_fields = _bk.transformer_fields()[:4]
        n_vec = len(TL_INT_FIELDS) + len(TL_VEC_FIELDS)
        expected = (n_vec + len(TL_LINEARS) * len(TL_LIN_FIELDS), n_vec, len(TL_LIN_FIELDS))
        if (fields, lin0, lin_fields) != expected or ms_fields != fields + len(MS_FIELDS):
            raise KernelError(f"transformer: the C core's table layout {(fields, lin0, lin_fields)} is not {expected}")
        floats: list[np.ndarray] = []
        words_: list[np.ndarray] = []
        table = [len(layers), ms_fields if kind == "msmha" else fields]
        n_f = n_w = 0

        def put(v: Any, n: int, name: str) -> int:
            nonlocal n_f
            if v is None:
                if name not in TL_OPTIONAL:
                    raise KernelError(f"transformer: {name} is required, found None")
                return -1
            arr = _vec(np.asarray(v, dtype=np.float32).reshape(-1), n, name)
            assert arr is not None
            floats.append(arr)
            n_f += n
            return n_f - n

        self.kind = kind
        self.d = int(layers[0]["d"]) if layers else 0
        self._macs: list[tuple[int, int]] = []  # per layer: binary MACs of q, k, v per attention row; of o, fc1, fc2
        self._attn: list[tuple[int, int, int]] = []  # (heads, head_dim, planes) per layer
        self._geom: list[tuple[int, int, int, int]] = []  # (H, W, wh, ww) per MSMHA block
        self.tap_widths: list[int] = []
        for layer in layers:
            d, heads, ffn = int(layer["d"]), int(layer["heads"]), int(layer["ffn"])
            if d != self.d:
                raise KernelError(f"transformer: every layer must have width {self.d}, found {d}")
            table += [int(layer[f]) for f in TL_INT_FIELDS]
            qkv_macs = row_macs = 0
            for f in TL_VEC_FIELDS:
                table.append(put(layer[f], heads if f.startswith("level_") else d, f))
            for name in TL_LINEARS:
                lin = layer[name]
                w: PackedMatrix = lin["w"]
                k, n = (ffn if name == "fc2" else d), (ffn if name == "fc1" else d)
                if (w.k, w.n) != (k, n):
                    raise KernelError(f"transformer: linear {name} must be {k} -> {n}, found {w.k} -> {w.n}")
                words_.append(np.ascontiguousarray(w.panels, dtype=np.uint64))
                table.append(n_w)
                n_w += w.panels.size
                table += [put(lin[f], k if f == "offset" else n, f) for f in TL_LIN_FIELDS[1:]]
                if name in ("q", "k", "v"):
                    qkv_macs += k * n
                else:
                    row_macs += k * n
            self._macs.append((qkv_macs, row_macs))
            if kind == "msmha":
                taps = int(layer["shift_taps"])
                for f in MS_FIELDS:
                    if f in _MS_INTS:
                        table.append(int(layer[f]))
                    elif f == "ln_eps":
                        table.append(put(np.float32(layer[f]), 1, f))
                    elif f == "shift_w":
                        table.append(put(layer[f], d * taps, f) if taps else -1)
                    elif f == "shift_b":
                        table.append(put(layer[f], d, f) if taps else -1)
                    else:
                        table.append(put(layer[f], d, f))
                self._geom.append(tuple(int(layer[f]) for f in ("H", "W", "wh", "ww")))  # type: ignore[arg-type]
            self._attn.append((heads, d // heads, int(layer["planes"])))
            self.tap_widths.append(ffn)
        self._table = np.asarray(table, dtype=np.int64)
        self._f = np.concatenate(floats) if floats else np.zeros(1, np.float32)
        self._w = np.concatenate(words_) if words_ else np.zeros(1, np.uint64)
        resolve_path(path)
        self.path_id = _pid(path)
        self.n_layers = len(layers)

    def _seq(self, i: int, b: int, seq: int) -> tuple[int, int, int]:
        """(attention sequences, their length, token rows) of layer i on a batch of b (sequences or images)."""
        if self.kind == "layers":
            return b, seq, b * seq
        h, w, wh, ww = self._geom[i]
        nw = (h // wh) * (w // ww)
        return b * nw, wh * ww + nw, b * h * w

    def binary_macs(self, b: int, seq: int = 0) -> int:
        """Binary MACs of one run on b sequences of ``seq`` tokens ("layers") or b images ("msmha"): linears,
        Q K^T and A V over its planes."""
        total = 0
        for i, (h, dh, planes) in enumerate(self._attn):
            n_seq, length, rows = self._seq(i, b, seq)
            total += n_seq * length * self._macs[i][0] + rows * self._macs[i][1]
            total += n_seq * h * dh * length * length * (1 + planes)
        return total

    def tap_sizes(self, b: int, seq: int = 0) -> list[tuple[int, int, int, int]]:
        """Per layer the float counts of its taps: (attention input, projection input, MLP input, MLP hidden)."""
        out = []
        for i, ffn in enumerate(self.tap_widths):
            n_seq, length, rows = self._seq(i, b, seq)
            out.append((n_seq * length * self.d, rows * self.d, rows * self.d, rows * ffn))
        return out

    def run(self, x: np.ndarray, taps: np.ndarray | None = None, *, path: str | None = None) -> np.ndarray:
        """x (B, L, d) C-contiguous float32 ("msmha": L = H W tokens of each image), IN PLACE -> x. ``taps``: None
        or a float32 array of ``sum(tap_sizes)`` values that receives each layer's binary-linear inputs (see the C
        header). ``path``: a dispatch path for this call (default: the plan's)."""
        if type(x) is not np.ndarray or x.dtype != np.float32 or not x.flags.c_contiguous or x.ndim != 3:
            raise KernelError(f"transformer: expected a C-contiguous (B, L, d) float32 x, found {x.dtype} {x.shape}")
        if x.shape[2] != self.d:
            raise KernelError(f"transformer: expected width {self.d}, found {x.shape[2]}")
        pid = self.path_id if path is None else _pid(path)
        if self.kind == "msmha":
            h, w = self._geom[0][:2] if self._geom else (0, 0)
            if x.shape[1] != h * w:
                raise KernelError(f"transformer: expected {h} x {w} = {h * w} tokens per image, found {x.shape[1]}")
            _run(_bk.msmha, x, x.shape[0], self._table, self._f, self._w, taps, pid)
        else:
            _run(_bk.transformer, x, x.shape[0], x.shape[1], self._table, self._f, self._w, taps, pid)
        return x


#: Fields of the real parts of :class:`DecoderPlan`, in the order of the C core's ``BK_DEC_*`` enum.
DEC_FIELDS: tuple[str, ...] = (
    "d", "feat", "n_freqs", "time_dim", "hidden", "pivot_flag", "predict_x0", "freqs", "w_in", "b_in", "w_h1", "b_h1",
    "ln_g", "ln_b", "ln_eps", "w_h2", "b_h2",
)  # fmt: skip
_DEC_INTS = frozenset({"d", "feat", "n_freqs", "time_dim", "hidden", "pivot_flag", "predict_x0"})
POSE_DIM = 6


class DecoderPlan:
    """The students' whole DDIM decode as ONE C call (``bk_ddim_decode_f32``; math in ``csrc/bitkernels.h``).

    ``trunk``: the :class:`TransformerPlan` (kind "layers") of the binary encoder layers; ``real``: the real-valued
    parts as float32 arrays, copied once into one blob: ``freqs`` (F,) of the harmonic pose embedding, ``w_in``
    (d, in_dim) and ``b_in`` (d,) of the input projection (in_dim = 6 (2F + 1) + time_dim + feat + pivot_flag, the
    [pose embedding, time embedding, feature, flag] order), the head ``w_h1`` (hidden, d), ``b_h1``, ``ln_g``,
    ``ln_b`` (hidden,), ``ln_eps`` (float), ``w_h2`` (6, hidden), ``b_h2`` (6,), and the integers ``feat``,
    ``time_dim``, ``pivot_flag`` (0 / 1), and ``predict_x0`` (optional, default 0: the head outputs the noise; 1: the
    pose x0, from which each step derives the noise). The weights are stored transposed (input-major) for the C
    loops.
    """

    def __init__(self, trunk: TransformerPlan, real: dict[str, Any]):
        if trunk.kind != "layers" or trunk.n_layers < 1:
            raise KernelError(f"decoder: expected a trunk of >= 1 encoder layers, found {trunk.kind} {trunk.n_layers}")
        if _bk.decoder_fields() != len(DEC_FIELDS):
            raise KernelError(f"decoder: the C core has {_bk.decoder_fields()} fields, expected {len(DEC_FIELDS)}")
        self.trunk = trunk
        d = trunk.d
        freqs = np.asarray(real["freqs"], np.float32).reshape(-1)
        f_, td, feat, flag = freqs.size, int(real["time_dim"]), int(real["feat"]), int(bool(real["pivot_flag"]))
        hidden = int(np.shape(real["w_h1"])[0])
        in_dim = POSE_DIM * (2 * f_ + 1) + td + feat + flag
        pred = int(real.get("predict_x0", 0))
        if pred not in (0, 1):
            raise KernelError(f"decoder: predict_x0 must be 0 or 1, found {pred}")
        ints = {"d": d, "feat": feat, "n_freqs": f_, "time_dim": td, "hidden": hidden, "pivot_flag": flag}
        ints["predict_x0"] = pred
        shapes = {
            "freqs": (f_,), "w_in": (d, in_dim), "b_in": (d,), "w_h1": (hidden, d), "b_h1": (hidden,),
            "ln_g": (hidden,), "ln_b": (hidden,), "ln_eps": (), "w_h2": (POSE_DIM, hidden), "b_h2": (POSE_DIM,),
        }  # fmt: skip
        table, floats, at = [len(DEC_FIELDS)], [], 0
        for name in DEC_FIELDS:
            if name in _DEC_INTS:
                table.append(ints[name])
                continue
            v = np.asarray(real[name], np.float32)
            if v.shape != shapes[name]:
                raise KernelError(f"decoder: {name} must have shape {shapes[name]}, found {v.shape}")
            v = np.ascontiguousarray(v.T if v.ndim == 2 else v).reshape(-1)  # (out, in) -> input-major
            table.append(at)
            floats.append(v)
            at += v.size
        self._table = np.asarray(table, np.int64)
        self._f = np.concatenate(floats).astype(np.float32)
        self.feat, self.time_dim = feat, td

    def binary_macs(self, m: int, n: int, steps: int) -> int:
        """Binary MACs of one decode of m sequences of n tokens over ``steps`` DDIM steps."""
        return int(steps) * self.trunk.binary_macs(m, n)

    def tap_sizes(self, m: int, n: int) -> list[tuple[int, int, int, int]]:
        """The trunk's taps of ONE step (a decode writes ``steps`` of these, step after step)."""
        return self.trunk.tap_sizes(m, n)

    def run(
        self,
        z: np.ndarray,
        x: np.ndarray,
        temb: np.ndarray,
        coef: np.ndarray,
        taps: np.ndarray | None = None,
        *,
        clip: np.ndarray | None = None,
        path: str | None = None,
    ) -> np.ndarray:
        """z (M, N, feat) and x (M, N, 6) C-contiguous float32 (x_T; IN PLACE -> the final x0), temb (S, time_dim)
        the time embeddings of the S timesteps, coef (S, 4) [sqrt(1 - a_t), sqrt(a_t), sqrt(a_next), sqrt(1 -
        a_next)] per step (the last row's next values unused). ``taps``: None or S * sum(tap_sizes) float32.
        ``clip``: None or (6,) float32 bounds >= 0 that every step's x0 estimate is clamped to (``x0_clip``)."""
        for name, a, nd in (("z", z, 3), ("x", x, 3), ("temb", temb, 2), ("coef", coef, 2)):
            if type(a) is not np.ndarray or a.dtype != np.float32 or not a.flags.c_contiguous or a.ndim != nd:
                raise KernelError(f"decoder: expected a C-contiguous {nd}-D float32 {name}, found {np.shape(a)}")
        m, n = x.shape[:2]
        s = temb.shape[0]
        if x.shape[2] != POSE_DIM or z.shape != (m, n, self.feat):
            raise KernelError(f"decoder: expected x ({m}, {n}, 6) and z ({m}, {n}, {self.feat}), found {z.shape}")
        if temb.shape != (s, self.time_dim) or coef.shape != (s, 4):
            raise KernelError(f"decoder: expected temb ({s}, {self.time_dim}) and coef ({s}, 4), found {coef.shape}")
        if clip is not None and (type(clip) is not np.ndarray or clip.dtype != np.float32 or clip.shape != (POSE_DIM,)):
            raise KernelError(f"decoder: clip must be None or a ({POSE_DIM},) float32 array, found {np.shape(clip)}")
        t = self.trunk
        pid = t.path_id if path is None else _pid(path)
        cl = None if clip is None else np.ascontiguousarray(clip)
        _run(_bk.ddim_decode, x, z, m, n, s, temb, coef, cl, t._table, t._f, t._w, self._table, self._f, taps, pid)
        return x


#: Fields of one BHViT MSGDC block (``BK_GC_*``, before its fc1 / fc2 linears and conv slots)
GC_FIELDS: tuple[str, ...] = (
    "d", "ffn", "H", "W", "groups", "n_dil", "n1_s", "n1_t", "thr", "mn_s", "mn_t", "n2_s", "n2_t", "ls_mlp_s",
    "ls_mlp_m", "shift_taps", "shift_w", "shift_b",
)  # fmt: skip
_GC_INTS = frozenset({"d", "ffn", "H", "W", "groups", "n_dil", "shift_taps"})
CV_FIELDS: tuple[str, ...] = ("dil", "w", "scale", "bias", "gamma", "slope", "zeta")
GC_MAX_DIL = 4


class MSGDCPlan:
    """BHViT MSGDC blocks (stages 1-2) run by ONE C call (``bk_msgdc_f32``; math in ``csrc/bitkernels.h``).

    ``blocks``: one dict per block with :data:`GC_FIELDS` (integers; float32 (d,) vectors; ``shift_w`` (d, taps)
    and ``shift_b`` None when ``shift_taps`` is 0; LayerScales None when absent), ``fc1`` / ``fc2`` dicts as in
    :class:`TransformerPlan`, and ``convs``: a list of ``n_dil`` dicts with ``dil``, ``w`` (a :class:`PackedConv`,
    3 x 3, ``groups``) and the (d,) vectors ``scale``, ``bias`` (or None), ``gamma``, ``slope``, ``zeta``.
    """

    def __init__(self, blocks: list[dict[str, Any]], *, path: str | None = None):
        fields, fc1_at, cv_fields = _bk.transformer_fields()[4:]
        expected = len(GC_FIELDS) + 2 * len(TL_LIN_FIELDS) + GC_MAX_DIL * len(CV_FIELDS)
        if (fields, fc1_at, cv_fields) != (expected, len(GC_FIELDS), len(CV_FIELDS)):
            raise KernelError(f"msgdc: the C core's table layout {(fields, fc1_at, cv_fields)} is not this one's")
        floats: list[np.ndarray] = []
        words_: list[np.ndarray] = []
        table = [len(blocks), fields]
        n_f = n_w = 0

        def put(v: Any, n: int, name: str, optional: bool = False) -> int:
            nonlocal n_f
            if v is None:
                if not optional:
                    raise KernelError(f"msgdc: {name} is required, found None")
                return -1
            arr = _vec(np.asarray(v, dtype=np.float32).reshape(-1), n, name)
            assert arr is not None
            floats.append(arr)
            n_f += n
            return n_f - n

        def put_words(a: np.ndarray) -> int:
            nonlocal n_w
            words_.append(np.ascontiguousarray(a, dtype=np.uint64).reshape(-1))
            n_w += words_[-1].size
            return n_w - words_[-1].size

        self._geom: list[tuple[int, int, int, int, int]] = []  # (H, W, d, F, conv MACs per token)
        for blk in blocks:
            d, ffn, taps = int(blk["d"]), int(blk["ffn"]), int(blk["shift_taps"])
            if len(blk["convs"]) != int(blk["n_dil"]) or not 1 <= int(blk["n_dil"]) <= GC_MAX_DIL:
                raise KernelError(f"msgdc: expected 1..{GC_MAX_DIL} convs, found {len(blk['convs'])}")
            for f in GC_FIELDS:
                if f in _GC_INTS:
                    table.append(int(blk[f]))
                elif f in ("shift_w", "shift_b"):
                    table.append(put(blk[f], d * taps if f == "shift_w" else d, f) if taps else -1)
                else:
                    table.append(put(blk[f], d, f, optional=f.startswith("ls_")))
            for name, (k, n) in (("fc1", (d, ffn)), ("fc2", (ffn, d))):
                lin = blk[name]
                w: PackedMatrix = lin["w"]
                if (w.k, w.n) != (k, n):
                    raise KernelError(f"msgdc: linear {name} must be {k} -> {n}, found {w.k} -> {w.n}")
                table.append(put_words(w.panels))
                table += [put(lin[f], k if f == "offset" else n, f, f in TL_OPTIONAL) for f in TL_LIN_FIELDS[1:]]
            groups = int(blk["groups"])
            for i in range(GC_MAX_DIL):
                if i >= len(blk["convs"]):
                    table += [0] + [-1] * (len(CV_FIELDS) - 1)
                    continue
                cv = blk["convs"][i]
                pc: PackedConv = cv["w"]
                if (pc.cout, pc.cin_g, pc.kh, pc.kw, pc.groups) != (d, d // groups, 3, 3, groups):
                    raise KernelError(f"msgdc: conv {i} must be {d} x {d // groups} x 3 x 3 in {groups} groups")
                table += [int(cv["dil"]), put_words(pc.words)]
                table += [put(cv[f], d, f, optional=f == "bias") for f in CV_FIELDS[2:]]
            self._geom.append((int(blk["H"]), int(blk["W"]), d, ffn, len(blk["convs"]) * 9 * d * (d // groups)))
        self._table = np.asarray(table, dtype=np.int64)
        self._f = np.concatenate(floats) if floats else np.zeros(1, np.float32)
        self._w = np.concatenate(words_) if words_ else np.zeros(1, np.uint64)
        resolve_path(path)
        self.path_id = _pid(path)

    def binary_macs(self, b: int, seq: int = 0) -> int:
        """Binary MACs of one run on b images: the convs (9 d / groups per output) and the MLP."""
        return sum(b * h * w * (conv + 2 * d * f) for h, w, d, f, conv in self._geom)

    def tap_sizes(self, b: int, seq: int = 0) -> list[tuple[int, int, int]]:
        """Per block the float counts of its taps: (conv input n, MLP input n2, MLP hidden h)."""
        return [(b * h * w * d, b * h * w * d, b * h * w * f) for h, w, d, f, _ in self._geom]

    def run(self, x: np.ndarray, taps: np.ndarray | None = None, *, path: str | None = None) -> np.ndarray:
        """x (B, H W, d) C-contiguous float32, IN PLACE -> x; ``taps`` None or ``sum(tap_sizes)`` float32 values."""
        h, w, d = self._geom[0][:3] if self._geom else (0, 0, 0)
        if type(x) is not np.ndarray or x.dtype != np.float32 or not x.flags.c_contiguous or x.ndim != 3:
            raise KernelError(f"msgdc: expected a C-contiguous (B, H W, d) float32 x, found {x.dtype} {x.shape}")
        if x.shape[1:] != (h * w, d):
            raise KernelError(f"msgdc: expected (B, {h * w}, {d}), found {x.shape}")
        pid = self.path_id if path is None else _pid(path)
        _run(_bk.msgdc, x, x.shape[0], self._table, self._f, self._w, taps, pid)
        return x


# --------------------------------------------------------------------------------------------------------------- conv
@dataclass(frozen=True)
class PackedConv:
    """Packed weights of a binary conv2d: per group panels over the im2col bit order (tap-major, channel-minor)."""

    words: np.ndarray
    cout: int
    cin_g: int
    kh: int
    kw: int
    groups: int


def pack_conv_weights(w: np.ndarray, groups: int = 1) -> PackedConv:
    """Packs the signs of conv weights (Cout, Cin / groups, kh, kw) float; bit = w < 0."""
    w = np.ascontiguousarray(w, dtype=np.float32)
    if w.ndim != 4 or w.shape[0] % int(groups):
        raise KernelError(f"conv weights: expected (Cout, Cin/groups, kh, kw) with Cout % groups == 0, found {w.shape}")
    cout, cin_g, kh, kw = w.shape
    cout_g, kwg = cout // groups, words(kh * kw * cin_g)
    buf = np.empty((groups * ((cout_g + 7) // 8) * kwg * 8,), dtype=np.uint64)
    _bk.pack_conv_weights(w, cout, cin_g, kh, kw, int(groups), buf)
    return PackedConv(words=buf, cout=cout, cin_g=cin_g, kh=kh, kw=kw, groups=int(groups))


def _pair(v: int | tuple[int, int], name: str) -> tuple[int, int]:
    t = (int(v), int(v)) if isinstance(v, (int, np.integer)) else (int(v[0]), int(v[1]))
    if t[0] < 0 or t[1] < 0:
        raise KernelError(f"{name}: expected non-negative values, found {v}")
    return t


def conv_out_dim(size: int, k: int, stride: int, pad: int, dil: int) -> int:
    """Output length of a convolution axis (0 when the kernel does not fit)."""
    span = dil * (k - 1) + 1
    return 0 if size + 2 * pad < span else (size + 2 * pad - span) // stride + 1


def binary_conv2d(
    x: np.ndarray,
    w: PackedConv,
    *,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
    layout: str = "nhwc",
    offset: np.ndarray | None = None,
    out: str = "float32",
    scale: np.ndarray | None = None,
    bias: np.ndarray | None = None,
    thr: np.ndarray | None = None,
    flip: np.ndarray | None = None,
    threads: int = 1,
    path: str | None = None,
) -> np.ndarray:
    """Binary grouped / dilated conv2d with zero padding (padded taps contribute 0, as torch's conv on sign(x)).

    x: (N, H, W, C) (``layout="nhwc"``, fastest) or (N, C, H, W) (``"nchw"``) float; bit = (x - offset_c) < 0.
    Returns channels-last (N, OH, OW, Cout): int32, float32 ``fl(fl(acc * scale) + bias)``, or packed bits
    (N, OH, OW, words(Cout)) uint64 (``out="bits"``; Cout / groups % 8 == 0 when groups > 1).
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != 4 or layout not in ("nhwc", "nchw"):
        raise KernelError(f"x: expected a 4-D array with layout 'nhwc' or 'nchw', found {x.shape} / {layout!r}")
    if layout == "nhwc":
        n, h, wd, c = x.shape
        sn, sh, sw, sc = h * wd * c, wd * c, c, 1
    else:
        n, c, h, wd = x.shape
        sn, sc, sh, sw = c * h * wd, h * wd, wd, 1
    if c != w.cin_g * w.groups:
        raise KernelError(f"x: expected {w.cin_g * w.groups} channels for these weights, found {c}")
    (sth, stw), (ph, pw), (dh, dw) = _pair(stride, "stride"), _pair(padding, "padding"), _pair(dilation, "dilation")
    oh, ow = conv_out_dim(h, w.kh, sth, ph, dh), conv_out_dim(wd, w.kw, stw, pw, dw)
    if oh <= 0 or ow <= 0 or min(sth, stw, dh, dw) < 1:
        raise KernelError(f"conv: kernel {w.kh}x{w.kw} (stride {stride}, dilation {dilation}) does not fit {h}x{wd}")
    if out not in _OUT_KINDS:
        raise KernelError(f"out: expected one of {tuple(_OUT_KINDS)}, found {out!r}")
    if out == "bits":
        if thr is None:
            raise KernelError("out='bits': expected thresholds thr (Cout,) int32, found None")
        if w.groups > 1 and (w.cout // w.groups) % 8:
            raise KernelError(f"out='bits' with groups: expected Cout / groups % 8 == 0, found {w.cout // w.groups}")
        res = np.zeros((n, oh, ow, words(w.cout)), dtype=np.uint64)
    else:
        res = np.empty((n, oh, ow, w.cout), dtype=np.int32 if out == "int32" else np.float32)
    _run(
        _bk.conv2d,
        x, n, c, h, wd, sn, sc, sh, sw, _vec(offset, c, "offset"), w.groups, w.kh, w.kw, sth, stw, ph, pw, dh, dw,
        w.words, w.cout, _OUT_KINDS[out], _vec(scale, w.cout, "scale"), _vec(bias, w.cout, "bias"),
        _vec(thr, w.cout, "thr", np.int32), _vec(flip, w.cout, "flip", np.uint8), res, _pid(path), _threads(threads),
    )  # fmt: skip
    return res


# --------------------------------------------------------------------------------------------------------------- peak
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
