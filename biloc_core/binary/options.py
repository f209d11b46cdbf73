"""The binary options of a network: how its weights, layer inputs, Q / K / V and attention matrices are quantized
and which token norm its binary blocks use. One frozen value travels from the model's configuration down to every
binary layer, instead of five strings passed through each constructor.

Model configurations (``backbone.kwargs`` of a model file, the decoder's ``binary_options``) keep the five names
as flat keys, so files written before this class existed load unchanged: :meth:`BinaryOptions.from_mapping` reads
them, :meth:`BinaryOptions.to_dict` writes them.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from biloc_core.binary.quantizers import ATTENTION_QUANTIZERS, INPUT_BINARIZERS, WEIGHT_MODES
from biloc_core.errors import ConfigError

#: Token norms: "bn" (BatchNorm over the channel of every token, as BinaryViT / BHViT) or "ln" (LayerNorm).
NORM_KINDS: tuple[str, ...] = ("bn", "ln")


@dataclass(frozen=True)
class BinaryOptions:
    """The quantization choices of a binary network (the defaults: BiLoc's fully binary decoder).

    Attributes:
        weight_mode: weight binarizer of every BinaryLinear / BinaryConv2d, one of :data:`WEIGHT_MODES`
            ("eq2" BiLoc Eq. 2, "ste" the unscaled STE of the BNN code, "centred" BinaryViT / BHViT, "real").
        input_binarizer: their input binarizer, one of :data:`INPUT_BINARIZERS` ("eq1" BiLoc Eq. 1, "rsign"
            ReActNet, "none" input already in {-1, +1}, "real").
        qkv_binarizer: the sign binarizer of attention's Q, K and V: "eq1", "rsign" or "real" (kept real).
        attn_quant: the attention-matrix quantizer, one of :data:`ATTENTION_QUANTIZERS` ("none" real,
            "1bit" BinaryViT, "2bit" BHViT).
        norm: the token norm of the binary blocks, one of :data:`NORM_KINDS`.
    """

    weight_mode: str = "ste"
    input_binarizer: str = "eq1"
    qkv_binarizer: str = "eq1"
    attn_quant: str = "1bit"
    norm: str = "bn"

    def __post_init__(self) -> None:
        if self.weight_mode not in WEIGHT_MODES:
            raise ConfigError(f"weight mode must be one of {WEIGHT_MODES}, found {self.weight_mode!r}")
        if self.input_binarizer not in INPUT_BINARIZERS:
            raise ConfigError(f"input binarizer must be one of {INPUT_BINARIZERS}, found {self.input_binarizer!r}")
        if self.qkv_binarizer == "none":
            raise ConfigError(
                "qkv_binarizer must binarize ('eq1' or 'rsign') or be 'real'; Q, K and V are real before it"
            )
        if self.qkv_binarizer not in INPUT_BINARIZERS:
            raise ConfigError(f"input binarizer must be one of {INPUT_BINARIZERS}, found {self.qkv_binarizer!r}")
        if self.attn_quant not in ATTENTION_QUANTIZERS:
            raise ConfigError(f"attention quantizer must be one of {ATTENTION_QUANTIZERS}, found {self.attn_quant!r}")
        if self.norm not in NORM_KINDS:
            raise ConfigError(f"token norm must be one of {NORM_KINDS}, found {self.norm!r}")

    def with_(self, **changes: str) -> BinaryOptions:
        """A copy with ``changes`` (checked like the constructor's arguments)."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, str]:
        return asdict(self)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], base: BinaryOptions | None = None) -> BinaryOptions:
        """``base`` (default: the class defaults) with the fields of :data:`OPTION_NAMES` that ``values`` holds;
        other keys of ``values`` are ignored (they belong to the caller)."""
        start = cls() if base is None else base
        return replace(start, **{k: str(values[k]) for k in OPTION_NAMES if k in values})


#: The one set of defaults (a module constant, so constructors can take it as their default).
DEFAULT_OPTIONS = BinaryOptions()

#: The option names, as flat keys of a model configuration.
OPTION_NAMES: tuple[str, ...] = tuple(f.name for f in fields(BinaryOptions))


def split_options(values: Mapping[str, Any], base: BinaryOptions | None = None) -> tuple[BinaryOptions, dict]:
    """(the binary options in ``values`` over ``base``, the remaining keys): a configuration's flat kwargs split."""
    return BinaryOptions.from_mapping(values, base), {k: v for k, v in values.items() if k not in OPTION_NAMES}


def fold_options(cls: type, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Constructor arguments of the network ``cls`` from a configuration's flat ``kwargs``: the keys of
    :data:`OPTION_NAMES` folded into its ``options`` argument, over that argument's default (the network's own
    options); ``kwargs`` as they are when ``cls`` takes no options."""
    param = inspect.signature(cls.__init__).parameters.get("options")
    if param is None:
        return dict(kwargs)
    binary, rest = split_options(kwargs, param.default)
    return {**rest, "options": binary}
