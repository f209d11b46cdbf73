"""Binary grouped / dilated conv2d on packed weights (im2col bit order: tap-major, channel-minor)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.kernels import _bitkernels as _bk
from biloc_core.kernels.dispatch import _OUT_KINDS, _pid, _run, _threads, _vec
from biloc_core.kernels.packing import words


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
