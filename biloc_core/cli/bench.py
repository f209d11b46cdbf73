"""Time the packed 1-bit kernels on one thread against torch fp32 and bf16 on the same layer shapes.

`biloc bench model` reports p50 / p99 latency on one thread (BiLoc Table 5 style) of the real-valued preset in fp32
and of each student preset as torch fake-quant and as the packed deploy runtime (binary layers in the C kernels), on
the paper's basis (three encodings + 10 DDIM steps, K = 1) and the node's (one encoding per scan + 10 steps, K), and
the per-scan parts per SIMD dispatch path (``biloc_core.deploy.scan_cost``: the path's own stream peak, one encoding,
decodes at K = 1, 4 and K split into binary layers and real-valued work by the C core's profile).

`biloc bench kernels` takes every binary layer (``binary = True`` modules: binary linear, grouped/dilated conv, Q K^T,
quantised attention x V) that one frame's encoding and one DDIM decode (K = 1) of the preset run, times each shape as
the C kernels (packing of the real-valued input and the fused per-channel scale/bias included) and as torch fp32 / bf16
matmuls or convs (bare, without binarisation), and reports totals weighted by how often each layer runs.
`fraction_of_peak` divides the achieved bit-MACs/s by the best plain XOR + popcount + ADD stream measured on this core.
"""

from __future__ import annotations

import argparse
import json
import sys

from biloc_core.cli.argtypes import positive_float, positive_int

