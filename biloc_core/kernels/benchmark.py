"""Kernel benchmark: the binary layers of a model preset timed as packed kernels vs torch fp32 / bf16 (one thread).

Shapes come from the real model: forward hooks on every module with ``binary = True`` record what one frame's
encoding and one denoiser step (K = 1 hypothesis) run; decoder rows are repeated ``ddim_steps`` times (the node's basis:
one encoding per scan + one DDIM decode). Times are per-thread CPU time (``time.thread_time_ns``), the best of
``repeats`` rounds, so other processes on a shared machine inflate them less than wall time would.
The library never prints: :func:`run_kernel_benchmark` returns a JSON-able dict that ``biloc bench kernels`` renders.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from biloc_core import kernels as K

#: the issue's figure for a plain XOR + VPOPCNTQ + ADD stream on one AVX-512 core (not this machine)
ISSUE_PEAK_BIT_MACS_PER_S = 670e9


@dataclass(frozen=True)
class LayerShape:
    """One binary layer as the model runs it.

    kind: "linear" (M, K, N), "conv" (N, C, H, W, Cout, groups, kh, kw, stride, padding, dilation), "qk" (B, M, N, d)
    or "attn_v" (B, M, N, d, planes). ``calls``: how many times the node's basis runs it. ``bit_macs``: binary
    multiply-accumulates of one call (planes counted, as the cost table does).
    """

    part: str
    name: str
    kind: str
    dims: tuple[tuple[str, Any], ...]
    calls: int = 1

    def get(self, key: str) -> Any:
        return dict(self.dims)[key]

    @property
    def bit_macs(self) -> int:
        d = dict(self.dims)
        if self.kind == "linear":
            return d["M"] * d["K"] * d["N"]
        if self.kind == "conv":
            oh = K.conv_out_dim(d["H"], d["kh"], d["stride"][0], d["padding"][0], d["dilation"][0])
            ow = K.conv_out_dim(d["W"], d["kw"], d["stride"][1], d["padding"][1], d["dilation"][1])
            return d["N"] * oh * ow * d["Cout"] * (d["C"] // d["groups"]) * d["kh"] * d["kw"]
        if self.kind == "qk":
            return d["B"] * d["M"] * d["N"] * d["d"]
        return d["B"] * d["M"] * d["N"] * d["d"] * d["planes"]


@dataclass
class LayerTiming:
    shape: LayerShape
    kernel_us: float
    fp32_us: float
    bf16_us: float
    extra: dict[str, Any] = field(default_factory=dict)


def collect_shapes(preset: str, ddim_steps: int | None = None, model: Any = None) -> list[LayerShape]:
    """Binary layer shapes of one frame encoding + ``ddim_steps`` denoiser calls at K = 1 of ``preset``.

    Builds the model (random weights; shapes do not depend on values) unless ``model`` (a Localizer of that preset)
    is given, runs it in eval mode under hooks on every ``binary = True`` module, and merges identical shapes
    (``calls`` counts them; ``name`` is the first module of that shape, with the number of others).
    """
    import torch

    from biloc_core.models.registry import build_model, get_config

    cfg = get_config(preset)
    model = (build_model(cfg) if model is None else model).eval()
    steps = int(cfg.diffusion.ddim_steps if ddim_steps is None else ddim_steps)
    names = {mod: name for name, mod in model.named_modules()}
    records: list[tuple[str, LayerShape]] = []
    part = ["encoder"]

    def hook(mod: torch.nn.Module, inputs: tuple[Any, ...], _out: Any) -> None:
        name = names[mod]
        x = inputs[0]
        if isinstance(mod, torch.nn.Conv2d):
            dims = dict(
                N=x.shape[0], C=x.shape[1], H=x.shape[2], W=x.shape[3], Cout=mod.out_channels, groups=mod.groups,
                kh=mod.kernel_size[0], kw=mod.kernel_size[1], stride=tuple(mod.stride), padding=tuple(mod.padding),
                dilation=tuple(mod.dilation),
            )  # fmt: skip
            kind = "conv"
        elif isinstance(mod, torch.nn.Linear):
            dims = dict(M=int(math.prod(x.shape[:-1])), K=mod.in_features, N=mod.out_features)
            kind = "linear"
        else:  # a BinaryMatmul: a (..., M, K) @ b (..., K, N)
            a, b = inputs[0], inputs[1]
            batch = int(math.prod(torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])))
            planes = int(getattr(mod, "planes", 1))
            if name.endswith("qk_matmul"):
                kind, dims = "qk", dict(B=batch, M=a.shape[-2], N=b.shape[-1], d=a.shape[-1])
            else:
                kind, dims = "attn_v", dict(B=batch, M=a.shape[-2], N=a.shape[-1], d=b.shape[-1], planes=planes)
        records.append((part[0], LayerShape(part[0], _short(name), kind, tuple(dims.items()))))

    handles = [m.register_forward_hook(hook) for m in model.modules() if getattr(m, "binary", False)]
    try:
        with torch.no_grad():
            c, (h, w) = cfg.in_channels, cfg.image_hw
            feat = model.encode(torch.zeros(1, c, h, w))
            part[0] = "decoder"
            model.decode_window(feat.reshape(1, 1, -1).repeat(1, 3, 1), steps=1, k=1)
    finally:
        for hd in handles:
            hd.remove()
    merged: dict[tuple[str, str, tuple], tuple[LayerShape, set[str]]] = {}
    for p, s in records:
        key = (p, s.kind, s.dims)
        calls = steps if p == "decoder" else 1
        if key in merged:
            old, names_seen = merged[key]
            names_seen.add(s.name)
            merged[key] = (LayerShape(p, old.name, s.kind, s.dims, old.calls + calls), names_seen)
        else:
            merged[key] = (LayerShape(p, s.name, s.kind, s.dims, calls), {s.name})
    out = []
    for shape, names_seen in merged.values():
        more = len(names_seen) - 1
        out.append(
            LayerShape(
                shape.part, shape.name + (f" (+{more} alike)" if more else ""), shape.kind, shape.dims, shape.calls
            )
        )
    return out


def _short(name: str) -> str:
    """A module path without the top-level container: 'backbone.stages.0.1.mlp.fc1' -> 'stages.0.1.mlp.fc1'."""
    return name.removeprefix("backbone.")


def _best_us(fn: Callable[[], Any], repeats: int, min_s: float) -> float:
    """Best per-call thread CPU time (us) over ``repeats`` rounds, each long enough to last ``min_s``."""
    fn()
    t0 = time.thread_time_ns()
    fn()
    one = max(time.thread_time_ns() - t0, 1)
    n = max(1, int(min_s * 1e9 / one))
    best = math.inf
    for _ in range(repeats):
        t0 = time.thread_time_ns()
        for _ in range(n):
            fn()
        best = min(best, (time.thread_time_ns() - t0) / n)
    return best / 1e3


def _torch_and_kernel(s: LayerShape, rng: np.random.Generator) -> tuple[Callable, Callable, Callable]:
    """(kernel call, torch fp32 call, torch bf16 call) for one layer shape, operands prepared outside the calls."""
    import torch
    import torch.nn.functional as F

    d = dict(s.dims)
    f32 = np.float32
    if s.kind == "linear":
        m, k, n = d["M"], d["K"], d["N"]
        x, w = rng.standard_normal((m, k)).astype(f32), rng.standard_normal((n, k)).astype(f32)
        scale, bias = rng.random(n).astype(f32), rng.standard_normal(n).astype(f32)
        plan = K.LinearPlan(K.pack_weights(w), scale=scale, bias=bias)
        xt, wt = torch.from_numpy(x), torch.from_numpy(w)
        xb, wb = xt.bfloat16(), wt.bfloat16()
        return (
            lambda: plan(x),
            lambda: F.linear(xt, wt),
            lambda: F.linear(xb, wb),
        )
    if s.kind == "conv":
        g, cout = d["groups"], d["Cout"]
        x = rng.standard_normal((d["N"], d["C"], d["H"], d["W"])).astype(f32)
        w = rng.standard_normal((cout, d["C"] // g, d["kh"], d["kw"])).astype(f32)
        pc = K.pack_conv_weights(w, g)
        x_nhwc = np.ascontiguousarray(x.transpose(0, 2, 3, 1))
        scale, bias = rng.random(cout).astype(f32), rng.standard_normal(cout).astype(f32)
        kw = dict(stride=d["stride"], padding=d["padding"], dilation=d["dilation"], groups=g)
        xt, wt = torch.from_numpy(x), torch.from_numpy(w)
        xb, wb = xt.bfloat16(), wt.bfloat16()
        ck = dict(stride=d["stride"], padding=d["padding"], dilation=d["dilation"])
        return (
            lambda: K.binary_conv2d(x_nhwc, pc, scale=scale, bias=bias, **ck),
            lambda: F.conv2d(xt, wt, **kw),
            lambda: F.conv2d(xb, wb, **kw),
        )
    b, m, n, dd = d["B"], d["M"], d["N"], d["d"]
    if s.kind == "qk":
        q, kk = rng.standard_normal((b, m, dd)).astype(f32), rng.standard_normal((b, n, dd)).astype(f32)
        qt, kt = torch.from_numpy(q), torch.from_numpy(kk).transpose(1, 2)
        qb, kb = qt.bfloat16(), kt.bfloat16()
        return lambda: K.qk(q, kk), lambda: torch.matmul(qt, kt), lambda: torch.matmul(qb, kb)
    planes = d["planes"]
    lev = rng.integers(0, planes + 1, size=(b, m, n)).astype(f32)
    v = rng.standard_normal((b, n, dd)).astype(f32)
    lt, vt = torch.from_numpy(lev), torch.from_numpy(v)
    lb, vb = lt.bfloat16(), vt.bfloat16()
    return lambda: K.attn_v(lev, v, planes), lambda: torch.matmul(lt, vt), lambda: torch.matmul(lb, vb)


def measure_peak(min_s: float = 0.05, repeats: int = 5) -> dict[str, float]:
    """Bit-MACs/s of every plain XOR + popcount + ADD stream variant this CPU runs, on one core (L1-resident data).

    One bit-MAC per bit of a XOR b: the rate a GEMM inner loop could reach with no packing, tiling or output work.
    Variants: see :data:`biloc_core.kernels.STREAM_VARIANTS` (``avx2+popcnt`` feeds the vector unit and the integer
    POPCNT pipes at once, as the AVX2 path's micro-kernel does).
    """
    rng = np.random.default_rng(0)
    n = 512  # 2 x 4 KiB: L1-resident
    a = rng.integers(0, 2**63, size=n, dtype=np.uint64)
    b = rng.integers(0, 2**63, size=n, dtype=np.uint64)
    out: dict[str, float] = {}
    reps = 2000
    for variant in K.STREAM_VARIANTS:
        if K.stream_variant(variant, a, b, 1) is None:
            continue
        us = _best_us(lambda v=variant: K.stream_variant(v, a, b, reps), repeats, min_s)
        out[variant] = n * 64 * reps / (us * 1e-6)
    return out


def run_kernel_benchmark(
    preset: str = "biloc", ddim_steps: int | None = None, repeats: int = 5, min_s: float = 0.02, seed: int = 0
) -> dict[str, Any]:
    """Times every binary layer shape of ``preset`` (see :func:`collect_shapes`) on one thread, side by side.

    Returns a JSON-able dict: ``speedup_vs_fp32`` / ``speedup_vs_bf16`` (total torch time over total kernel time, each
    layer weighted by its calls), ``fraction_of_peak`` (achieved bit-MACs/s over the measured stream peak of this
    machine), the peaks, and per-layer rows.
    """
    import torch

    from biloc_core.models.registry import get_config

    steps = int(get_config(preset).diffusion.ddim_steps if ddim_steps is None else ddim_steps)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        shapes = collect_shapes(preset, steps)
        rng = np.random.default_rng(seed)
        rows: list[LayerTiming] = []
        for s in shapes:
            kern, t32, t16 = _torch_and_kernel(s, rng)
            rows.append(
                LayerTiming(
                    s, _best_us(kern, repeats, min_s), _best_us(t32, repeats, min_s), _best_us(t16, repeats, min_s)
                )
            )
        peaks = measure_peak()
    finally:
        torch.set_num_threads(threads_before)
    tot_k = sum(r.kernel_us * r.shape.calls for r in rows)
    tot_32 = sum(r.fp32_us * r.shape.calls for r in rows)
    tot_16 = sum(r.bf16_us * r.shape.calls for r in rows)
    bit_macs = sum(r.shape.bit_macs * r.shape.calls for r in rows)
    achieved = bit_macs / (tot_k * 1e-6)
    peak_path = max(peaks, key=lambda p: peaks[p])  # the best stream variant: the bar the kernels are held to
    per_part = {}
    for part in ("encoder", "decoder"):
        sel = [r for r in rows if r.shape.part == part]
        k_us = sum(r.kernel_us * r.shape.calls for r in sel)
        per_part[part] = {
            "kernel_ms": k_us / 1e3,
            "fp32_ms": sum(r.fp32_us * r.shape.calls for r in sel) / 1e3,
            "bf16_ms": sum(r.bf16_us * r.shape.calls for r in sel) / 1e3,
            "bit_macs": sum(r.shape.bit_macs * r.shape.calls for r in sel),
        }
    return {
        "preset": preset,
        "basis": f"one frame encoding + {steps} denoiser steps at K = 1 (single thread)",
        "ddim_steps": steps,
        "kernel_path": K.resolve_path(None),
        "available_paths": K.available_paths(),
        "torch_threads": 1,
        "total_kernel_ms": tot_k / 1e3,
        "total_fp32_ms": tot_32 / 1e3,
        "total_bf16_ms": tot_16 / 1e3,
        "speedup_vs_fp32": tot_32 / tot_k,
        "speedup_vs_bf16": tot_16 / tot_k,
        "bit_macs": bit_macs,
        "achieved_bit_macs_per_s": achieved,
        "peak_bit_macs_per_s": peaks[peak_path],
        "peak_variant": peak_path,
        "stream_bit_macs_per_s": peaks,
        "fraction_of_peak": achieved / peaks[peak_path],
        "issue_peak_bit_macs_per_s": ISSUE_PEAK_BIT_MACS_PER_S,
        "fraction_of_issue_peak": achieved / ISSUE_PEAK_BIT_MACS_PER_S,
        "parts": per_part,
        "layers": [
            {
                **{k: v for k, v in asdict(r.shape).items() if k != "dims"},
                "dims": {k: list(v) if isinstance(v, tuple) else v for k, v in r.shape.dims},
                "bit_macs": r.shape.bit_macs,
                "kernel_us": r.kernel_us,
                "fp32_us": r.fp32_us,
                "bf16_us": r.bf16_us,
                "speedup_vs_fp32": r.fp32_us / r.kernel_us,
                "speedup_vs_bf16": r.bf16_us / r.kernel_us,
                "bit_macs_per_s": r.shape.bit_macs / (r.kernel_us * 1e-6),
            }
            for r in rows
        ],
    }
