"""Named model presets and ``build_model``.

Paper scale (BiLoc Table 1): ``diffloc`` (real DiffLoc: ConvStem + ViT-S + real denoiser), ``reactnet``,
``binaryvit``, ``bhvit`` and ``biloc`` (the 1-bit students, each with the same fully binary decoder). ``biloc`` is
the ``bhvit`` architecture: BiLoc is a training recipe (the auxiliary objective), not another network. ``bhvit-fp`` is
not in the paper: BHViT's full-precision twin (every binary site real, the real decoder), a teacher whose gap to
the BHViT student is the binarization alone.

CPU scale (``<name>-t``): every paper-scale preset scaled by the SAME factors, so that relative costs stay as in
Table 1: every width (channels, token dims, MLP / FFN widths, the decoder's d_model, head and time-embedding
widths) x WIDTH_FACTOR = 1/8, every depth (transformer blocks per stage, decoder layers) x DEPTH_FACTOR = 1/2
(rounded up, at least 1). Head counts, patch sizes, windows, the input (5 x 32 x 512), the harmonic frequencies
and the diffusion settings are unchanged.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field, replace
from typing import Any

from torch import nn

from biloc_core.binary.options import OPTION_NAMES, fold_options
from biloc_core.diffusion import DiffusionConfig, DiffusionSchedule
from biloc_core.errors import ConfigError
from biloc_core.models.bhvit import BHViT
from biloc_core.models.binaryvit import BinaryViT
from biloc_core.models.denoiser import PoseDenoiser
from biloc_core.models.localizer import Localizer
from biloc_core.models.reactnet_vit import ReActNetViT
from biloc_core.models.teacher import TeacherEncoder

WIDTH_FACTOR = 1 / 8
DEPTH_FACTOR = 1 / 2

#: The frame encoder class of each backbone kind.
BACKBONE_CLASSES: dict[str, type[nn.Module]] = {
    "teacher": TeacherEncoder,
    "reactnet_vit": ReActNetViT,
    "binaryvit": BinaryViT,
    "bhvit": BHViT,
}
BACKBONE_KINDS = tuple(BACKBONE_CLASSES)

#: backbone / decoder keyword arguments that are widths and depths (scaled by the CPU-scale factors)
_WIDTH_KEYS = {"dim", "dims", "mlp_dim", "mlp_dims", "stem_base", "stem_hidden"}
_DEPTH_KEYS = {"depth", "depths"}
_DECODER_WIDTHS = ("d_model", "ffn_dim", "head_hidden", "time_dim", "time_out")


def _jsonable(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def _tupled(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tupled(x) for x in v)
    return v


@dataclass(frozen=True)
class BackboneConfig:
    """The frame encoder: ``kind`` (one of BACKBONE_KINDS) and the keyword arguments of its class (primitives)."""

    kind: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in BACKBONE_KINDS:
            raise ConfigError(f"backbone kind must be one of {BACKBONE_KINDS}, got {self.kind!r}")
        object.__setattr__(self, "kwargs", _jsonable(dict(self.kwargs)))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "kwargs": _jsonable(self.kwargs)}

    @classmethod
    def from_dict(cls, d: dict) -> BackboneConfig:
        return cls(kind=d["kind"], kwargs=dict(d.get("kwargs", {})))


@dataclass(frozen=True)
class DecoderConfig:
    """The PoseDiffusion denoiser (see :class:`~biloc_core.models.denoiser.PoseDenoiser`)."""

    d_model: int = 512
    layers: int = 8
    heads: int = 4
    ffn_dim: int = 1024
    dropout: float = 0.1
    head_hidden: int = 128
    time_dim: int = 256
    time_out: int = 128
    harmonic_freqs: int = 10
    pivot_flag: bool = True
    binary: bool = False
    binary_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.d_model % self.heads:
            raise ConfigError(f"decoder d_model {self.d_model} is not divisible by {self.heads} heads")
        object.__setattr__(self, "binary_options", _jsonable(dict(self.binary_options)))

    def to_dict(self) -> dict:
        return {
            "d_model": self.d_model,
            "layers": self.layers,
            "heads": self.heads,
            "ffn_dim": self.ffn_dim,
            "dropout": self.dropout,
            "head_hidden": self.head_hidden,
            "time_dim": self.time_dim,
            "time_out": self.time_out,
            "harmonic_freqs": self.harmonic_freqs,
            "pivot_flag": self.pivot_flag,
            "binary": self.binary,
            "binary_options": _jsonable(self.binary_options),
        }

    @classmethod
    def from_dict(cls, d: dict) -> DecoderConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown decoder config keys {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class ModelConfig:
    """A whole localizer: backbone, decoder, diffusion settings, and the input it expects."""

    name: str
    backbone: BackboneConfig
    decoder: DecoderConfig
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    in_channels: int = 5
    image_hw: tuple[int, int] = (32, 512)

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_hw", (int(self.image_hw[0]), int(self.image_hw[1])))

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "backbone": self.backbone.to_dict(),
            "decoder": self.decoder.to_dict(),
            "diffusion": self.diffusion.to_dict(),
            "in_channels": self.in_channels,
            "image_hw": list(self.image_hw),
        }

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        try:
            return cls(
                name=str(d["name"]),
                backbone=BackboneConfig.from_dict(d["backbone"]),
                decoder=DecoderConfig.from_dict(d["decoder"]),
                diffusion=DiffusionConfig.from_dict(d["diffusion"]),
                in_channels=int(d["in_channels"]),
                image_hw=tuple(d["image_hw"]),  # type: ignore[arg-type]
            )
        except (KeyError, TypeError) as err:
            raise ConfigError(f"model config is missing or has a malformed field: {err!r}") from err


# ---------------------------------------------------------------------------------------------------------------
# presets

_TEACHER = BackboneConfig(
    "teacher",
    {"dim": 384, "depth": 12, "heads": 6, "mlp_ratio": 4.0, "stem": "conv", "stem_base": 32, "stem_hidden": 256},
)
_REACTNET = BackboneConfig("reactnet_vit", {"dim": 384, "depth": 12, "heads": 6, "mlp_dim": 1536})
_BINARYVIT = BackboneConfig(
    "binaryvit",
    {"dims": [64, 128, 256, 512], "depths": [3, 4, 8, 4], "heads": [1, 2, 4, 8], "mlp_dims": [512, 1024, 1024, 2048]},
)
_BHVIT = BackboneConfig(
    "bhvit",
    {"dims": [64, 128, 256, 512], "depths": [3, 4, 8, 4], "heads": [1, 1, 4, 8], "mlp_dims": [512, 1024, 1024, 2048]},
)
#: BHViT's full-precision twin: the same network with every binary site real (weights, layer inputs, Q / K / V,
#: attention probabilities), for a teacher that differs from the BHViT / BiLoc students by the bits alone.
_BHVIT_FP = BackboneConfig(
    "bhvit",
    {
        **_BHVIT.kwargs,
        "weight_mode": "real",
        "input_binarizer": "real",
        "qkv_binarizer": "real",
        "attn_quant": "none",
    },
)
_REAL_DECODER = DecoderConfig()
_BINARY_DECODER = DecoderConfig(binary=True)

PAPER_PRESETS: dict[str, ModelConfig] = {
    "diffloc": ModelConfig("diffloc", _TEACHER, _REAL_DECODER),
    "reactnet": ModelConfig("reactnet", _REACTNET, _BINARY_DECODER),
    "binaryvit": ModelConfig("binaryvit", _BINARYVIT, _BINARY_DECODER),
    "bhvit": ModelConfig("bhvit", _BHVIT, _BINARY_DECODER),
    "biloc": ModelConfig("biloc", _BHVIT, _BINARY_DECODER),
    "bhvit-fp": ModelConfig("bhvit-fp", _BHVIT_FP, _REAL_DECODER),
}


def _w(v: int) -> int:
    return max(1, int(round(v * WIDTH_FACTOR)))


def _d(v: int) -> int:
    return max(1, int(math.ceil(v * DEPTH_FACTOR)))


def scale_config(cfg: ModelConfig, name: str) -> ModelConfig:
    """``cfg`` with every width x WIDTH_FACTOR and every depth x DEPTH_FACTOR (see the module docstring)."""
    kw: dict[str, Any] = {}
    for key, v in cfg.backbone.kwargs.items():
        if key in _WIDTH_KEYS:
            kw[key] = [_w(x) for x in v] if isinstance(v, list) else _w(v)
        elif key in _DEPTH_KEYS:
            kw[key] = [_d(x) for x in v] if isinstance(v, list) else _d(v)
        else:
            kw[key] = v
    dec = cfg.decoder
    dec = replace(dec, layers=_d(dec.layers), **{k: _w(getattr(dec, k)) for k in _DECODER_WIDTHS})
    return replace(cfg, name=name, backbone=BackboneConfig(cfg.backbone.kind, kw), decoder=dec)


CPU_PRESETS: dict[str, ModelConfig] = {f"{n}-t": scale_config(c, f"{n}-t") for n, c in PAPER_PRESETS.items()}
PRESETS: dict[str, ModelConfig] = {**PAPER_PRESETS, **CPU_PRESETS}


def preset_names() -> list[str]:
    """All preset names, paper scale first."""
    return list(PRESETS)


def get_config(name: str) -> ModelConfig:
    """The preset ``name``; ConfigError lists the known names otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r}; known presets: {', '.join(PRESETS)}")
    return PRESETS[name]