EPILOG = """\
examples:
  biloc bench kernels                         # table: per-layer times, totals, speed-ups, fraction of peak
  biloc bench kernels --json > kernels.json   # the same as JSON
  BILOC_KERNEL_PATH=scalar biloc bench kernels --preset bhvit-t   # force a dispatch path
  biloc bench model --presets biloc --repeats 10 --json            # latency p50 / p99 (fp32, fake-quant, deploy)
  biloc bench model --presets biloc --unfused                      # + the deploy runtime before its fusion
  biloc bench model --presets biloc --per-op                       # + the fused runtime without its C blocks
  biloc bench model --presets biloc --per-step                     # + one C trunk call per DDIM step
  biloc bench model --presets biloc --deploy-only --repeats 20     # the deploy runtime and its per-scan parts only
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["kernels", "model"], help="what to benchmark")
    parser.add_argument("--preset", default="biloc", help="kernels: preset whose binary layers are timed (biloc)")
    parser.add_argument("--presets", nargs="+", default=["biloc"], help="model: student presets (default biloc)")
    parser.add_argument("--real-preset", default="diffloc", help="model: the real-valued preset (default diffloc)")
    parser.add_argument(
        "-k", "--hypotheses", type=positive_int, default=8, help="model: K on the node's basis (default 8)"
    )
    parser.add_argument(
        "--steps", type=positive_int, default=None, help="DDIM steps of the decode (default: the preset's)"
    )
    parser.add_argument(
        "--repeats", type=positive_int, default=5, help="timing rounds per layer; the best is kept (default 5)"
    )
    parser.add_argument("--min-time", type=positive_float, default=0.02, help="seconds per timing round (default 0.02)")
    parser.add_argument(
        "--unfused", action="store_true", help="model: also time the deploy runtime without its runtime fusion"
    )
    parser.add_argument(
        "--per-op",
        action="store_true",
        help="model: also time the fused runtime with the decoder trunk and BHViT stages op by op (no C blocks)",
    )
    parser.add_argument(
        "--per-step",
        action="store_true",
        help="model: also time the runtime with one C trunk call per DDIM step (not the whole decode as one call)",
    )
    parser.add_argument(
        "--deploy-only",
        action="store_true",
        help="model: time only the deploy runtime (no real-valued fp32 / fake-quant rows)",
    )
    parser.add_argument(
        "--no-parts",
        action="store_true",
        help="model: skip the per-scan parts (per-path stream peaks, encode, decode at K = 1 / 4 / K, profile)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _table(res: dict) -> str:
    lines = [
        f"preset {res['preset']}: {res['basis']}; kernel path {res['kernel_path']} "
        f"(available {res['available_paths']})",
        f"{'part':<8} {'layer':<40} {'kind':<7} {'calls':>5} {'Mbit-MAC':>9} {'kernel us':>10} {'fp32 us':>9} "
        f"{'bf16 us':>9} {'x fp32':>7} {'x bf16':>7}",
    ]
    for r in res["layers"]:
        lines.append(
            f"{r['part']:<8} {r['name'][:40]:<40} {r['kind']:<7} {r['calls']:>5} {r['bit_macs'] / 1e6:>9.2f} "
            f"{r['kernel_us']:>10.1f} {r['fp32_us']:>9.1f} {r['bf16_us']:>9.1f} {r['speedup_vs_fp32']:>7.2f} "
            f"{r['speedup_vs_bf16']:>7.2f}"
        )
    for part, p in res["parts"].items():
        lines.append(
            f"{part}: kernels {p['kernel_ms']:.2f} ms, torch fp32 {p['fp32_ms']:.2f} ms, "
            f"torch bf16 {p['bf16_ms']:.2f} ms"
        )
    peaks = ", ".join(f"{k} {v / 1e9:.0f}" for k, v in res["stream_bit_macs_per_s"].items())
    lines += [
        f"total: kernels {res['total_kernel_ms']:.2f} ms, torch fp32 {res['total_fp32_ms']:.2f} ms, "
        f"torch bf16 {res['total_bf16_ms']:.2f} ms",
        f"speedup_vs_fp32 {res['speedup_vs_fp32']:.2f}x, speedup_vs_bf16 {res['speedup_vs_bf16']:.2f}x",
        f"achieved {res['achieved_bit_macs_per_s'] / 1e9:.1f} G bit-MACs/s; XOR+popcount+ADD stream peaks here "
        f"(G bit-MACs/s): {peaks}; fraction_of_peak {res['fraction_of_peak']:.3f} of {res['peak_variant']} "
        f"(of the issue's {res['issue_peak_bit_macs_per_s'] / 1e9:.0f} G figure for an AVX-512 core: "
        f"{res['fraction_of_issue_peak']:.3f})",
    ]
    return "\n".join(lines)


def _model_table(res: dict) -> str:
    from biloc_core.deploy.scan_cost import scan_cost_lines

    lines = [
        f"CPU {res['cpu']}, kernel path {res['kernel_path']}",
        f"latency on one thread, {res['steps']} DDIM steps; paper basis = 3 encodings + decode (K = 1), "
        f"node basis = 1 encoding + decode (K = {res['hypotheses_node']}); {res['repeats']} calls each",
        f"{'preset':<12} {'variant':<15} {'basis':<6} {'p50 ms':>9} {'p99 ms':>9} {'cpu p50 ms':>11} "
        f"{'binary MACs in C':>17}",
    ]
    for r in res["rows"]:
        share = r.get("binary_macs_in_kernels_share")
        lines.append(
            f"{r['preset']:<12} {r['variant']:<15} {r['basis']:<6} {r['p50_ms']:>9.2f} {r['p99_ms']:>9.2f} "
            f"{r['cpu_p50_ms']:>11.2f} {'' if share is None else f'{100 * share:.1f} %':>17}"
        )
    for name, s in res["speedups"].items():
        v = s["deploy_vs_fake_quant_paper_basis"]
        if v is not None:
            lines.append(f"{name}: deploy vs fake-quant (paper basis, p50) {v:.2f}x")
        for variant in ("unfused", "per-op", "per-step"):
            other = s.get(f"deploy_vs_{variant.replace('-', '_')}_paper_basis")
            if other is not None:
                lines.append(f"{name}: deploy vs deploy-{variant} (paper basis, p50) {other:.2f}x")
    for name, b in res.get("breakdown", {}).items():
        parts = ", ".join(f"{k.removesuffix('_p50_ms')} {v:.2f}" for k, v in b.items() if k != "parts_cpu_ms")
        lines.append(f"{name} deploy, paper basis parts (p50 ms): {parts}")
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in b.get("parts_cpu_ms", {}).items())
        lines.append(f"{name} deploy, paper basis per window (mean CPU ms): {cpu}")
    for name, sc in res.get("scan_cost", {}).items():
        lines += [f"{name} deploy: {line}" for line in scan_cost_lines(sc)]
    t5 = res["paper_table5_ms"]
    lines.append(f"paper Table 5 (RTX 5090): real DiffLoc {t5['diffloc']} ms, 1-bit {t5['binary']} ms")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from biloc_core.kernels.benchmark import run_kernel_benchmark

    if args.what == "model":
        from biloc_core.deploy.benchmark import run_model_benchmark

        steps = 10 if args.steps is None else args.steps
        mres = run_model_benchmark(
            args.presets,
            args.real_preset,
            steps,
            args.hypotheses,
            max(args.repeats, 2),
            unfused=args.unfused,
            per_op=args.per_op,
            per_step=args.per_step,
            deploy_only=args.deploy_only,
            parts=not args.no_parts,
        )
        print(json.dumps(mres, indent=2) if args.json else _model_table(mres))
        return 0

    res = run_kernel_benchmark(args.preset, args.steps, repeats=args.repeats, min_s=args.min_time)
    if args.json:
        json.dump(res, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(_table(res))
    return 0
