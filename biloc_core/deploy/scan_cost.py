"""Per-scan cost of a deploy localizer on one thread, part by part and per kernel dispatch path.

The node's basis is one frame encoding per scan (the two older features of the window are cached) plus one DDIM
decode of the window with K hypotheses; the paper's basis is three encodings plus a K = 1 decode. For every SIMD
path this CPU runs (forced in turn through ``BILOC_KERNEL_PATH``, read by the C core at each call) this measures:

- the XOR + popcount + ADD stream of that path (:data:`PATH_STREAM`), the median of several runs in this process:
  the per-path denominator of the binary layers' rate, so that the AVX2 figure can be read on an AVX-512 core;
- one encoding, decodes at each K, the node and paper bases: wall p50 over ``repeats`` calls after a warm-up (and
  the process CPU p50, which moves less with other load);
- inside the C calls, from the core's profile (:func:`biloc_core.kernels.profile`, mean CPU ms per call): the binary
  layers (linears, attention products, convs: packing + XOR / AND GEMM + scale and bias), the real-valued rest of the
  decoder trunk, and the decode's real parts outside the trunk (pose embedding, input projection, head, DDIM update).

The library never prints: :func:`scan_cost` returns a JSON-able dict (``biloc bench model`` renders it).
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from biloc_core import kernels as K
from biloc_core.errors import KernelError
from biloc_core.window_rule import WINDOW

#: The stream variant that a path's GEMM micro-kernel runs (``bk_stream_variant``): its peak is the path's bar.
PATH_STREAM = {"scalar": "portable", "avx2": "avx2+popcnt", "avx512": "avx512-vpopcntq", "neon": "neon-cnt"}


def cpu_model() -> str:
    """This CPU as timings should name it: the model name with its family / model numbers (Linux /proc/cpuinfo),
    else :func:`platform.processor`."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    info: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        info.setdefault(key.strip(), value.strip())
    name = info.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in info and "model" in info:
        name += f" (family {info['cpu family']} model {info['model']})"
    return name


def latency(fn: Callable[[], Any], repeats: int) -> dict[str, float]:
    """Wall p50 / p99 / mean and process-CPU p50 (ms) of ``repeats`` calls after one warm-up call (the CPU time moves
    less with the other processes' load on a shared machine)."""
    fn()
    ms, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    a = np.asarray(ms)
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "cpu_p50_ms": float(np.percentile(np.asarray(cpu), 50)),
    }


def _profiled(fn: Callable[[], Any], repeats: int) -> dict[str, float]:
    """Mean CPU ms per call of every C profile slot over ``repeats`` calls (after the warm-up of :func:`latency`).

    The core's profile clock is wall time (two cheap reads per part); on a shared core a part's wall time includes the
    time this process waited for the core, so each call's slots are scaled by that call's process-CPU / wall ratio
    (its waiting spread over its parts in proportion to their wall time)."""
    acc = dict.fromkeys(K.PROFILE_SLOTS, 0.0)
    for _ in range(repeats):
        with K.profile() as prof:
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        share = min(cpu / wall, 1.0) if wall > 0 else 1.0
        for slot, sec in prof.items():
            acc[slot] += sec * share
    return {slot: 1e3 * sec / repeats for slot, sec in acc.items()}


