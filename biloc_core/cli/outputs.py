"""Checks on the output paths the subcommands write, made before any work starts: a file where a folder is
expected or the reverse is refused with a :class:`~biloc_core.errors.ConfigError` naming the flag."""

from __future__ import annotations

import os

from biloc_core.errors import ConfigError


def output_folder(path: str | os.PathLike, flag: str = "--out") -> str:
    """``path`` as a string; refused when it exists and is not a folder."""
    p = os.fspath(path)
    if os.path.exists(p) and not os.path.isdir(p):
        raise ConfigError(f"{flag} {p!r} is a file; give a folder (it is created when missing)")
    return p


def output_file(path: str | os.PathLike, flag: str = "--out") -> str:
    """``path`` as a string; refused when it is a folder or lies under a file."""
    p = os.fspath(path)
    if os.path.isdir(p):
        raise ConfigError(
            f"{flag} {p!r} is a folder; give the file to write (e.g. {os.path.join(p, 'model.safetensors')!r})"
        )
    parent = os.path.dirname(os.path.abspath(p))
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if parent and not os.path.isdir(parent):
        raise ConfigError(f"{flag} {p!r} lies under the file {parent!r}; give a path in a folder")
    return p
