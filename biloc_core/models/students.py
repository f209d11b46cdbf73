"""Factory of the binary student backbones: ``build_student_backbone(kind, **kwargs)``."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from torch import nn

from biloc_core.binary.options import fold_options
from biloc_core.errors import ConfigError
from biloc_core.models.bhvit import BHViT
from biloc_core.models.binaryvit import BinaryViT
from biloc_core.models.reactnet_vit import ReActNetViT

#: Student backbone kinds and their classes (a read-only mapping of names to constructors).
STUDENT_KINDS: Mapping[str, type[nn.Module]] = MappingProxyType(
    {"reactnet": ReActNetViT, "binaryvit": BinaryViT, "bhvit": BHViT}
)


def build_student_backbone(kind: str, **kwargs: Any) -> nn.Module:
    """Build the student backbone ``kind`` ("reactnet" | "binaryvit" | "bhvit") with constructor ``kwargs`` (the
    binary options as flat keys, as in a model configuration: :func:`~biloc_core.binary.options.fold_options`).

    Every backbone maps a (B, 5, 32, 512) normalised range image to (B, feature_dim) and has ``feature_dim``.
    Raises ConfigError for an unknown kind or argument.
    """
    if kind not in STUDENT_KINDS:
        raise ConfigError(f"student backbone kind must be one of {sorted(STUDENT_KINDS)}, found {kind!r}")
    try:
        return STUDENT_KINDS[kind](**fold_options(STUDENT_KINDS[kind], kwargs))
    except TypeError as err:
        raise ConfigError(f"bad arguments for student backbone {kind!r}: {err}") from err