def stream_peak(path: str, runs: int = 7, min_s: float = 0.02) -> dict[str, Any]:
    """Bit-MACs/s of ``path``'s XOR + popcount + ADD stream on one core (L1-resident operands, 2 x 4 KiB): the
    median, min and max of ``runs`` timed runs of >= ``min_s`` each (process CPU time), in this process."""
    variant = PATH_STREAM[path]
    rng = np.random.default_rng(0)
    n = 512
    a = rng.integers(0, 2**63, size=n, dtype=np.uint64)
    b = rng.integers(0, 2**63, size=n, dtype=np.uint64)
    if K.stream_variant(variant, a, b, 1) is None:
        raise KernelError(f"stream {variant!r} of path {path!r} cannot run on this CPU")
    t0 = time.process_time()
    K.stream_variant(variant, a, b, 200)
    per_rep = max((time.process_time() - t0) / 200, 1e-9)
    reps = max(200, int(min_s / per_rep))
    rates = []
    for _ in range(runs):
        t0 = time.process_time()
        K.stream_variant(variant, a, b, reps)
        rates.append(n * 64 * reps / max(time.process_time() - t0, 1e-9))
    return {
        "variant": variant,
        "median_bit_macs_per_s": float(np.median(rates)),
        "min_bit_macs_per_s": float(min(rates)),
        "max_bit_macs_per_s": float(max(rates)),
        "runs": runs,
    }


@contextmanager
def forced_path(path: str) -> Iterator[None]:
    """Every kernel call inside runs on ``path`` (``BILOC_KERNEL_PATH``, restored on exit)."""
    K.resolve_path(path)  # refuse a path this CPU cannot run before changing anything
    old = os.environ.get(K.ENV_PATH)
    os.environ[K.ENV_PATH] = path
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(K.ENV_PATH, None)
        else:
            os.environ[K.ENV_PATH] = old


def _decode_parts(prof: dict[str, float], binary_macs: int, peak: float) -> dict[str, float]:
    """The decode call's profile as parts (ms per call) and the binary layers' rate against the path's stream."""
    binary = prof["binary_linear"] + prof["binary_attention"]
    rate = binary_macs / (binary * 1e-3) if binary > 0 else math.nan
    return {
        "c_call_ms": prof["decode"],
        "binary_ms": binary,
        "binary_linear_ms": prof["binary_linear"],
        "binary_attention_ms": prof["binary_attention"],
        "trunk_real_ms": prof["trunk"] - binary,
        "outside_trunk_real_ms": prof["decode"] - prof["trunk"],
        "real_ms": prof["decode"] - binary,
        "binary_bit_macs": binary_macs,
        "binary_bit_macs_per_s": rate,
        "binary_fraction_of_stream": rate / peak,
    }


def scan_cost(
    model: Any,
    *,
    steps: int = 10,
    ks: tuple[int, ...] = (1, 4, 8),
    node_k: int = 8,
    repeats: int = 10,
    paths: list[str] | None = None,
    peak_runs: int = 7,
    image_shape: tuple[int, int, int] = (5, 32, 512),
) -> dict[str, Any]:
    """Parts of the per-scan cost of a fused deploy localizer (:func:`biloc_core.deploy.to_deploy`) on one thread.

    ``paths``: the dispatch paths to force in turn (default: every path this CPU runs but the portable scalar one);
    ``image_shape``: (C, H, W) of one range image (the paper-scale presets': 5 x 32 x 512).
    Returns per path: ``stream`` (:func:`stream_peak`), ``encode`` (one frame: latency and the C profile of its
    stage calls), ``decode`` per K (latency of ``decode_window`` on a 3-frame window and ``_decode_parts`` of its one C
    call), ``node_basis`` (one encoding + the K = ``node_k`` decode) and ``paper_basis`` (three encodings + K = 1).
    """
    dec = getattr(model, "kernel_decode", None)
    if dec is None:
        raise KernelError("scan cost: the model has no whole-decode C call (to_deploy(fuse=True, decode=True))")
    paths = [p for p in K.available_paths() if p != "scalar"] if paths is None else paths
    img1, img3 = torch.zeros(1, *image_shape), torch.zeros(WINDOW, *image_shape)
    gen = torch.Generator().manual_seed(0)
    cached = torch.zeros(1, WINDOW, model.feature_dim)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    out: dict[str, Any] = {
        "cpu": cpu_model(),
        "steps": steps,
        "window": WINDOW,
        "node_k": node_k,
        "repeats": repeats,
        "paths": {},
    }
    try:
        with torch.inference_mode():

            def encode() -> None:
                model.encode(img1)

            def node() -> None:
                f = model.encode(img1)
                window = torch.cat([cached[:, : WINDOW - 1], f.reshape(1, 1, -1)], dim=1)
                model.decode_window(window, steps=steps, k=node_k, generator=gen)

            def paper() -> None:
                feats = model.encode(img3).reshape(1, WINDOW, -1)
                model.decode_window(feats, steps=steps, k=1, generator=gen)

            for path in paths:
                with forced_path(path):
                    peak = stream_peak(path, runs=peak_runs)
                    row: dict[str, Any] = {"stream": peak}
                    row["encode"] = {**latency(encode, repeats), "profile_ms": _profiled(encode, repeats)}
                    row["decode"] = {}
                    for k in ks:

                        def decode(k: int = k) -> None:
                            model.decode_window(cached, steps=steps, k=k, generator=gen)

                        lat = latency(decode, repeats)
                        parts = _decode_parts(
                            _profiled(decode, repeats),
                            dec.plan.binary_macs(k, WINDOW, steps),
                            peak["median_bit_macs_per_s"],
                        )
                        row["decode"][str(k)] = {**lat, **parts}
                    row["node_basis"] = latency(node, repeats)
                    row["paper_basis"] = latency(paper, repeats)
                    out["paths"][path] = row
    finally:
        torch.set_num_threads(before)
    return out


