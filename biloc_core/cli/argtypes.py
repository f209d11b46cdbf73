"""argparse value types shared by the subcommands: out-of-range numbers are refused while the arguments are parsed
(``biloc X: error: argument -k/--hypotheses: ...``, exit 2), before any work starts."""

from __future__ import annotations

import argparse


def _number(kind: type, text: str) -> int | float:
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, found {text!r}"
        ) from None


def positive_int(text: str) -> int:
    """An integer >= 1 (K hypotheses, steps, threads, scans, repeats)."""
    v = int(_number(int, text))
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; found {v}")
    return v


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    v = int(_number(int, text))
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; found {v}")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0 (radii, times)."""
    v = float(_number(float, text))
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0; found {text}")
    return v


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (the x0 clamp: 0 = off)."""
    v = float(_number(float, text))
    if not 0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; found {text}")
    return v
