"""The XNOR/XOR-popcount GEMM with its fused output transforms (int32, float32, packed bits), the binary linear
layer on it, the two attention products (Q K^T, levels x V) and the fused RPReLU epilogue."""

from __future__ import annotations

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.kernels import _bitkernels as _bk
from biloc_core.kernels.dispatch import _OP_AND, _OP_XOR, _OUT_KINDS, _pid, _run, _threads, _vec, resolve_path
from biloc_core.kernels.packing import PackedMatrix, words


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