def scan_cost_lines(res: dict[str, Any]) -> list[str]:
    """Text rows of :func:`scan_cost`'s result (``biloc bench model``'s table)."""
    lines = [
        f"per-scan parts on {res['cpu']} ({res['steps']} DDIM steps, window {res['window']}, "
        f"{res['repeats']} calls each; node basis K = {res['node_k']}; p50 wall ms, C parts = mean CPU ms per call "
        "from the core's profile)"
    ]
    for path, row in res["paths"].items():
        s = row["stream"]
        enc = row["encode"]
        ep = enc["profile_ms"]
        lines.append(
            f"[{path}] stream {s['variant']}: median {s['median_bit_macs_per_s'] / 1e9:.0f} G bit-MACs/s "
            f"({s['min_bit_macs_per_s'] / 1e9:.0f}-{s['max_bit_macs_per_s'] / 1e9:.0f}, {s['runs']} runs)"
        )
        lines.append(
            f"[{path}] encode 1 frame p50 {enc['p50_ms']:.2f} (cpu {enc['cpu_p50_ms']:.2f}): C stages "
            f"{ep['blocks']:.2f} of which binary linear {ep['binary_linear']:.2f}, attention "
            f"{ep['binary_attention']:.2f}, conv {ep['binary_conv']:.2f}"
        )
        for k, d in row["decode"].items():
            lines.append(
                f"[{path}] decode K={k:<2} p50 {d['p50_ms']:6.2f} (cpu {d['cpu_p50_ms']:6.2f}): C call "
                f"{d['c_call_ms']:6.2f} = binary {d['binary_ms']:6.2f} (linear {d['binary_linear_ms']:.2f}, "
                f"attention {d['binary_attention_ms']:.2f}) + trunk real {d['trunk_real_ms']:5.2f} + outside trunk "
                f"{d['outside_trunk_real_ms']:5.2f}; binary {d['binary_bit_macs_per_s'] / 1e9:.0f} G bit-MACs/s = "
                f"{d['binary_fraction_of_stream']:.2f} of the stream"
            )
        nb, pb = row["node_basis"], row["paper_basis"]
        lines.append(
            f"[{path}] node basis p50 {nb['p50_ms']:.2f} (cpu {nb['cpu_p50_ms']:.2f}); paper basis p50 "
            f"{pb['p50_ms']:.2f} (cpu {pb['cpu_p50_ms']:.2f})"
        )
    return lines
