"""Model latency (like BiLoc's Table 5) on one thread: real-valued fp32, student fake-quant, student deploy runtime.

Bases: "paper" = one window (three frame encodings + ``steps`` DDIM steps, K = 1); "node" = one encoding per scan
(the two older features are cached) + ``steps`` DDIM steps with K hypotheses in one batch. Latency is wall time per
call (``time.perf_counter``), reported as p50 / p99 over ``repeats`` calls after one warm-up call, plus the p50 of
the process CPU time per call (``cpu_p50_ms``: on a shared machine it moves less with the other processes' load).
Every variant runs under ``torch.inference_mode()``, as inference does. Weights are random:
the latency of these networks does not depend on their values.
The library never prints: :func:`run_model_benchmark` returns a JSON-able dict for ``biloc bench model``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

from biloc_core import kernels as K
from biloc_core.deploy import binary_mac_share, to_deploy
from biloc_core.deploy.scan_cost import cpu_model, latency, scan_cost
from biloc_core.models.localizer import Localizer
from biloc_core.models.registry import build_model, get_config

#: the paper's Table 5 figures (RTX 5090, ms): real-valued DiffLoc and the 1-bit model
PAPER_TABLE5_MS = {"diffloc": 30.72, "binary": 14.83}


def _bases(model: Localizer, steps: int, k: int) -> dict[str, Callable[[], Any]]:
    cfg_img = torch.zeros(3, 5, 32, 512)
    gen = torch.Generator().manual_seed(0)

    def paper() -> None:
        feats = model.encode(cfg_img).reshape(1, 3, -1)
        model.decode_window(feats, steps=steps, k=1, generator=gen)

    cached = torch.zeros(1, 3, model.feature_dim)

    def node() -> None:
        f = model.encode(cfg_img[:1])
        window = torch.cat([cached[:, :2], f.reshape(1, 1, -1)], dim=1)
        model.decode_window(window, steps=steps, k=k, generator=gen)

    return {"paper": paper, "node": node}


def _breakdown(model: Localizer, steps: int, repeats: int) -> dict[str, float]:
    """p50 ms of the paper basis' parts: three frame encodings, the decode (``steps`` DDIM steps, K = 1), one
    denoiser call, and its binary trunk alone when the runtime has one C trunk (``kernel_trunk``)."""
    images = torch.zeros(3, 5, 32, 512)
    gen = torch.Generator().manual_seed(0)
    feats = model.encode(images).reshape(1, 3, -1)
    den = model.denoiser
    x_t, t = torch.zeros(1, 3, 6), torch.tensor([500])
    out = {
        "encode_3_frames_p50_ms": latency(lambda: model.encode(images), repeats)["p50_ms"],
        "decode_p50_ms": latency(lambda: model.decode_window(feats, steps=steps, k=1, generator=gen), repeats)[
            "p50_ms"
        ],
        "denoiser_step_p50_ms": latency(lambda: den(x_t, t, feats), repeats)["p50_ms"],
    }
    trunk = getattr(den, "kernel_trunk", None)
    if trunk is not None:
        h = torch.zeros(1, 3, den.input_proj.out_features)
        out["denoiser_trunk_p50_ms"] = latency(lambda: trunk(h), repeats)["p50_ms"]
    return out


def _part_cpu_ms(model: Localizer, steps: int, repeats: int) -> dict[str, float]:
    """Mean process CPU ms per paper-basis window of each part: the backbone's direct children (stem, C stages,
    merges, ...) over the three encodings, the denoiser's trunk and the rest of its calls, and the rest of the
    decode (the DDIM loop's own ops), from forward hooks. CPU time moves less than wall time with other load."""
    images = torch.zeros(3, 5, 32, 512)
    gen = torch.Generator().manual_seed(0)
    acc: dict[str, float] = {}
    starts: dict[int, float] = {}
    handles = []

    def watch(name: str, mod: torch.nn.Module) -> None:
        def pre(m: torch.nn.Module, _i: Any) -> None:
            starts[id(m)] = time.process_time()

        def post(m: torch.nn.Module, _i: Any, _o: Any) -> None:
            acc[name] = acc.get(name, 0.0) + time.process_time() - starts.pop(id(m))

        handles.extend([mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)])

    for name, child in model.backbone.named_children():
        if isinstance(child, torch.nn.ModuleList):
            for i, sub in enumerate(child):
                if not name == "stages":
                    watch(f"encoder.{name}.{i}", sub)
        else:
            watch(f"encoder.{name}", child)
    watch("encoder", model.backbone)
    watch("denoiser", model.denoiser)
    trunk = getattr(model.denoiser, "kernel_trunk", None)
    if trunk is not None:
        watch("denoiser.kernel_trunk", trunk)
    whole = getattr(model, "kernel_decode", None)
    if whole is not None:
        watch("decoder.kernel_decode", whole)
    try:
        feats = model.encode(images).reshape(1, 3, -1)
        model.decode_window(feats, steps=steps, k=1, generator=gen)  # warm-up
        acc.clear()
        t0 = time.process_time()
        for _ in range(repeats):
            feats = model.encode(images).reshape(1, 3, -1)
            model.decode_window(feats, steps=steps, k=1, generator=gen)
        total = time.process_time() - t0
    finally:
        for h in handles:
            h.remove()
    out = {k: 1e3 * v / repeats for k, v in sorted(acc.items())}
    out["encoder.other"] = out["encoder"] - sum(v for k, v in out.items() if k.startswith("encoder."))
    if trunk is not None and "denoiser" in out:
        out["denoiser.other"] = out["denoiser"] - out.get("denoiser.kernel_trunk", 0.0)
    decoder = out.get("denoiser", 0.0) + out.get("decoder.kernel_decode", 0.0)
    out["decode.other (DDIM loop)"] = 1e3 * total / repeats - out["encoder"] - decoder
    out["window"] = 1e3 * total / repeats
    return out


