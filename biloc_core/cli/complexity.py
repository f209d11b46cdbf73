"""Params, OPs and memory of every model preset, counted from the real modules on an actual forward pass.

OPs = FLOPs + BOPs / 64 (multiply-accumulates, Bi-Real Net protocol); memory = 32 bits x real + 1 bit x binary
parameters; Params (M) = real + binary / 32 (memory-equivalent, as BiLoc's Table 1). Basis: one window = three
frame encodings + N DDIM steps with K = 1 (the paper's); "scan" = one encoding + N steps (a node that caches the
two older features).
"""

from __future__ import annotations

import argparse
import json
import sys

from biloc_core.cli.argtypes import positive_int

EPILOG = """\
examples:
  biloc complexity                           # table of every preset (paper scale and CPU scale)
  biloc complexity --json                    # {preset: {params_m, ops_g, memory_mb, scan_ops_g, encoder, decoder}}
  biloc complexity --presets diffloc biloc --steps 15    # NCLT's 15 DDIM steps
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--presets", nargs="+", metavar="NAME", help="presets to measure (default: all)")
    parser.add_argument("--steps", type=positive_int, default=10, help="DDIM steps per window (default 10, Oxford)")
    parser.add_argument(
        "--device", choices=("auto", "cpu", "meta"), default="auto", help="where the counting forward runs"
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from biloc_core.complexity import TABLE1, measure_preset
    from biloc_core.models.registry import get_config, preset_names

    torch.set_num_threads(1)
    names = args.presets or preset_names()
    for n in names:
        get_config(n)  # ConfigError lists the known presets
    reports = {}
    by_arch: dict[str, object] = {}
    for n in names:
        arch = json.dumps({k: v for k, v in get_config(n).to_dict().items() if k != "name"}, sort_keys=True)
        if arch not in by_arch:
            by_arch[arch] = measure_preset(n, steps=args.steps, device=args.device)
        reports[n] = by_arch[arch]
    out = {n: r.to_dict() for n, r in reports.items()}
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"basis: window = 3 frame encodings + {args.steps} DDIM steps, K = 1; scan = 1 encoding + {args.steps} steps")
    print("OPs = FLOPs + BOPs/64 (MACs); Params = real + binary/32 (M); memory = 32 x real + 1 x binary bits")
    head = (
        f"{'preset':<12} {'Params M':>9} {'OPs G':>9} {'mem MB':>8} {'scan G':>8} | "
        f"{'enc M':>7} {'enc G':>8} {'enc FLOP G':>10} {'enc BOP G':>9} | "
        f"{'dec M':>6} {'dec G':>7} {'dec FLOP G':>10} {'dec BOP G':>9} | {'Table 1 M / G':>14}"
    )
    print(head)
    print("-" * len(head))
    for n, d in out.items():
        e, k = d["encoder"], d["decoder"]
        ref = TABLE1.get(n)
        ref_s = f"{ref[0]:.2f} / {ref[1]:.2f}" if ref else "-"
        print(
            f"{n:<12} {d['params_m']:>9.3f} {d['ops_g']:>9.4f} {d['memory_mb']:>8.2f} {d['scan_ops_g']:>8.4f} | "
            f"{e['params_m']:>7.3f} {e['ops_g']:>8.4f} {e['flops_g']:>10.4f} {e['bops_g']:>9.3f} | "
            f"{k['params_m']:>6.3f} {k['ops_g']:>7.4f} {k['flops_g']:>10.4f} {k['bops_g']:>9.4f} | {ref_s:>14}"
        )
    return 0