# ---------------------------------------------------------------------------------------------------------------
# building


def backbone_class(cfg: BackboneConfig) -> type[nn.Module]:
    """The encoder class of ``cfg.kind``. ConfigError (one line: the unknown names and the accepted ones) when
    ``cfg.kwargs`` names an argument the class does not take; checked without building anything."""
    cls = BACKBONE_CLASSES[cfg.kind]
    params = inspect.signature(cls.__init__).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        names = set(params) - {"self", "in_channels", "image_hw"}
        if "options" in names:  # the binary options arrive as flat keys (binary.options.OPTION_NAMES)
            names = (names - {"options"}) | set(OPTION_NAMES)
        accepted = sorted(names)
        unknown = sorted(set(cfg.kwargs) - names)
        if unknown:
            raise ConfigError(
                f"backbone {cfg.kind!r} ({cls.__name__}) takes no argument {', '.join(map(repr, unknown))} (set in "
                f"backbone.kwargs, e.g. by model.overrides); it takes {accepted}"
            )
    return cls


def build_backbone(cfg: BackboneConfig, in_channels: int = 5, image_hw: tuple[int, int] = (32, 512)) -> nn.Module:
    """The frame encoder of ``cfg``: (N, in_channels, H, W) -> (N, feature_dim)."""
    kwargs = {k: _tupled(v) for k, v in cfg.kwargs.items()}
    if "windows" in kwargs:
        kwargs["windows"] = tuple(tuple(w) for w in kwargs["windows"])
    kwargs.update(in_channels=in_channels, image_hw=tuple(image_hw))
    cls = backbone_class(cfg)
    kwargs = fold_options(cls, kwargs)  # the class's own binary options, the configuration's flat keys over them
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(
            f"backbone {cfg.kind!r} ({cls.__name__}) cannot be built from {sorted(kwargs)}: {err}"
        ) from err


def build_model(cfg: ModelConfig) -> Localizer:
    """A :class:`Localizer` for ``cfg`` (weights freshly initialised)."""
    backbone = build_backbone(cfg.backbone, cfg.in_channels, cfg.image_hw)
    d = cfg.decoder
    denoiser = PoseDenoiser(
        feature_dim=int(backbone.feature_dim),
        d_model=d.d_model,
        layers=d.layers,
        heads=d.heads,
        ffn_dim=d.ffn_dim,
        dropout=d.dropout,
        head_hidden=d.head_hidden,
        time_dim=d.time_dim,
        time_out=d.time_out,
        harmonic_freqs=d.harmonic_freqs,
        pivot_flag=d.pivot_flag,
        binary=d.binary,
        binary_options=dict(d.binary_options) or None,
    )
    df = cfg.diffusion
    schedule = DiffusionSchedule(df.timesteps, df.beta_start, df.beta_end)
    return Localizer(
        backbone,
        denoiser,
        schedule,
        ddim_steps=df.ddim_steps,
        hypotheses=df.hypotheses,
        x0_clip=df.x0_clip,
        prediction=df.prediction,
    )
