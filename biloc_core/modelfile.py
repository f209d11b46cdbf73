"""Model files: one safetensors file that carries everything needed to use a trained localizer.

Layout: the tensors are the model's ``state_dict`` (parameters and persistent buffers); the safetensors metadata
holds ``format`` = "biloc-model/1" and ``biloc`` = one JSON document with

- ``model``: the architecture (:class:`~biloc_core.models.registry.ModelConfig` ``to_dict``);
- ``projection``: :class:`~biloc_core.projection.ProjectionConfig` ``to_dict`` (image size, FOV / row mode,
  channel normalisation, the sensor preset's name and its per-ring elevations in deg, vendor ring numbering: the
  ONE place the sensor is stored; files written before the inference seam also hold a ``sensor`` entry with the
  same elevations, which loading checks and drops);
- ``pose_frame``: the frame whose pose the model predicts, "base_link" or "sensor" (older files: in
  ``training_data``; absent there too: "base_link");
- ``extrinsic``: base_link -> sensor transform {"t": [x, y, z] m, "q": [w, x, y, z]};
- ``stamp_convention``: "start" or "end": whether the training clouds' header stamps mark the sweep start or end;
- ``pose_stats`` (translation mean / std, m) and ``map_origin`` ([x, y, z] m, float64);
- ``scan_period_s``: the recording's nominal scan period (windows pick frames by time with it);
- ``ddim_steps`` and ``hypotheses``: decode defaults (10 / 1 for Oxford, 15 for NCLT);
- ``training_data``: the training data's identity (free JSON: bag names, hashes, splits, ...);
- ``extra``: free JSON for other stages.

Loading validates every field and the tensors against the architecture and raises ModelFileError with what was
expected and what was found. Nothing is ever unpickled.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

import torch

from biloc_core import safetensors_io
from biloc_core.errors import BilocError, ModelFileError
from biloc_core.models.localizer import Localizer
from biloc_core.models.poses import PoseStats
from biloc_core.models.registry import ModelConfig, build_model
from biloc_core.projection import ProjectionConfig

FORMAT = "biloc-model/1"
STAMP_CONVENTIONS = ("start", "end")
POSE_FRAMES = ("base_link", "sensor")


@dataclass(frozen=True)
class ModelInfo:
    """Everything a model file carries besides the weights (see the module docstring for the fields)."""

    model: ModelConfig
    projection: ProjectionConfig
    extrinsic_t: tuple[float, float, float]
    extrinsic_q: tuple[float, float, float, float]
    stamp_convention: str
    pose_stats: PoseStats
    map_origin: tuple[float, float, float]
    scan_period_s: float
    ddim_steps: int
    hypotheses: int
    pose_frame: str = "base_link"
    training_data: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        def fail(msg: str) -> None:
            raise ModelFileError(msg)

        if not isinstance(self.projection, ProjectionConfig):
            try:
                object.__setattr__(self, "projection", ProjectionConfig.from_dict(dict(self.projection)))
            except BilocError as err:
                raise ModelFileError(f"projection settings are invalid: {err}") from err
            except (TypeError, ValueError) as err:
                raise ModelFileError(f"projection settings are malformed: {err}") from err
        if self.pose_frame not in POSE_FRAMES:
            fail(f"pose_frame must be one of {POSE_FRAMES}, found {self.pose_frame!r}")
        t = tuple(float(v) for v in self.extrinsic_t)
        q = tuple(float(v) for v in self.extrinsic_q)
        if len(t) != 3 or not all(math.isfinite(v) for v in t):
            fail(f"extrinsic translation must be 3 finite numbers, found {self.extrinsic_t}")
        if len(q) != 4 or abs(math.sqrt(sum(v * v for v in q)) - 1.0) > 1e-6:
            fail(f"extrinsic rotation must be a unit quaternion (w, x, y, z), found {self.extrinsic_q}")
        if self.stamp_convention not in STAMP_CONVENTIONS:
            fail(f"stamp_convention must be one of {STAMP_CONVENTIONS}, found {self.stamp_convention!r}")
        origin = tuple(float(v) for v in self.map_origin)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            fail(f"map_origin must be 3 finite numbers, found {self.map_origin}")
        if not (math.isfinite(float(self.scan_period_s)) and float(self.scan_period_s) > 0):
            fail(f"scan_period_s must be a positive number of seconds, found {self.scan_period_s}")
        if int(self.ddim_steps) < 1 or int(self.ddim_steps) > self.model.diffusion.timesteps:
            fail(f"ddim_steps must be in [1, {self.model.diffusion.timesteps}], found {self.ddim_steps}")
        if int(self.hypotheses) < 1:
            fail(f"hypotheses must be >= 1, found {self.hypotheses}")
        object.__setattr__(self, "extrinsic_t", t)
        object.__setattr__(self, "extrinsic_q", q)
        object.__setattr__(self, "map_origin", origin)
        object.__setattr__(self, "scan_period_s", float(self.scan_period_s))
        object.__setattr__(self, "ddim_steps", int(self.ddim_steps))
        object.__setattr__(self, "hypotheses", int(self.hypotheses))

    @property
    def sensor(self) -> str | None:
        """The sensor preset the model was trained on (None: not from a preset)."""
        return self.projection.sensor

    @property
    def ring_elevations_deg(self) -> tuple[float, ...] | None:
        """Elevation (deg) of each ring number of the training sensor (None for FOV-row models without rings)."""
        return self.projection.ring_elevations_deg

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.to_dict(),
            "projection": self.projection.to_dict(),
            "pose_frame": self.pose_frame,
            "extrinsic": {"t": list(self.extrinsic_t), "q": list(self.extrinsic_q)},
            "stamp_convention": self.stamp_convention,
            "pose_stats": self.pose_stats.to_dict(),
            "map_origin": list(self.map_origin),
            "scan_period_s": self.scan_period_s,
            "ddim_steps": self.ddim_steps,
            "hypotheses": self.hypotheses,
            "training_data": self.training_data,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelInfo:
        """Validate and build; ModelFileError names the missing or malformed field."""
        required = (
            "model",
            "projection",
            "extrinsic",
            "stamp_convention",
            "pose_stats",
            "map_origin",
            "scan_period_s",
            "ddim_steps",
            "hypotheses",
            "training_data",
        )
        if not isinstance(d, dict):
            raise ModelFileError(f"model metadata must be a JSON object, found {type(d).__name__}")
        missing = [k for k in required if k not in d]
        if missing:
            raise ModelFileError(f"model metadata lacks the fields {missing}; it has {sorted(d)}")
        try:
            model = ModelConfig.from_dict(d["model"])
        except (BilocError, TypeError, ValueError) as err:
            raise ModelFileError(f"model architecture config is invalid: {err}") from err
        try:
            stats = PoseStats.from_dict(d["pose_stats"])
        except (BilocError, KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"pose_stats must be {{'mean': [3], 'std': [3]}} with std > 0: {err}") from err
        try:
            ext = d["extrinsic"]
            training_data = dict(d["training_data"])
            info = cls(
                model=model,
                projection=dict(d["projection"]),
                pose_frame=d.get("pose_frame", training_data.get("pose_frame", "base_link")),
                extrinsic_t=tuple(ext["t"]),
                extrinsic_q=tuple(ext["q"]),
                stamp_convention=d["stamp_convention"],
                pose_stats=stats,
                map_origin=tuple(d["map_origin"]),
                scan_period_s=d["scan_period_s"],
                ddim_steps=d["ddim_steps"],
                hypotheses=d["hypotheses"],
                training_data=training_data,
                extra=dict(d.get("extra", {})),
            )
            old = d.get("sensor")  # files before the seam stored the sensor beside the projection as well
            if old is not None:
                rings = old.get("ring_elevations_deg")
                same = (old.get("preset") == info.sensor) and (
                    (rings is None) == (info.ring_elevations_deg is None)
                    and (rings is None or tuple(float(v) for v in rings) == info.ring_elevations_deg)
                )
                if not same:
                    raise ModelFileError(
                        f"the file's sensor entry {old} disagrees with its projection's sensor {info.sensor!r} / "
                        f"ring elevations {info.ring_elevations_deg}"
                    )
            return info
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ModelFileError(f"model metadata has a malformed field: {err!r}") from err


def save_model(path: str | os.PathLike, model: Localizer, info: ModelInfo) -> None:
    """Write ``model``'s weights and ``info`` atomically to ``path`` (safetensors)."""
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    safetensors_io.write_file(path, tensors, {"format": FORMAT, "biloc": json.dumps(info.to_dict())})


