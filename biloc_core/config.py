"""One configuration schema for training and evaluation recipes (``config/*.yaml``).

A recipe is a :class:`RunConfig` of sections (``data``, ``model``, ``train``, ``aux``, ``augment``, ``eval``); every
value has a dotted name (``train.lr``, ``aux.lambda1``) used by YAML files, ``--set NAME=VALUE`` overrides and the
JSON stored inside checkpoints. Sections are plain dataclasses with ``from_dict``/``to_dict`` that round-trip;
unknown keys and values of the wrong type raise :class:`~biloc_core.errors.ConfigError` naming the dotted key.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Union, get_args, get_origin, get_type_hints

import yaml

from biloc_core.errors import ConfigError

STAGES = ("teacher", "student")
LABEL_MODES = ("consistent", "diffloc")
POSE_FRAMES = ("base_link", "sensor")


@dataclass
class DataSection:
    """Where the frames come from.

    Attributes:
        bags: bag paths (ROS 1 files or ROS 2 directories) used for training; relative paths are taken from the
            recipe's ``root`` (the recipe file's directory unless set) - ``--bags`` on the CLI replaces them.
        val_bags: bags used for validation curves (never the test bags).
        cache_dir: frame-cache directory; default ``RUN_DIR/cache``.
        cloud_topic, pose_topic: topics; ``None`` picks the bag's only PointCloud2 / pose topic.
        sensor: sensor preset name (``biloc_core.sensors``) for ring-mode projection, or ``None``.
        projection: overrides of :class:`biloc_core.projection.ProjectionConfig` (dotted ``data.projection.*``).
        pose_frame: the frame whose pose is learned and scored: "base_link" or "sensor".
    """

    bags: list[str] = field(default_factory=list)
    val_bags: list[str] = field(default_factory=list)
    cache_dir: str | None = None
    cloud_topic: str | None = None
    pose_topic: str | None = None
    sensor: str | None = None
    projection: dict[str, Any] = field(default_factory=dict)
    pose_frame: str = "base_link"

    def __post_init__(self) -> None:
        if self.pose_frame not in POSE_FRAMES:
            raise ConfigError(f"data.pose_frame must be one of {POSE_FRAMES}; found {self.pose_frame!r}")


#: ``model.prediction`` values: what the denoiser outputs, the noise (DiffLoc) or the clean pose. Model files are
#: checked against the same values (``biloc_core.diffusion``).
PREDICTIONS = ("eps", "x0")


def check_prediction(prediction: str, what: str = "model.prediction") -> str:
    """``prediction`` if it is one of :data:`PREDICTIONS`, else a ConfigError naming ``what``."""
    if prediction not in PREDICTIONS:
        raise ConfigError(f"{what} must be one of {PREDICTIONS}; found {prediction!r}")
    return prediction


@dataclass
class ModelSection:
    """Model preset (``biloc_core.models.registry``) and its overrides; decoder sampling settings: DDIM steps, K
    hypotheses and ``x0_clip`` (c > 0 clamps each DDIM x0 estimate to c training standard deviations and valid
    rotations; 0 = off, DiffLoc; :mod:`biloc_core.diffusion`); ``prediction``: what the denoiser outputs and is
    trained on, "eps" (the noise, DiffLoc) or "x0" (the pose; carried in the model file).

    ``overrides`` merge into whatever preset is chosen; ``preset_overrides`` maps a preset name to overrides that
    apply only while that preset is the one chosen (``{diffloc-t: {backbone: {kwargs: {stem: patch}}}}``), so a
    student picked with ``--set model.preset=biloc-t`` does not inherit the teacher's backbone settings."""

    preset: str = "teacher-tiny"
    overrides: dict[str, Any] = field(default_factory=dict)
    preset_overrides: dict[str, Any] = field(default_factory=dict)
    ddim_steps: int = 10
    hypotheses: int = 1
    x0_clip: float = 0.0
    prediction: str = "eps"

    def __post_init__(self) -> None:
        check_prediction(self.prediction)
        for name, over in self.preset_overrides.items():
            if not isinstance(over, dict):
                raise ConfigError(f"model.preset_overrides.{name} must be a mapping of overrides; found {over!r}")
        if self.ddim_steps < 1 or self.hypotheses < 1:
            raise ConfigError(
                f"model.ddim_steps and model.hypotheses must be >= 1; found {self.ddim_steps}, {self.hypotheses}"
            )
        if not self.x0_clip >= 0:
            raise ConfigError(f"model.x0_clip must be >= 0 (0 = off); found {self.x0_clip}")

    def effective_overrides(self) -> dict[str, Any]:
        """``overrides`` with this preset's ``preset_overrides`` merged over them (nested dicts key by key)."""
        return deep_merge(self.overrides, self.preset_overrides.get(self.preset) or {})


