"""Training throughput (windows/s) per model preset, fp32 vs bf16 autocast, with and without the auxiliary objective.

Usage: ``python -m biloc_core.benchmarks.train [--presets diffloc-t bhvit-t ...] [--batch 8] [--repeats 2]
[--threads 1] [--json OUT]``.

One timed step = what :func:`biloc_core.train.train` does per step (its :class:`~biloc_core.train_step.TrainModule`):
encode the distinct frames of a batch of windows once (3 frames per window; random windows of a large drive share
almost no frames, so U = 3 B), gather the window features, DiffLoc's loss (+ the auxiliary objective against random
384-d teacher tokens with ``--aux``), backward, gradient clipping, AdamW. ``--compare-quantizers`` alternates steps
with the attention quantizers' torch forms and their C loops (``biloc_core/binary/_attnquant.c``) in one process.
Inputs are random 5 x 32 x 512 images (the cost does not depend on the values). The first step (allocation, oneDNN
primitive creation) is not timed.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable

import numpy as np
import torch

from biloc_core.binary import quantizers
from biloc_core.config import deep_merge
from biloc_core.models.registry import ModelConfig, build_model, get_config
from biloc_core.objectives import AuxiliaryObjective
from biloc_core.optim import build_adamw
from biloc_core.train_step import TrainModule, window_noise


def make_step(
    preset: str, batch: int, bf16: bool, aux: bool, seed: int = 0, backbone: dict | None = None
) -> Callable[[], None]:
    """A closure running one training step of ``preset`` on fixed random inputs (see the module docstring)."""
    torch.manual_seed(seed)
    model = build_model(
        ModelConfig.from_dict(deep_merge(get_config(preset).to_dict(), {"backbone": {"kwargs": backbone or {}}}))
    )
    h, w = model_hw(preset)
    objective = AuxiliaryObjective(model.feature_dim, 384) if aux else None
    module = TrainModule(model, objective)
    opt = build_adamw([module], 1e-3, 0.01)
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(3 * batch, 5, h, w, generator=g)
    inverse = torch.arange(3 * batch).reshape(batch, 3)
    poses = torch.randn(batch, 3, 6, generator=g)
    tt, noise = window_noise(seed, 0, np.arange(batch), model.schedule.timesteps)
    kw = {}
    if aux:
        kw = {
            "z_star": torch.randn(3 * batch, 384, generator=g),
            "t_frames": torch.cumsum(torch.rand(3 * batch, 3, generator=g), 0),
            "q_frames": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(3 * batch, 1),
        }

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = module(images, inverse, poses, tt, noise, **kw)
        opt.zero_grad(set_to_none=True)
        out["total"].backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
        opt.step()

    return step


def time_steps(
    preset: str, batch: int, repeats: int, bf16: bool, aux: bool, seed: int = 0, backbone: dict | None = None
) -> float:
    """Median seconds per training step (``backbone``: keyword arguments overriding the preset's backbone)."""
    step = make_step(preset, batch, bf16, aux, seed, backbone)
    times = []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        step()
        if i:
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def compare_quantizer_paths(preset: str, batch: int, repeats: int) -> tuple[float, float]:
    """Median s/step with the attention quantizers' torch forms and with their C loops, alternated in one process."""
    native = quantizers._attnquant
    if native is None:
        raise RuntimeError("biloc_core.binary._attnquant is not built: nothing to compare")
    step = make_step(preset, batch, False, False)
    times: dict[bool, list[float]] = {False: [], True: []}
    try:
        for i in range(repeats + 1):
            for use_c in (False, True):
                quantizers._attnquant = native if use_c else None
                t0 = time.perf_counter()
                step()
                if i:
                    times[use_c].append(time.perf_counter() - t0)
    finally:
        quantizers._attnquant = native
    return float(np.median(times[False])), float(np.median(times[True]))


def model_hw(preset: str) -> tuple[int, int]:
    return tuple(get_config(preset).image_hw)  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["diffloc-t", "reactnet-t", "binaryvit-t", "bhvit-t"])
    p.add_argument("--batch", type=int, default=8, help="windows per step")
    p.add_argument("--repeats", type=int, default=2, help="timed steps per setting")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-bf16", action="store_true", help="skip the bf16 autocast timings")
    p.add_argument("--aux", action="store_true", help="also time the student step with the auxiliary objective")
    p.add_argument(
        "--backbone",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override backbone arguments, e.g. stem=patch (values parsed as YAML)",
    )
    p.add_argument(
        "--compare-quantizers",
        action="store_true",
        help="time the attention quantizers' torch forms against their C loops, alternated step by step",
    )
    p.add_argument("--json", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.compare_quantizers:
        print("| preset | torch quantizers s/step | C quantizers s/step | speed-up |")
        print("|---|---|---|---|")
        for preset in args.presets:
            t_torch, t_c = compare_quantizer_paths(preset, args.batch, args.repeats)
            print(f"| {preset} | {t_torch:.3f} | {t_c:.3f} | {t_torch / t_c:.2f}x |", flush=True)
        return 0
    import yaml

    backbone = {kv.split("=", 1)[0]: yaml.safe_load(kv.split("=", 1)[1]) for kv in args.backbone}
    rows = []
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, threads {args.threads}, "
        f"batch {args.batch} windows (= {3 * args.batch} frames), backbone overrides: {backbone or None}"
    )
    print("| preset | aux | fp32 s/step | fp32 windows/s | bf16 s/step | bf16 windows/s | bf16 speed-up |")
    print("|---|---|---|---|---|---|---|")
    for preset in args.presets:
        for aux in [False, True] if args.aux else [False]:
            fp32 = time_steps(preset, args.batch, args.repeats, False, aux, backbone=backbone)
            bf16 = None if args.no_bf16 else time_steps(preset, args.batch, args.repeats, True, aux, backbone=backbone)
            row = {
                "preset": preset,
                "aux": aux,
                "fp32_s": fp32,
                "fp32_windows_per_s": args.batch / fp32,
                "bf16_s": bf16,
                "bf16_windows_per_s": None if bf16 is None else args.batch / bf16,
            }
            rows.append(row)
            b = "-" if bf16 is None else f"{bf16:.3f} | {args.batch / bf16:.2f} | {fp32 / bf16:.2f}x"
            print(f"| {preset} | {'yes' if aux else 'no'} | {fp32:.3f} | {args.batch / fp32:.2f} | {b} |", flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"batch": args.batch, "threads": args.threads, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