def read_model_info(path: str | os.PathLike) -> ModelInfo:
    """The validated metadata of a model file, without reading its tensors."""
    meta = safetensors_io.read_metadata(path, FORMAT, "model file")
    return ModelInfo.from_dict(safetensors_io.json_entry(meta, "biloc", path))


def load_checked_state(model: Any, tensors: dict[str, Any], source: str, what: str) -> None:
    """Load ``tensors`` into ``model`` after checking that names, shapes and dtypes match exactly.

    Raises:
        ModelFileError: naming ``source`` (the file) and ``what`` (the architecture or runtime expected).
    """
    own = model.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise ModelFileError(
            f"{source}: tensors do not match {what}: "
            f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    for k, v in own.items():
        if tuple(tensors[k].shape) != tuple(v.shape) or tensors[k].dtype != v.dtype:
            raise ModelFileError(
                f"{source}: tensor {k!r} is {tuple(tensors[k].shape)} {tensors[k].dtype}, "
                f"{what} expects {tuple(v.shape)} {v.dtype}"
            )
    model.load_state_dict(tensors)


def set_runtime_defaults(model: Any, info: ModelInfo) -> None:
    """Puts a loaded localizer (training model or deploy runtime) in eval mode with the pose statistics and decode
    defaults (DDIM steps, hypotheses K) of its file's ``info``: the one place every loader ends."""
    model.eval()
    model.pose_stats = info.pose_stats
    model.ddim_steps = info.ddim_steps
    model.hypotheses = info.hypotheses


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[Localizer, ModelInfo]:
    """Rebuild the localizer of a model file (eval mode, pose statistics and decode defaults set) and its info."""
    info = read_model_info(path)
    p = os.fspath(path)
    tensors = safetensors_io.read_tensors(p, device)
    try:
        model = build_model(info.model)
    except BilocError as err:
        raise ModelFileError(f"{p!r}: cannot build its architecture: {err}") from err
    load_checked_state(model, tensors, f"{p!r}", f"architecture {info.model.name!r}")
    model.to(device)
    set_runtime_defaults(model, info)
    return model, info