def run_model_benchmark(
    presets: list[str],
    real_preset: str = "diffloc",
    steps: int = 10,
    k: int = 8,
    repeats: int = 10,
    unfused: bool = False,
    per_op: bool = False,
    per_step: bool = False,
    deploy_only: bool = False,
    parts: bool = True,
) -> dict[str, Any]:
    """p50 / p99 latency of ``real_preset`` in fp32 and of each student preset as fake-quant and deploy runtime.

    ``unfused=True`` adds the variant "deploy-unfused": the deploy runtime without
    :func:`~biloc_core.deploy.fused.fuse_runtime` (kernels for every binary layer, real parts as the training
    modules), timed in the same run for a side-by-side view of what the runtime fusion gains. ``per_op=True`` adds
    "deploy-per-op": the fused runtime with the decoder trunk and the BHViT stages run op by op instead of one C
    call each (``to_deploy(trunk=False)``). ``per_step=True`` adds "deploy-per-step": the decoder trunk as one C
    call per DDIM step and the rest of each step in torch, instead of the whole decode as one C call
    (``to_deploy(decode=False)``, the previous runtime). ``breakdown`` holds, per student, the deploy runtime's
    paper basis split into its three encodings and its decode (p50 of separate timings). ``deploy_only=True`` skips
    the real-valued fp32 and the fake-quant rows. ``parts=True`` adds ``scan_cost``: per student and per SIMD dispatch
    path, :func:`~biloc_core.deploy.scan_cost.scan_cost` (the path's stream peak, one encoding, decodes at K = 1, 4 and
    ``k`` with their binary / real-valued parts, both bases).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    rows: list[dict[str, Any]] = []
    breakdown: dict[str, dict[str, Any]] = {}
    scan: dict[str, dict[str, Any]] = {}
    try:
        with torch.inference_mode():  # as the node runs inference: no autograd bookkeeping, for every variant
            torch.manual_seed(0)
            if not deploy_only:
                real = build_model(get_config(real_preset)).eval()
                for basis, fn in _bases(real, steps, k).items():
                    rows.append({"preset": real_preset, "variant": "fp32", "basis": basis, **latency(fn, repeats)})
                del real
            for name in presets:
                student = build_model(get_config(name)).eval()
                deploy = to_deploy(student)
                in_c, in_torch = binary_mac_share(deploy, _bases(deploy, 1, 1)["paper"])
                variants: list[tuple[str, Localizer]] = [("deploy", deploy)]
                if not deploy_only:
                    variants.insert(0, ("fake-quant", student))
                if unfused:
                    variants.append(("deploy-unfused", to_deploy(student, fuse=False)))
                if per_op:
                    variants.append(("deploy-per-op", to_deploy(student, trunk=False)))
                if per_step:
                    variants.append(("deploy-per-step", to_deploy(student, decode=False)))
                for variant, m in variants:
                    for basis, fn in _bases(m, steps, k).items():
                        row = {"preset": name, "variant": variant, "basis": basis, **latency(fn, repeats)}
                        if variant.startswith("deploy"):
                            row["binary_macs_in_kernels_share"] = in_c / max(in_c + in_torch, 1)
                        rows.append(row)
                breakdown[name] = _breakdown(deploy, steps, repeats)
                breakdown[name]["parts_cpu_ms"] = _part_cpu_ms(deploy, steps, repeats)  # type: ignore[assignment]
                if parts:
                    scan[name] = scan_cost(deploy, steps=steps, ks=tuple(sorted({1, 4, k})), node_k=k, repeats=repeats)
    finally:
        torch.set_num_threads(before)

    def find(preset: str, variant: str, basis: str) -> float | None:
        for r in rows:
            if (r["preset"], r["variant"], r["basis"]) == (preset, variant, basis):
                return r["p50_ms"]
        return None

    speedups = {}
    for name in presets:
        fq, dep = find(name, "fake-quant", "paper"), find(name, "deploy", "paper")
        speedups[name] = {"deploy_vs_fake_quant_paper_basis": (fq / dep) if fq and dep else None}
        for variant in ("unfused", "per-op", "per-step"):
            other = find(name, f"deploy-{variant}", "paper")
            if other is not None:
                speedups[name][f"deploy_vs_{variant.replace('-', '_')}_paper_basis"] = (other / dep) if dep else None
    return {
        "steps": steps,
        "hypotheses_node": k,
        "repeats": repeats,
        "threads": 1,
        "paper_table5_ms": PAPER_TABLE5_MS,
        "rows": rows,
        "speedups": speedups,
        "breakdown": breakdown,
        "scan_cost": scan,
        "cpu": cpu_model(),
        "kernel_path": K.resolve_path(None),
    }
