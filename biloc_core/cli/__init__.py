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
    ("convert", "convert", "raw NCLT / Oxford downloads or community bags -> BiLoc ROS 2 bags"),
    ("simulate", "simulate", "sim-town: a simulated HDL-32E district written as ROS 2 bags + splits.yaml"),
]

EPILOG = """\
examples:
  biloc info drive.bag                       # topics, clouds, rings, valid-pixel fraction
  biloc info ros2_bag_dir --json --sensor vlp32c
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
