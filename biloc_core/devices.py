"""Where torch runs: the one device rule of training and evaluation."""

from __future__ import annotations

import os

import torch

from biloc_core.errors import ConfigError


def resolve_device(name: str) -> torch.device:
    """ "auto" -> the local CUDA device when present (LOCAL_RANK under torchrun), else CPU; or "cpu" / "cuda"."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"train.device is {name!r} but no CUDA device is available")
        if name == "cuda":
            name = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.cuda.set_device(torch.device(name))
    elif name != "cpu":
        raise ConfigError(f"device must be 'auto', 'cpu' or 'cuda[:N]'; found {name!r}")
    return torch.device(name)
