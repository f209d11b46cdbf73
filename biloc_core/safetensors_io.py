"""The one reader and writer of the project's safetensors files: checkpoints, model files and deploy files.

Each file holds named tensors and string metadata whose ``format`` entry names the kind of file
(``biloc-checkpoint/1``, ``biloc-model/1``, ``biloc-deploy/1``); nothing is ever unpickled.

- :func:`write_file` writes atomically: a per-process temporary file beside the target, flushed to disk (fsync),
  given an ordinary file's mode, renamed over the target, and the rename made durable (fsync of the directory). A
  process killed mid-write leaves the previous file intact.
- :func:`read_metadata` reads the metadata alone (no tensors) and checks the format; :func:`read_tensors` reads the
  tensors; :func:`json_entry` decodes one JSON metadata entry. Every failure is a
  :class:`~biloc_core.errors.ModelFileError` that names the file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from biloc_core.errors import ModelFileError


def publish_mode(path: str | os.PathLike) -> None:
    """Give a written file the mode an ordinary ``open()`` would (0666 less the umask: 0644 by default).
    safetensors creates its files 0600, which hides checkpoints and model files from other users of a shared
    run folder (and from a ROS node running as another user)."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def write_file(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> int:
    """Write ``tensors`` (contiguous CPU tensors sharing no storage) and ``metadata`` to ``path`` atomically and
    durably (see the module docstring); creates the parent directory. Returns the file's size in bytes."""
    p = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(p))
    os.makedirs(directory, exist_ok=True)
    tmp = f"{p}.tmp-{os.getpid()}"
    try:
        save_file(tensors, tmp, metadata=metadata)
        publish_mode(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    try:  # make the rename durable
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return os.path.getsize(p)


def read_metadata(path: str | os.PathLike, formats: str | Sequence[str], what: str) -> dict[str, str]:
    """The metadata of the safetensors file ``path`` (strings, as stored), without reading its tensors.

    Args:
        formats: the accepted ``format`` entries (one, or several); what: the kind of file, for messages
            ("checkpoint", "model file", "deploy file").
    Raises:
        ModelFileError: the file is missing, not safetensors, or its format is not one of ``formats``.
    """
    p = os.fspath(path)
    accepted = (formats,) if isinstance(formats, str) else tuple(formats)
    if not os.path.isfile(p):
        raise ModelFileError(f"{what} {p!r} does not exist")
    try:
        with safe_open(p, framework="pt") as fh:
            meta = dict(fh.metadata() or {})
    except Exception as err:  # safetensors raises its own error types, and OS errors, on corrupt input
        raise ModelFileError(f"{p!r} is not a readable safetensors file: {err}") from err
    if meta.get("format") not in accepted:
        want = repr(accepted[0]) if len(accepted) == 1 else f"one of {accepted}"
        raise ModelFileError(f"{p!r}: expected a {what} of format {want}, found {meta.get('format')!r}")
    return meta


def read_tensors(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """All tensors of the safetensors file ``path`` on ``device``; ModelFileError on an unreadable file."""
    p = os.fspath(path)
    try:
        return load_file(p, device=str(device))
    except Exception as err:  # safetensors raises its own error types, and OS errors, on corrupt input
        raise ModelFileError(f"{p!r} is not a readable safetensors file: {err}") from err


def json_entry(meta: dict[str, str], key: str, path: str | os.PathLike) -> Any:
    """The JSON metadata entry ``key`` decoded; ModelFileError naming ``path`` when it is missing or not JSON."""
    try:
        return json.loads(meta[key])
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{os.fspath(path)!r}: the {key!r} metadata entry is missing or not JSON: {err}") from err
