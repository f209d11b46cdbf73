"""``LocalizerSettings``: the ONE schema of the online pipeline's settings.

:class:`~biloc_core.inference.online.OnlineLocalizer` takes it, ``biloc localize`` turns every field into a flag
of the same name (``--max-gap-s``), and the ROS node declares every field as a parameter of the same name, with the
description and range stated here (``config/localizer.yaml`` lists them). Zero or empty values mean "the model
file's" where a field says so, so that every field has a plain ROS type (int, float, string, float array).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

from biloc_core.errors import ConfigError

IMAGE_DTYPES = ("float16", "float32")


def _spec(description: str, lo: float | None = None, hi: float | None = None, choices: tuple[str, ...] = ()) -> dict:
    return {"description": description, "min": lo, "max": hi, "choices": choices}


@dataclass(frozen=True)
class LocalizerSettings:
    """Settings of the online pipeline (every field documented in its ``metadata['description']``)."""

    hypotheses: int = field(
        default=8,
        metadata=_spec(
            "K diffusion samples decoded per scan as one batch; their spread is the pose covariance "
            "(K = 1 is allowed: the covariance is then only its floor)",
            1,
            256,
        ),
    )
    ddim_steps: int = field(default=0, metadata=_spec("DDIM steps per decode (0 = the model file's)", 0, 1000))
    threads: int = field(default=1, metadata=_spec("CPU threads for the kernels and torch", 1, 256))
    seed: int = field(
        default=0,
        metadata=_spec(
            "noise seed: a window's x_T comes from a generator seeded by (seed, newest stamp)", 0, 2**31 - 1
        ),
    )
    min_valid_points: int = field(
        default=1000, metadata=_spec("scans with fewer finite points are dropped (too_few_points)", 0, 10**8)
    )
    max_gap_s: float = field(
        default=0.0,
        metadata=_spec(
            "a forward stamp gap beyond this, or a jump back beyond it, resets the window; a stamp older than the "
            "newest by less is dropped as out of order (0 = auto: the window's span plus one scan period, 5 P)",
            0.0,
            86400.0,
        ),
    )
    max_scan_age_s: float = field(
        default=2.0,
        metadata=_spec(
            "the node drops a scan older than this on its own clock when processing starts (0 = never)", 0.0, 3600.0
        ),
    )
    ambiguity_threshold_m: float = field(
        default=5.0,
        metadata=_spec(
            "hypotheses spreading more than this (RMS distance from their mean, m) mark the estimate ambiguous",
            0.0,
            1.0e6,
        ),
    )
    sensor: str = field(
        default="",
        metadata=_spec("sensor preset whose ring elevations map rings to image rows (empty = the model's)"),
    )
    extrinsic: tuple[float, ...] = field(
        default=(),
        metadata=_spec("base -> sensor transform [x, y, z, qw, qx, qy, qz] (empty = the model file's)"),
    )
    image_dtype: str = field(
        default="float16",
        metadata=_spec(
            "range-image precision before encoding: float16 rounds as the training cache did (online equals "
            "offline evaluation), float32 keeps the projection's values",
            choices=IMAGE_DTYPES,
        ),
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            spec = f.metadata
            if f.type in ("int", int):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ConfigError(f"{f.name} must be an integer; found {v!r}")
            elif f.type in ("float", float):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"{f.name} must be a finite number; found {v!r}")
                object.__setattr__(self, f.name, float(v))
            if spec.get("min") is not None and getattr(self, f.name) < spec["min"]:
                raise ConfigError(f"{f.name} must be >= {spec['min']}; found {v!r}")
            if spec.get("max") is not None and getattr(self, f.name) > spec["max"]:
                raise ConfigError(f"{f.name} must be <= {spec['max']}; found {v!r}")
            if spec.get("choices") and v not in spec["choices"]:
                raise ConfigError(f"{f.name} must be one of {spec['choices']}; found {v!r}")
        if not isinstance(self.sensor, str):
            raise ConfigError(f"sensor must be a sensor preset name or empty; found {self.sensor!r}")
        ext = tuple(float(v) for v in self.extrinsic)
        if ext:
            if len(ext) != 7 or not all(math.isfinite(v) for v in ext):
                raise ConfigError(f"extrinsic must be empty or 7 finite numbers [x, y, z, qw, qx, qy, qz]; found {ext}")
            if abs(math.sqrt(sum(v * v for v in ext[3:])) - 1.0) > 1e-6:
                raise ConfigError(f"extrinsic's rotation (qw, qx, qy, qz) must be a unit quaternion; found {ext[3:]}")
        object.__setattr__(self, "extrinsic", ext)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> LocalizerSettings:
        """Settings from a mapping of field names (CLI flags, ROS parameters, YAML); unknown names are refused."""
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ConfigError(f"unknown localizer settings {unknown}; known: {names}")
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        return {
            f.name: (list(getattr(self, f.name)) if f.name == "extrinsic" else getattr(self, f.name))
            for f in fields(self)
        }


@dataclass(frozen=True)
class SettingSpec:
    """One field of :class:`LocalizerSettings` as a CLI flag or ROS parameter sees it."""

    name: str
    kind: str  # "int", "float", "str" or "float_list"
    default: Any
    description: str
    min: float | None
    max: float | None
    choices: tuple[str, ...]


def setting_specs() -> list[SettingSpec]:
    """The fields of :class:`LocalizerSettings` in declaration order, with their kinds, defaults and ranges."""
    kinds = {"int": "int", "float": "float", "str": "str", "tuple[float, ...]": "float_list"}
    out = []
    for f in fields(LocalizerSettings):
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        out.append(
            SettingSpec(
                f.name,
                kinds[str(f.type)],
                default,
                f.metadata["description"],
                f.metadata["min"],
                f.metadata["max"],
                f.metadata["choices"],
            )
        )
    return out
