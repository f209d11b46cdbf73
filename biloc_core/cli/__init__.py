"""The ``biloc`` command line: one module per subcommand, registered in :data:`SUBCOMMANDS`."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from biloc_core.errors import BilocError

# (name, module under biloc_core.cli, one-line help). Each module defines ``add_arguments(parser)`` and
# ``run(args) -> int``, and optionally ``EPILOG`` (help examples), ``INTERRUPTED`` (how to continue after Ctrl-C: a
# text or a function of the arguments) and ``NESTED`` (the dest of a nested choice, named in error lines). Errors
# are handled once, in :func:`main`, for every subcommand.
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
  biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_teacher
  biloc evaluate --model runs/tiny_teacher --bags data/tiny/test_00 --out eval/tiny_teacher
  biloc export --checkpoint runs/tiny_teacher --out models/tiny_teacher.deploy.safetensors   # packed deploy model
  biloc localize --model models/tiny_biloc.deploy.safetensors --bags data/tiny/test_00 --out loc/test_00
  biloc score --estimates loc/test_00/estimates --truth data/tiny/test_00 --out score/test_00   # /pose vs truth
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
        p.set_defaults(
            _run=module.run,
            _interrupted=getattr(module, "INTERRUPTED", None),
            _nested=getattr(module, "NESTED", None),
        )
    return parser


#: OSErrors that a path given by the user explains (a missing file, a folder where a file is expected or the
#: reverse, no permission): reported as one line, not a traceback. Other exceptions are bugs and keep theirs.
PATH_ERRORS = (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)

#: The interrupted line of a subcommand without its own ``INTERRUPTED``: they write nothing, or only atomically.
DEFAULT_INTERRUPTED = "nothing half-written was left; run the same command again"


def _command_name(args: argparse.Namespace) -> str:
    """``train``, or ``convert nclt`` / ``experiment paper`` where the module names its nested choice (``NESTED``)."""
    nested = getattr(args, "_nested", None)
    sub = getattr(args, nested, None) if nested else None
    return f"{args.command} {sub}" if isinstance(sub, str) else args.command


def _path_error_text(err: OSError) -> str:
    what = {
        FileNotFoundError: "does not exist",
        FileExistsError: "already exists",
        IsADirectoryError: "is a folder where a file is expected",
        NotADirectoryError: "is a file (or under one) where a folder is expected",
        PermissionError: "cannot be accessed (permission denied)",
    }.get(type(err), err.strerror or str(err))
    if err.filename is None:
        return f"{err}; check the paths given"
    where = repr(os.fspath(err.filename))
    if err.filename2 is not None:
        where += f" -> {os.fspath(err.filename2)!r}"
    return f"{where} {what}; check the path given"


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; the exit status.

    Every subcommand gets the same handling: a :class:`~biloc_core.errors.BilocError` (bad input the library
    detected) or a path error (:data:`PATH_ERRORS`) prints ``biloc CMD: error: MESSAGE`` and exits 2; Ctrl-C prints
    ``biloc CMD: interrupted; HOW TO CONTINUE`` (the module's ``INTERRUPTED`` text, or a function of the arguments
    returning it) and exits 130; a closed stdout pipe exits quietly. Any other exception is a bug and keeps its
    traceback.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    name = _command_name(args)
    try:
        return int(args._run(args) or 0)
    except BilocError as err:
        print(f"biloc {name}: error: {err}", file=sys.stderr)
        return 2
    except PATH_ERRORS as err:
        print(f"biloc {name}: error: {_path_error_text(err)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `biloc info ... | head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        hint = getattr(args, "_interrupted", None) or DEFAULT_INTERRUPTED
        text = hint(args) if callable(hint) else hint
        print(f"\nbiloc {name}: interrupted; {text}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
