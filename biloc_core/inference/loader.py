"""The one loader of trained localizers: a run folder, a training checkpoint, a model file or a deploy file.

Training, evaluation, export, ``biloc localize`` and the ROS node all load through :func:`load_localizer`; it needs
no training code (no optimiser, no torch.distributed, no recipe schema).
"""

from __future__ import annotations

import os

import torch

from biloc_core import deploy, kernels, modelfile, safetensors_io
from biloc_core.checkpoint import BEST, CHECKPOINT, load_checkpoint
from biloc_core.checkpoint import FORMAT as CHECKPOINT_FORMAT
from biloc_core.errors import ModelFileError
from biloc_core.modelfile import ModelInfo, set_runtime_defaults
from biloc_core.models.localizer import Localizer
from biloc_core.models.registry import build_model

FORMATS = (modelfile.FORMAT, deploy.FORMAT, CHECKPOINT_FORMAT)


def resolve_checkpoint(path: str | os.PathLike) -> str:
    """A run directory -> its best (else last) checkpoint; a file passes through."""
    p = os.fspath(path)
    if os.path.isdir(p):
        for name in (BEST, CHECKPOINT):
            if os.path.isfile(os.path.join(p, name)):
                return os.path.join(p, name)
        raise ModelFileError(f"run directory {p!r} holds no {BEST} or {CHECKPOINT}")
    return p


def file_format(path: str | os.PathLike) -> str:
    """The ``format`` entry of a safetensors file's metadata (one of :data:`FORMATS`).

    Raises:
        ModelFileError: the file is missing, not safetensors, or of another format.
    """
    return safetensors_io.read_metadata(path, FORMATS, "model file")["format"]


def load_localizer(path: str | os.PathLike, threads: int = 1) -> tuple[Localizer, ModelInfo]:
    """A localizer in eval mode with its pose statistics and decode defaults set, and its :class:`ModelInfo`.

    Args:
        path: a run directory (its best, else last checkpoint), a training checkpoint, a model file
            (``biloc-model/1``) or a deploy file (``biloc-deploy/1``: the packed runtime with its C kernels).
        threads: kernel threads of a deploy runtime (torch's own threads are the caller's to set).
    """
    p = resolve_checkpoint(path)
    fmt = file_format(p)
    if fmt == modelfile.FORMAT:
        return modelfile.load_model(p)
    if fmt == deploy.FORMAT:
        return deploy.load_deploy(p, threads=threads)
    ck = load_checkpoint(p)
    info = ModelInfo.from_dict(ck.model_config)
    model = build_model(info.model)
    missing, unexpected = model.load_state_dict(ck.model, strict=False)
    if missing or unexpected:
        raise ModelFileError(f"{p!r}: weights do not fit the model (missing {missing}, unexpected {unexpected})")
    set_runtime_defaults(model, info)
    return model, info


def kernel_path(model: torch.nn.Module) -> str:
    """The bit-kernel dispatch path a loaded model runs its binary layers on ("torch" for a training model)."""
    if any(callable(getattr(m, "binary_macs", None)) for m in model.modules()):
        return kernels.resolve_path(None)
    return "torch"