def deep_merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` merged in: nested dicts merge key by key, other values replace."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


#: ``train.loss_weighting`` values: DiffLoc's uniform weight, or the x0-space floor
#: (:func:`biloc_core.train_step.timestep_weights`).
LOSS_WEIGHTINGS = ("uniform", "x0_floor")


@dataclass
class TrainSection:
    """Optimisation settings (paper: batch 50, AdamW lr 1e-3, warm-up then cosine per iteration, 200 epochs).

    Attributes:
        stage: "teacher" (real-valued model on the localization loss) or "student" (binary preset, optional aux).
        epochs: total epochs; warmup_epochs: linear warm-up length (DiffLoc: 5) in epochs (fractions allowed).
        batch_size: windows per step (global, over all DDP ranks).
        lr, weight_decay, betas: AdamW; binary latent weights get ``binary_weight_decay`` (BNN recipes: 0).
        min_lr_ratio: cosine floor as a fraction of lr.
        grad_clip: max global gradient norm (DiffLoc: 1.0); 0 disables.
        noise_scale: c >= 0 widens each window's training noise by a factor (1 + c u), u ~ U[0, 1) (the network
            predicts that noise; counters the 10-step DDIM chain's exposure bias, see ``Localizer.loss`` and
            test/test_models_overfit.py); 0 = DiffLoc's loss (default).
        loss_weighting: "uniform" (DiffLoc) or "x0_floor": each sample's L1 terms weighted by
            max(1, sqrt((1 - a_t) / a_t)), its x0-space error where the noise exceeds the signal (see
            ``biloc_core.train_step.timestep_weights``).
        noise_samples: S >= 1 (t, noise) draws per window per step, all on the same encoder pass (the decoder is
            a small part of a step's cost, so S > 1 gives it S times the signal per step; DiffLoc: 1).
        feature_standardisation: at the start of every epoch, set the decoder's feature standardisation to the
            per-channel mean and std of the current encoder's (eval-mode) features of ``feature_stat_frames``
            evenly spaced training frames: at epoch 0 as plain constants, later as a function-preserving
            re-parameterisation (``PoseDenoiser.set_feature_standardisation``). Without it a fresh encoder's
            nearly constant tokens are ignored by the decoder (docs/training.md). False = DiffLoc's plain input.
        feature_stat_frames: frames encoded for those statistics (>= 2).
        pose_head_weight: w >= 0; with w > 0 a training-only linear head regresses every distinct frame's
            normalised pose [t_norm, log q] from its encoder feature, and w times that L1 joins the loss (a
            PoseNet-style place signal for an encoder trained from scratch; docs/training.md). The head is not part
            of the model file. 0 = DiffLoc's loss (default).
        bf16: bf16 autocast on CPU (see docs/BENCHMARKS.md for where it helps).
        seed: seeds model init, window order, augmentation and dropout.
        teacher: path of the teacher run directory or checkpoint (student stage with aux, or teacher features).
        device: "cpu", "cuda" (the LOCAL_RANK GPU under torchrun) or "auto" (CUDA when present).
        max_steps_per_epoch: cap on steps per epoch (0 = all windows), for CPU-scale runs and tests.
        log_every: steps between metrics lines; val_every: epochs between validation passes (0 = never).
    """

    stage: str = "teacher"
    epochs: int = 200
    warmup_epochs: float = 5.0
    batch_size: int = 50
    lr: float = 1e-3
    weight_decay: float = 0.01
    binary_weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0
    noise_scale: float = 0.0
    noise_samples: int = 1
    loss_weighting: str = "uniform"
    feature_standardisation: bool = True
    feature_stat_frames: int = 256
    pose_head_weight: float = 0.0
    bf16: bool = False
    seed: int = 0
    teacher: str | None = None
    device: str = "cpu"
    max_steps_per_epoch: int = 0
    log_every: int = 1
    val_every: int = 1

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ConfigError(f"train.stage must be one of {STAGES}; found {self.stage!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"train.epochs and train.batch_size must be >= 1; found {self.epochs}, {self.batch_size}")
        if self.lr <= 0:
            raise ConfigError(f"train.lr must be > 0; found {self.lr}")
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise ConfigError(f"train.loss_weighting must be one of {LOSS_WEIGHTINGS}; found {self.loss_weighting!r}")
        if self.noise_samples < 1:
            raise ConfigError(f"train.noise_samples must be >= 1; found {self.noise_samples}")
        if not self.pose_head_weight >= 0:
            raise ConfigError(f"train.pose_head_weight must be >= 0; found {self.pose_head_weight}")
        if self.feature_stat_frames < 2:
            raise ConfigError(f"train.feature_stat_frames must be >= 2; found {self.feature_stat_frames}")


@dataclass
class AuxSection:
    """The auxiliary objective of Eq. 12 (docs/objectives.md); student stage only."""

    enabled: bool = False
    lambda1: float = 0.8
    lambda2: float = 0.05
    stop_fraction: float = 0.4
    mask_form: str = "residual"
    sinkhorn_eps: float = 0.1
    sinkhorn_iters: int = 50
    pose_scale_m: float = 10.0
    pose_scale_deg: float = 30.0
    unrolled: bool = True


@dataclass
class AugmentSection:
    """Rigid augmentation of the points before projection (``biloc_core.augment``).

    Attributes:
        enabled: apply augmentation to training frames.
        copies: augmented copies of every training frame made at cache build (the cache stores range images).
        label_mode: "consistent" (label R_gt R_aug^T, translation moved) or "diffloc" (R_aug R_gt, t unchanged).
        p_translate, translate_m: probability and per-axis ranges [(lo, hi)] x 3 in metres (DiffLoc's defaults).
        p_rotate, roll_deg, pitch_deg, yaw_deg: probability and symmetric ranges in degrees.
    """

    enabled: bool = False
    copies: int = 1
    label_mode: str = "consistent"
    p_translate: float = 0.5
    translate_m: list[list[float]] = field(default_factory=lambda: [[-5.0, 5.0], [-3.0, 3.0], [-1.0, 0.0]])
    p_rotate: float = 0.5
    roll_deg: float = 5.0
    pitch_deg: float = 5.0
    yaw_deg: float = 45.0

    def __post_init__(self) -> None:
        if self.label_mode not in LABEL_MODES:
            raise ConfigError(f"augment.label_mode must be one of {LABEL_MODES}; found {self.label_mode!r}")
        if self.copies < 0:
            raise ConfigError(f"augment.copies must be >= 0; found {self.copies}")


@dataclass
class EvalSection:
    """Evaluation settings: hypotheses K, the seen/novel rule, and the pose frame scored."""

    hypotheses: int = 1
    seen_radius_m: float = 5.0
    seen_heading_deg: float = 30.0
    pose_frame: str = "base_link"
    batch_size: int = 32

    def __post_init__(self) -> None:
        if self.hypotheses < 1 or self.batch_size < 1:
            raise ConfigError(
                f"eval.hypotheses and eval.batch_size must be >= 1; found {self.hypotheses}, {self.batch_size}"
            )
        if self.pose_frame not in POSE_FRAMES:
            raise ConfigError(f"eval.pose_frame must be one of {POSE_FRAMES}; found {self.pose_frame!r}")


@dataclass
class RunConfig:
    """A whole recipe."""

    name: str = "run"
    root: str | None = None
    data: DataSection = field(default_factory=DataSection)
    model: ModelSection = field(default_factory=ModelSection)
    train: TrainSection = field(default_factory=TrainSection)
    aux: AuxSection = field(default_factory=AuxSection)
    augment: AugmentSection = field(default_factory=AugmentSection)
    eval: EvalSection = field(default_factory=EvalSection)

    def __post_init__(self) -> None:
        if self.model.prediction == "x0" and self.train.loss_weighting != "uniform":
            raise ConfigError(
                f"train.loss_weighting {self.train.loss_weighting!r} weighs a noise loss by its x0 error; with "
                "model.prediction x0 the loss is already in x0 space: use uniform"
            )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        return _build(cls, d, "")

    def to_dict(self) -> dict[str, Any]:
        return _dump(self)

    def flat(self) -> dict[str, Any]:
        """All values by dotted name (``{"train.lr": 0.001, ...}``); dict-valued fields stay whole."""
        out: dict[str, Any] = {}
        for section, value in self.to_dict().items():
            if isinstance(value, dict):
                for k, v in value.items():
                    out[f"{section}.{k}"] = v
            else:
                out[section] = value
        return out

    def with_overrides(self, items: list[str]) -> RunConfig:
        """A copy with ``NAME=VALUE`` items applied (VALUE parsed as YAML: ``train.lr=1e-4``, ``data.bags=[a, b]``)."""
        d = self.to_dict()
        for item in items:
            if "=" not in item:
                raise ConfigError(f"override must look like NAME=VALUE; found {item!r}")
            name, raw = item.split("=", 1)
            try:
                value = yaml.safe_load(raw)
            except yaml.YAMLError as err:
                problem = str(err).splitlines()[0]
                raise ConfigError(
                    f"--set {item!r}: the value is not valid YAML ({problem}); quote it as a YAML string, e.g. "
                    f"{name}='\"...\"', or write lists as [a, b] and mappings as {{key: value}}"
                ) from err
            keys = name.strip().split(".")
            node = d
            for k in keys[:-1]:
                if not isinstance(node, dict) or k not in node:
                    raise ConfigError(f"unknown config key {name!r}")
                node = node[k]
            if not isinstance(node, dict) or (keys[-1] not in node and not _is_open_dict(keys)):
                raise ConfigError(f"unknown config key {name!r}")
            node[keys[-1]] = value
        return RunConfig.from_dict(d)


def _is_open_dict(keys: list[str]) -> bool:
    return keys[:2] in (["data", "projection"], ["model", "overrides"], ["model", "preset_overrides"]) and len(
        keys
    ) in (3, 4)


#: Dotted names whose values are paths (a string or a list of strings). Inside a recipe file they resolve from the
#: recipe's ``root``; given on the command line (``--set``) they resolve from the working directory.
PATH_KEYS = ("root", "data.bags", "data.val_bags", "data.cache_dir", "train.teacher")


def cwd_overrides(items: list[str], cwd: str | os.PathLike | None = None) -> list[str]:
    """Command-line ``NAME=VALUE`` items with the relative paths of :data:`PATH_KEYS` made absolute against ``cwd``
    (default: the working directory), so ``--set train.teacher=runs/teacher`` means ./runs/teacher whatever the
    recipe's folder. Other items pass through unchanged (malformed ones are reported by ``with_overrides``)."""
    base = os.path.abspath(cwd or os.getcwd())
    out = []
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or name.strip() not in PATH_KEYS:
            out.append(item)
            continue
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            out.append(item)
            continue

        def absolute(v: Any) -> Any:
            return os.path.normpath(os.path.join(base, v)) if isinstance(v, str) and v else v

        value = [absolute(v) for v in value] if isinstance(value, list) else absolute(value)
        out.append(f"{name.strip()}={json.dumps(value)}")
    return out


def splits_overrides(data_dir: str | os.PathLike) -> list[str]:
    """``data.bags`` / ``data.val_bags`` (absolute) from ``DATA_DIR/splits.yaml``, as ``biloc simulate`` and ``biloc
    convert`` write it: the train split trains, the validation split (sim-town; none for NCLT / Oxford)
    validates; test bags are never used in training."""
    path = os.path.join(os.fspath(data_dir), "splits.yaml")
    try:
        with open(path, encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
    except FileNotFoundError as err:
        raise ConfigError(
            f"--data {os.fspath(data_dir)!r} holds no splits.yaml; give the folder `biloc simulate --out` or "
            "`biloc convert ... --out` wrote"
        ) from err
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"cannot read {path!r}: {err}") from err
    if not isinstance(doc, dict) or not isinstance(doc.get("train"), list) or not doc["train"]:
        raise ConfigError(f"{path!r} names no training bags (expected a non-empty list under 'train')")
    base = os.path.abspath(data_dir)

    def bags(split: str) -> list[str]:
        names = doc.get(split) or []
        if not isinstance(names, list):
            raise ConfigError(f"{path!r}: {split!r} must be a list of bag folders; found {names!r}")
        return [os.path.normpath(os.path.join(base, str(n))) for n in names]

    return [f"data.bags={json.dumps(bags('train'))}", f"data.val_bags={json.dumps(bags('validation'))}"]


def load_config(
    path: str | os.PathLike,
    overrides: list[str] | None = None,
    data_dir: str | os.PathLike | None = None,
    cwd: str | os.PathLike | None = None,
) -> RunConfig:
    """Read a YAML recipe; ``root`` defaults to the file's directory (relative paths in the file resolve from it).

    Args:
        overrides: command-line ``NAME=VALUE`` items; their paths (:data:`PATH_KEYS`) resolve from ``cwd``
            (default: the working directory), not from the recipe's folder.
        data_dir: a folder with ``splits.yaml`` (``biloc simulate`` / ``convert`` output) replacing the recipe's
            ``data.bags`` and ``data.val_bags`` (applied before ``overrides``); unless the recipe sets
            ``data.cache_dir``, the frame cache goes to ``DATA_DIR/cache``, shared by the runs on that data.
    """
    try:
        with open(path, encoding="utf-8") as fh:
            d = yaml.safe_load(fh) or {}
    except OSError as err:
        raise ConfigError(f"cannot read recipe {os.fspath(path)!r}: {err}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"recipe {os.fspath(path)!r} is not valid YAML: {' '.join(str(err).split())}") from err
    if not isinstance(d, dict):
        raise ConfigError(f"recipe {os.fspath(path)!r} must be a mapping; found {type(d).__name__}")
    d.setdefault("root", os.path.dirname(os.path.abspath(path)))
    cfg = RunConfig.from_dict(d)
    items = cwd_overrides(overrides or [], cwd)
    if data_dir is not None:
        cache = os.path.abspath(os.path.join(data_dir, "cache"))
        shared = [] if cfg.data.cache_dir else [f"data.cache_dir={json.dumps(cache)}"]
        items = splits_overrides(data_dir) + shared + items
    return cfg.with_overrides(items) if items else cfg


def resolve_path(cfg: RunConfig, path: str) -> str:
    """A recipe path made absolute against ``cfg.root`` (absolute paths pass through)."""
    if os.path.isabs(path) or cfg.root is None:
        return path
    return os.path.normpath(os.path.join(cfg.root, path))


# --- generic dataclass <-> dict with type checks ---------------------------------------------------------------


def _dump(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _dump(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_dump(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _dump(v) for k, v in obj.items()}
    return obj


def _build(cls: type, d: Any, prefix: str) -> Any:
    if not isinstance(d, dict):
        raise ConfigError(f"{prefix or 'config'} must be a mapping; found {d!r}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        where = f"in {prefix.rstrip('.')}" if prefix else "at the top level"
        raise ConfigError(f"unknown config keys {unknown} {where}; known: {sorted(names)}")
    kwargs = {k: _coerce(hints[k], v, prefix + k) for k, v in d.items()}
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(f"bad {prefix.rstrip('.') or 'config'}: {err}") from err


def _coerce(tp: Any, v: Any, name: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, name + ".")
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if v is None:
            if type(None) in args:
                return None
            raise ConfigError(f"{name} must not be null")
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, v, name)
            except ConfigError:
                continue
        raise ConfigError(f"{name}: expected {tp}, found {v!r}")
    if origin is list:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{name}: expected a list, found {v!r}")
        (item,) = get_args(tp) or (Any,)
        return [_coerce(item, x, f"{name}[{i}]") for i, x in enumerate(v)]
    if origin is dict:
        if not isinstance(v, dict):
            raise ConfigError(f"{name}: expected a mapping, found {v!r}")
        return dict(v)
    if tp is Any or tp is typing.Any:
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{name}: expected true/false, found {v!r}")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{name}: expected an integer, found {v!r}")
        return v
    if tp is float:
        if isinstance(v, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                return float(v)
            except ValueError:
                pass
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{name}: expected a number, found {v!r}")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"{name}: expected a string, found {v!r}")
        return v
    return v
