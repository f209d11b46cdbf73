"""Export a trained localizer to the packed deploy model (binary layers as packed bits for the C kernels).

Reads a training checkpoint, a run directory (its best checkpoint) or a model file and writes one safetensors file
(format biloc-deploy/1): packed sign bits, folded per-channel scales and input thresholds of every binary layer, the
real-valued parts as float32, and the model file's whole configuration. Prints the file size next to the memory
figure of `biloc complexity` (32 bits per real parameter + 1 bit per binary one).
"""

from __future__ import annotations

import argparse
import json

EPILOG = """\
examples:
  biloc export --checkpoint runs/tiny_biloc --out models/tiny_biloc.deploy.safetensors
  biloc export --checkpoint runs/tiny_biloc/best.safetensors --out tiny_biloc.deploy.safetensors --json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="training checkpoint, run directory or model file")
    parser.add_argument("--out", required=True, help="deploy model file to write (safetensors)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    import torch

    from biloc_core.cli.outputs import output_file
    from biloc_core.complexity import count_params
    from biloc_core.deploy import FORMAT as DEPLOY_FORMAT
    from biloc_core.deploy import export_deploy
    from biloc_core.errors import ModelFileError
    from biloc_core.inference import load_localizer as load_model
    from biloc_core.inference.loader import file_format, resolve_checkpoint

    torch.set_num_threads(1)
    output_file(args.out)
    source = resolve_checkpoint(args.checkpoint)
    if file_format(source) == DEPLOY_FORMAT:
        raise ModelFileError(
            f"{source!r} is already a deploy file (biloc-deploy/1); export reads a training checkpoint, a run folder "
            "or a model file. A deploy file is used as it is: biloc evaluate --model accepts it"
        )
    model, info = load_model(source)
    size = export_deploy(model, info, args.out)
    params = count_params(model)
    memory = (32 * sum(params.real.values()) + sum(params.binary.values())) / 8
    summary = {
        "out": args.out,
        "preset": info.model.name,
        "file_bytes": size,
        "complexity_memory_bytes": memory,
        "size_ratio": size / memory if memory else None,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"wrote {args.out}: {size / 1e6:.3f} MB for preset {info.model.name} "
            f"(complexity memory figure {memory / 1e6:.3f} MB, ratio {summary['size_ratio']:.3f})"
        )
    return 0
