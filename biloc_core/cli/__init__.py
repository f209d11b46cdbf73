"""The ``biloc`` command line: one module per subcommand, registered in :data:`SUBCOMMANDS`."""

from __future__ import annotations

import argparse
import importlib
import sys

from biloc_core.errors import BilocError

# (name, module under biloc_core.cli, one-line help). Each module defines
# ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS: list[tuple[str, str, str]] = [
    ("info", "info", "what a bag holds and how its clouds project"),
    ("simulate", "simulate", "sim-town: a simulated HDL-32E district written as ROS 2 bags + splits.yaml"),
    ("convert", "convert", "raw NCLT / Oxford downloads or community bags -> BiLoc ROS 2 bags"),
    ("complexity", "complexity", "params, OPs and memory of every model preset (BiLoc Table 1 protocol)"),
    ("train", "train", "train a teacher or student localizer from bags (a recipe in config/)"),
    ("evaluate", "evaluate", "per-sequence errors, baselines, calibration, plots and predictions of a model"),
    ("localize", "localize", "the node's pipeline over recorded bags: /pose + /pose_hypotheses bag, predictions"),
    ("score", "score", "errors and covariance calibration of recorded pose estimates against a bag's ground truth"),
    ("bench", "bench", "time the packed 1-bit kernels against torch fp32 / bf16 on a preset's binary layers"),
    ("export", "export", "packed deploy model of a trained localizer (binary layers as bits for the C kernels)"),
    ("experiment", "experiment", "the BiLoc comparison on sim-town as a resumable plan; RESULTS.md from predictions"),
]

EPILOG = """\
examples:
  biloc info drive.bag                                   # topics, clouds, rings, valid-pixel fraction
  biloc info ouster_bag --sensor os1_32_g --json
  biloc simulate --preset tiny --out data/tiny           # sim-town drives as ROS 2 bags + splits.yaml
  biloc convert nclt --root /data/nclt --split train --split test --out data/nclt-bags
  biloc train --config config/simtown.yaml --out runs/teacher
  biloc evaluate --model runs/teacher --bags data/tiny/test_00 --out eval/teacher
  biloc localize --model biloc.deploy.safetensors --bags data/tiny/test_00 --out loc/test_00
  biloc score --estimates rec/pose_bag --truth data/tiny/test_00 --out score/test_00   # recorded /pose vs truth
  biloc export --checkpoint runs/biloc --out biloc.deploy.safetensors # packed deploy model
  biloc complexity --json                                # Table 1: params, OPs, memory per preset
  biloc bench kernels                                    # packed 1-bit kernels vs torch on the biloc shapes

Each subcommand has --help with its own examples.
"""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    from pathlib import Path

    try:
        v = version("biloc_ros")
    except PackageNotFoundError:
        v = "unknown"
    return f"biloc {v} (biloc_core at {Path(__file__).resolve().parents[1]})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="biloc",
        description="BiLoc-ROS offline tools: inspect bags, simulate, convert, train, evaluate, export, benchmark.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name, help_text in SUBCOMMANDS:
        module = importlib.import_module(f"biloc_core.cli.{module_name}")
        p = sub.add_parser(
            name,
            help=help_text,
            description=module.__doc__,
            epilog=getattr(module, "EPILOG", None),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except BilocError as err:
        print(f"biloc {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"biloc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
