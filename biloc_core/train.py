"""Training from bags: the teacher stage and the student stage (any preset, with or without the auxiliary objective).

The loop reads top to bottom in :func:`train`:

1. results folder ``RUN_DIR``: ``config.yaml`` (the recipe as used), ``git.json`` (commit of the code),
   ``metrics.jsonl`` (one line per step and per epoch), ``checkpoint.safetensors`` (every epoch, atomic),
   ``best.safetensors`` (lowest validation position error);
2. the frame cache (built once; bags already cached are skipped) and the windows (``biloc_core.data``);
3. the model from its preset, with the training poses' statistics;
4. student + auxiliary objective: offline teacher features, computed ONCE per cached frame with the teacher
   checkpoint and stored beside the cache (``<cache>/<bag>/teacher-<id>.npy``); the student never runs the teacher;
5. AdamW + linear warm-up + cosine per iteration, gradient clipping, optional bf16 autocast;
6. each step encodes every distinct frame of the batch once (a frame is the newest of one window and an older
   frame of others) and gathers the window features from them;
7. torch.distributed: under ``torchrun`` (WORLD_SIZE > 1) the model is wrapped in DistributedDataParallel, windows
   are split by DistributedSampler, the global batch is ``train.batch_size`` and only rank 0 writes files.

Randomness is reproducible and independent of how a batch is split over ranks: the window order comes from
DistributedSampler(seed, epoch), and the diffusion timestep and noise of every window from its own generator
seeded by (seed, epoch, window index). Dropout / drop-path use the global torch RNG, saved in checkpoints; a run
killed and resumed repeats the interrupted epoch from the last checkpoint and reproduces the uninterrupted losses.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import nn

from biloc_core.augment import build_augmented_copies
from biloc_core.bags.reader import require_clouds
from biloc_core.checkpoint import (
    BEST,
    CHECKPOINT,
    Checkpoint,
    capture_rng,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from biloc_core.config import RunConfig, deep_merge, resolve_path
from biloc_core.data.cache import CacheSettings, FrameCache, build_cache, frame_poses
from biloc_core.data.windows import window_indices
from biloc_core.devices import resolve_device
from biloc_core.errors import CacheError, ConfigError, ModelFileError
from biloc_core.geometry import pose_errors
from biloc_core.inference import decode_windows, encode_frames, load_localizer, resolve_checkpoint
from biloc_core.modelfile import ModelInfo
from biloc_core.models.localizer import Localizer
from biloc_core.models.poses import PoseStats
from biloc_core.models.registry import ModelConfig, backbone_class, build_model, get_config
from biloc_core.objectives import AuxiliaryObjective, aux_active, stop_epoch_for
from biloc_core.optim import WarmupCosine, build_adamw
from biloc_core.projection import ProjectionConfig
from biloc_core.retrieval import nearest_by_feature
from biloc_core.run_folder import METRICS, MetricsLog, git_description
from biloc_core.seeding import mix_seed
from biloc_core.train_step import TrainModule, localization_loss, window_noise

POSE_HEAD = "pose_head"  # checkpoint ``extra`` prefix of the training-only pose head


# --- model and data setup ---------------------------------------------------------------------------------------


def model_config_from(cfg: RunConfig) -> ModelConfig:
    """The registry preset ``model.preset`` with ``model.overrides`` and that preset's ``model.preset_overrides``
    merged in (nested dicts merge key by key)."""
    base = get_config(cfg.model.preset).to_dict()
    merged = deep_merge(base, cfg.model.effective_overrides())
    merged["diffusion"]["ddim_steps"] = cfg.model.ddim_steps
    merged["diffusion"]["hypotheses"] = cfg.model.hypotheses
    merged["diffusion"]["x0_clip"] = cfg.model.x0_clip
    merged["diffusion"]["prediction"] = cfg.model.prediction
    return ModelConfig.from_dict(merged)


def check_recipe(cfg: RunConfig) -> None:
    """Everything about a recipe that can be refused before any cache is built: the stage / teacher combination,
    the model preset and overrides (the model config is built), the sensor preset and projection, and that every
    training and validation bag and the teacher exist, and that every bag has the cloud topic with scans on it.
    Raises ConfigError, CacheError, TopicError or ModelFileError."""
    tc = cfg.train
    if not cfg.data.bags:
        raise ConfigError("no training bags: set data.bags in the recipe, or pass --bags or --data")
    if cfg.aux.enabled and tc.stage != "student":
        raise ConfigError("aux.enabled needs train.stage: student")
    if cfg.aux.enabled and not tc.teacher:
        raise ConfigError(
            "the auxiliary objective needs train.teacher (a teacher run directory or checkpoint): "
            "--set train.teacher=RUN_DIR"
        )
    backbone_class(model_config_from(cfg).backbone)  # ConfigError: an argument the backbone does not take
    cache_settings_from(cfg)
    stop_epoch_for(tc.epochs, cfg.aux.stop_fraction)
    for what, bags in (("training", cfg.data.bags), ("validation", cfg.data.val_bags)):
        missing = [p for p in (resolve_path(cfg, b) for b in bags) if not os.path.exists(p)]
        if missing:
            raise CacheError(
                f"{what} bags not found: {missing} (recipe paths resolve from {cfg.root}, command-line paths from "
                "the working directory)"
            )
        for b in bags:
            require_clouds(resolve_path(cfg, b), cfg.data.cloud_topic)  # TopicError: no clouds to train on
    if tc.teacher:
        teacher = resolve_path(cfg, tc.teacher)
        if not os.path.exists(teacher):
            raise ModelFileError(f"teacher {teacher!r} does not exist; train the teacher first or fix train.teacher")
        resolve_checkpoint(teacher)


def recipe_warnings(cfg: RunConfig) -> list[str]:
    """Settings that train but probably not as meant (the CLI prints them): an auxiliary objective whose stop
    epoch rounds to 0, so its gradient never reaches the backbone."""
    out = []
    if cfg.aux.enabled and stop_epoch_for(cfg.train.epochs, cfg.aux.stop_fraction) == 0:
        out.append(
            f"aux.stop_fraction {cfg.aux.stop_fraction} of train.epochs {cfg.train.epochs} rounds to epoch 0: the "
            "auxiliary gradient never reaches the backbone (only its head trains); raise train.epochs or "
            "aux.stop_fraction"
        )
    return out


def cache_settings_from(cfg: RunConfig) -> CacheSettings:
    """Cache settings of a recipe: projection from the sensor preset (ring rows) or defaults, plus overrides."""
    if cfg.data.sensor:
        proj = ProjectionConfig.for_sensor(cfg.data.sensor, **cfg.data.projection)
    else:
        proj = ProjectionConfig.from_dict(cfg.data.projection)
    return CacheSettings(projection=proj, cloud_topic=cfg.data.cloud_topic, pose_topic=cfg.data.pose_topic)


def open_cache(
    cfg: RunConfig, bags: list[str], cache_dir: str, build: bool, progress: Callable[[int], None] | None = None
) -> FrameCache:
    """Build (when ``build``) and open the cache of ``bags`` in order; ``progress`` gets the clouds read."""
    settings = cache_settings_from(cfg)
    paths = [resolve_path(cfg, b) for b in bags]
    missing = [p for p in paths if not os.path.exists(p)]
    if missing:
        raise CacheError(f"bags not found: {missing}")
    if build:
        build_cache(paths, cache_dir, settings, progress)
    return FrameCache.open(cache_dir, paths, settings)


def augmented_parts(cfg: RunConfig, cache_dir: str) -> list:
    """The augmented copies of the training bags (``augment.*``), built once beside the plain cache."""
    a = cfg.augment
    params = {
        "p_translate": a.p_translate,
        "translate_m": tuple(tuple(r) for r in a.translate_m),
        "p_rotate": a.p_rotate,
        "roll_deg": a.roll_deg,
        "pitch_deg": a.pitch_deg,
        "yaw_deg": a.yaw_deg,
    }
    bags = [resolve_path(cfg, b) for b in cfg.data.bags]
    return build_augmented_copies(
        bags, cache_dir, cache_settings_from(cfg), a.copies, cfg.train.seed, a.label_mode, params
    )


# --- offline teacher features -----------------------------------------------------------------------------------


@dataclass
class TeacherFeatures:
    """Teacher tokens of every frame of a cache, standardised with the training frames' statistics.

    features: (N, Dt) float32 standardised; mean, std: (Dt,) float32 of the raw tokens; ident: teacher identity.
    """

    features: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    ident: str


def teacher_identity(path: str) -> str:
    st = os.stat(path)
    return hashlib.sha1(f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:12]


def model_info_for(
    cfg: RunConfig, cache: FrameCache, mcfg: ModelConfig, stats: PoseStats, teacher: str | None
) -> ModelInfo:
    """The model-file metadata of a run (stored in every checkpoint, so a checkpoint alone rebuilds the model)."""
    first = cache.bags[0].meta
    proj = cache.projection
    convention = first.get("stamp_convention")
    return ModelInfo(
        model=mcfg,
        projection=proj,
        pose_frame=cfg.data.pose_frame,
        extrinsic_t=tuple(first["extrinsic"]["t"]),
        extrinsic_q=tuple(first["extrinsic"]["q"]),
        stamp_convention=convention if convention in ("start", "end") else "start",
        pose_stats=stats,
        map_origin=(0.0, 0.0, 0.0),
        scan_period_s=float(np.median([b.scan_period_s for b in cache.bags])),
        ddim_steps=mcfg.diffusion.ddim_steps,
        hypotheses=mcfg.diffusion.hypotheses,
        training_data={
            "bags": [b.name for b in cache.bags],
            "bag_paths": [b.meta["source"]["path"] for b in cache.bags],
            "cache_keys": [b.key for b in cache.bags],
            "cloud_topic": cfg.data.cloud_topic,
            "pose_topic": cfg.data.pose_topic,
            "stamp_convention_measured": convention,
        },
        extra={"stage": cfg.train.stage, "preset": cfg.model.preset, "teacher": teacher, "aux": cfg.aux.enabled},
    )


@torch.no_grad()
def teacher_features(
    teacher_path: str,
    cache: FrameCache,
    train_frames: np.ndarray,
    batch_size: int = 16,
    device: torch.device | str = "cpu",
) -> TeacherFeatures:
    """Compute (or load) the teacher tokens of every cached frame; stored as ``<bag dir>/teacher-<id>.npy``.

    Args:
        teacher_path: teacher checkpoint (or run directory).
        cache: the frames (training and, where present, augmented copies).
        train_frames: global indices of the frames whose statistics standardise the tokens.
    """
    path = resolve_checkpoint(teacher_path)
    ident = teacher_identity(path)
    model: Localizer | None = None
    parts = []
    for part in cache.bags:
        f = part.path / f"teacher-{ident}.npy"
        if not f.exists():
            if model is None:
                model, info = load_localizer(path)
                if info.projection != cache.projection:
                    raise ConfigError(
                        f"teacher {path!r} was trained on other range images ({info.projection.to_dict()}) "
                        f"than this cache "
                        f"({cache.projection.to_dict()}); use the teacher's data settings"
                    )
                model.to(device)
            feats = []
            for s in range(0, len(part), batch_size):
                idx = range(s, min(s + batch_size, len(part)))
                imgs = torch.from_numpy(np.stack([part.image(i)[0] for i in idx])).to(device)
                feats.append(model.encode(imgs).float().cpu().numpy())
            tmp = part.path / f"teacher-{ident}.tmp-{os.getpid()}.npy"  # per process: runs may share a cache
            np.save(tmp, np.concatenate(feats).astype(np.float32))
            os.replace(tmp, f)
        parts.append(np.load(f))
    raw = np.concatenate(parts)
    sel = raw[train_frames]
    mean = sel.mean(0).astype(np.float32)
    std = np.maximum(sel.std(0), 1e-6).astype(np.float32)
    return TeacherFeatures(((raw - mean) / std).astype(np.float32), mean, std, ident)


# --- one training step --------------------------------------------------------------------------------------------


@torch.no_grad()
def refresh_feature_standardisation(
    model: Localizer,
    cache: FrameCache,
    frames: np.ndarray,
    n_frames: int,
    batch_size: int,
    preserve: bool,
    dd: _Dist,
    features: torch.Tensor | None = None,
) -> float:
    """Set the decoder's feature standardisation from the eval-mode features of up to ``n_frames`` evenly spaced
    ``frames`` (global indices); returns the mean over channels of the raw per-channel std (logged: a falling value
    shows the encoder's tokens collapsing). Rank 0 computes, the others receive (ranks keep equal weights).

    ``features``: (n, D) those frames' eval-mode features already computed with the current weights (the previous
    epoch's validation encodes the same frames as its retrieval reference), used instead of encoding them again.
    """
    device = next(model.parameters()).device
    stats = torch.zeros(2, model.feature_dim, device=device)
    if dd.main:
        sel = _evenly_spaced(frames, n_frames)
        f = features if features is not None else encode_eval(model, cache, sel, batch_size)
        stats[0] = f.mean(dim=0)
        stats[1] = f.std(dim=0)
    if dd.world > 1:
        dist.broadcast(stats, 0)
    std = stats[1].clamp_min(max(float(stats[1].mean()) * 1e-3, 1e-8))  # a dead channel stays finite
    model.denoiser.set_feature_standardisation(stats[0], std, preserve=preserve)
    return float(stats[1].mean())


@torch.no_grad()
def encode_eval(model: Localizer, cache: FrameCache, frames: np.ndarray, batch_size: int) -> torch.Tensor:
    """(n, D) eval-mode frame features of ``frames`` (global cache indices), in batches of ``batch_size``; the
    model's train / eval mode is restored."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    f = encode_frames(
        lambda x: model.encode(x.to(device)), lambda idx: cache.images(frames[idx]), frames.size, batch_size
    )
    model.train(was_training)
    return f


def _evenly_spaced(frames: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` evenly spaced entries of ``frames`` (all of them when there are fewer), first and last kept."""
    return frames[np.linspace(0, frames.size - 1, min(n, frames.size)).round().astype(np.int64)]


# --- the loop -----------------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """Where a run left its files and what it reached."""

    run_dir: Path
    epochs_done: int
    global_step: int
    best_val_t_m: float | None
    last_metrics: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_dist(device: torch.device) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _float(v: Any) -> float:
    return float(v.detach().float().item()) if isinstance(v, torch.Tensor) else float(v)


def train(
    cfg: RunConfig,
    run_dir: str | os.PathLike,
    bags: list[str] | None = None,
    resume: bool = False,
    on_step: Callable[[dict[str, Any]], None] | None = None,
    stop_after_epochs: int | None = None,
    on_cache: Callable[[int], None] | None = None,
) -> TrainResult:
    """Run (or resume) one training stage as configured.

    Args:
        cfg: the recipe. run_dir: results folder (created). bags: training bags replacing ``cfg.data.bags``.
        resume: continue from ``run_dir/checkpoint.safetensors`` (a finished run returns at once).
        on_step: called on rank 0 after every step with that step's metrics (the CLI's progress bar).
        stop_after_epochs: return after this many epochs of this call (the schedule still spans all epochs).
        on_cache: called with the number of clouds read while the frame cache is built (a progress bar).
    """
    device = resolve_device(cfg.train.device)
    dd = _init_dist(device)
    run = Path(run_dir)
    if bags:
        cfg = cfg.with_overrides([f"data.bags={json.dumps([os.path.abspath(b) for b in bags])}"])
    check_recipe(cfg)
    tc = cfg.train
    if tc.batch_size % dd.world:
        raise ConfigError(f"train.batch_size {tc.batch_size} is not divisible by {dd.world} ranks")
    ckpt_path = run / CHECKPOINT
    if not resume and ckpt_path.exists():  # checked on every rank (shared file system), so no rank waits alone
        raise ConfigError(f"{run} already holds a run; pass --resume to continue it or pick another --out")
    if dd.main:
        run.mkdir(parents=True, exist_ok=True)
        if not (resume and ckpt_path.exists()):  # a resumed run keeps the files it started with (checked below)
            (run / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
            (run / "git.json").write_text(json.dumps(git_description(), indent=1) + "\n")
    cache_dir = cfg.data.cache_dir and resolve_path(cfg, cfg.data.cache_dir) or str(run / "cache")

    # data: rank 0 builds (plain cache, augmented copies), the others wait and open
    for phase in ("build", "open"):
        if (phase == "build") == dd.main:
            plain = open_cache(cfg, cfg.data.bags, cache_dir, build=dd.main, progress=on_cache)
            val_cache = (
                open_cache(cfg, cfg.data.val_bags, cache_dir, build=dd.main, progress=on_cache)
                if cfg.data.val_bags
                else None
            )
            cache = plain
            if cfg.augment.enabled and cfg.augment.copies > 0:
                cache = FrameCache(plain.bags + augmented_parts(cfg, cache_dir))
        if phase == "build" and dd.world > 1:
            dist.barrier()
    windows, _ = window_indices(cache)
    # up to feature_stat_frames evenly spaced real frames: the feature standardisation's statistics and the
    # validation's feature-retrieval reference
    stat_frames = _evenly_spaced(np.unique(window_indices(plain)[0]), tc.feature_stat_frames)
    if windows.shape[0] < tc.batch_size:
        raise CacheError(f"{windows.shape[0]} training windows; need at least batch_size = {tc.batch_size}")
    t_all, q_all = frame_poses(cache, cfg.data.pose_frame)
    stats = PoseStats.from_translations(frame_poses(plain, cfg.data.pose_frame)[0])  # statistics of the real poses

    # teacher features, before any seeding: computing them (a cold cache builds the teacher, which draws from the
    # global RNG) must not shift the student's random streams, so a run is the same on a cold or warm cache
    tf: TeacherFeatures | None = None
    if cfg.aux.enabled:
        if dd.main:
            tf = teacher_features(resolve_path(cfg, tc.teacher), cache, np.unique(windows), device=device)
        if dd.world > 1:
            dist.barrier()
        if not dd.main:
            tf = teacher_features(resolve_path(cfg, tc.teacher), cache, np.unique(windows), device=device)

    # model
    torch.manual_seed(tc.seed)
    mcfg = model_config_from(cfg)
    model = build_model(mcfg).to(device)
    model.pose_stats = stats
    torch.manual_seed(mix_seed(tc.seed, 1, dd.rank))  # dropout / drop-path stream of this rank (DDP syncs the init)
    poses_norm = torch.from_numpy(stats.encode(t_all, q_all).astype(np.float32))  # (N, 6)
    t_centred = torch.from_numpy((t_all - np.asarray(stats.mean)).astype(np.float32))  # metres, float32-safe
    q_t = torch.from_numpy(q_all.astype(np.float32))

    aux = None
    if tf is not None:
        a = cfg.aux
        aux = AuxiliaryObjective(
            model.feature_dim,
            tf.features.shape[1],
            a.lambda1,
            a.lambda2,
            a.mask_form,
            a.sinkhorn_eps,
            a.sinkhorn_iters,
            a.pose_scale_m,
            a.pose_scale_deg,
            a.unrolled,
        )
    if aux is not None:
        aux.to(device)
    module = TrainModule(model, aux, tc.loss_weighting, tc.pose_head_weight)
    net: nn.Module = module
    if dd.world > 1:
        net = nn.parallel.DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)

    steps_per_epoch = windows.shape[0] // tc.batch_size
    if tc.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, tc.max_steps_per_epoch)
    total_steps = steps_per_epoch * tc.epochs
    opt = build_adamw([module], tc.lr, tc.weight_decay, tc.binary_weight_decay, tuple(tc.betas))
    sched = WarmupCosine(opt, total_steps, int(round(tc.warmup_epochs * steps_per_epoch)), tc.min_lr_ratio)
    stop_epoch = stop_epoch_for(tc.epochs, cfg.aux.stop_fraction)

    model_config = model_info_for(cfg, plain, mcfg, stats, tf.ident if tf is not None else None).to_dict()

    start_epoch, global_step, best = 0, 0, math.inf
    if resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path)
        changed = _config_diff(_comparable(ck.config), _comparable(cfg.to_dict()))
        if changed:
            hint = (
                "; a run is not extended in place (its learning-rate schedule spans train.epochs): train a new run "
                "into another --out with the larger train.epochs"
                if any(c.startswith("train.epochs:") for c in changed)
                else "; resume with the recipe and --set values it was started with, or pick another --out"
            )
            raise ConfigError(f"{run} was started with another recipe; changed values: {changed}{hint}")
        model.load_state_dict(ck.model)
        if aux is not None:
            aux.load_state_dict(ck.aux)
        if module.pose_head is not None:
            module.pose_head.load_state_dict(_unprefixed(ck.extra, POSE_HEAD))
        opt.load_state_dict(ck.optimizer)
        sched.load_state_dict(ck.scheduler)
        restore_rng(ck.rng)
        own = ck.rng.get("gen", {}).get(f"torch_rank{dd.rank}")
        if own is not None:  # every rank continues its own dropout stream
            torch.set_rng_state(own)
        start_epoch = int(ck.progress["epochs_done"])
        global_step = int(ck.progress["global_step"])
        best = float(ck.progress.get("best_val_t_m") or math.inf)
    metrics = MetricsLog(run / METRICS, dd.main, global_step if resume else None)

    sampler = torch.utils.data.DistributedSampler(
        range(windows.shape[0]), num_replicas=dd.world, rank=dd.rank, shuffle=True, seed=tc.seed, drop_last=True
    )
    per_rank = tc.batch_size // dd.world
    last: dict[str, Any] = {}
    epochs_this_call = 0
    carried: list[torch.Tensor] = []
    for epoch in range(start_epoch, tc.epochs):
        if stop_after_epochs is not None and epochs_this_call >= stop_after_epochs:
            break
        feature_std = None
        if tc.feature_standardisation:
            feature_std = refresh_feature_standardisation(
                model,
                plain,
                stat_frames,
                tc.feature_stat_frames,
                cfg.eval.batch_size,
                epoch > 0,
                dd,
                features=carried[0] if carried else None,
            )
        carried = []  # the stat frames' features of this epoch's validation, valid until the next optimizer step
        module.train()
        sampler.set_epoch(epoch)
        order = np.fromiter(iter(sampler), dtype=np.int64)
        gate = 1.0 if aux_active(epoch, stop_epoch) else 0.0
        sums: dict[str, float] = {}
        t_epoch = time.perf_counter()
        for step in range(steps_per_epoch):
            t0 = time.perf_counter()
            wid = order[step * per_rank : (step + 1) * per_rank]
            frames = windows[wid]  # (b, 3) global frame indices
            uniq, inverse = np.unique(frames, return_inverse=True)
            images = torch.from_numpy(cache.images(uniq)).to(device, non_blocking=True)
            inv = torch.from_numpy(inverse.reshape(frames.shape).astype(np.int64)).to(device)
            tt, noise = (
                x.to(device)
                for x in window_noise(tc.seed, epoch, wid, model.schedule.timesteps, tc.noise_scale, tc.noise_samples)
            )
            kwargs: dict[str, Any] = {}
            if module.pose_head is not None:
                kwargs["frame_poses"] = poses_norm[torch.from_numpy(uniq)].to(device)
            if tf is not None:
                u = torch.from_numpy(uniq)
                kwargs |= {
                    "z_star": torch.from_numpy(tf.features[uniq]).to(device),
                    "t_frames": t_centred[u].to(device),
                    "q_frames": q_t[u].to(device),
                    "aux_gate": gate,
                }
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=tc.bf16):
                out = net(images, inv, poses_norm[torch.from_numpy(frames)].to(device), tt, noise, **kwargs)
            opt.zero_grad(set_to_none=True)
            out["total"].backward()
            grad_norm = (
                torch.nn.utils.clip_grad_norm_(module.parameters(), tc.grad_clip)
                if tc.grad_clip > 0
                else (torch.tensor(float("nan")))
            )
            opt.step()
            sched.step()
            global_step += 1
            dt = time.perf_counter() - t0
            rec: dict[str, Any] = {"kind": "step", "epoch": epoch, "step": global_step}
            for k, v in out.items():
                if k != "aux_total":
                    rec[k] = _float(v)
            if aux is not None:
                g_loc = module.grad_norms.get("loc")
                g_aux = module.grad_norms.get("aux")
                rec["aux_grad_ratio"] = (
                    _float(g_aux) / max(_float(g_loc), 1e-30) if g_loc is not None and (g_aux is not None) else 0.0
                )
                rec["aux_active"] = bool(gate)
            rec["grad_norm"] = _float(grad_norm)
            rec["lr"] = opt.param_groups[0]["lr"]
            rec["windows_per_s"] = tc.batch_size / dt
            rec["unique_frames"] = int(uniq.size)
            for k, v in rec.items():
                if isinstance(v, float):
                    sums[k] = sums.get(k, 0.0) + v
            if dd.main and (global_step % max(tc.log_every, 1) == 0):
                metrics.write(rec)
            if dd.main and on_step is not None:
                on_step(rec)
        ep: dict[str, Any] = {"kind": "epoch", "epoch": epoch, "step": global_step}
        ep.update({f"train_{k}": v / steps_per_epoch for k, v in sums.items() if k not in ("lr",)})
        ep["epoch_time_s"] = time.perf_counter() - t_epoch
        ep["lr"] = opt.param_groups[0]["lr"]
        if feature_std is not None:
            ep["feature_std"] = feature_std
        if val_cache is not None and tc.val_every and ((epoch + 1) % tc.val_every == 0 or epoch + 1 == tc.epochs):
            ep.update(validate(module.model, val_cache, cfg, tc.seed, (plain, stat_frames), carried))
        improved = "val_mean_t_m" in ep and ep["val_mean_t_m"] < best
        if improved:
            best = ep["val_mean_t_m"]
        ep["best_val_t_m"] = best if math.isfinite(best) else None
        rank_states = _gather_rng_states(dd, device)
        if dd.main:
            metrics.write(ep)
            rng = capture_rng()
            rng["gen"].update({f"torch_rank{r}": st for r, st in enumerate(rank_states)})
            ck = Checkpoint(
                model=module.model.state_dict(),
                config=cfg.to_dict(),
                model_config=model_config,
                aux=aux.state_dict() if aux is not None else {},
                extra=_prefixed(module.pose_head.state_dict(), POSE_HEAD) if module.pose_head is not None else {},
                optimizer=opt.state_dict(),
                scheduler=sched.state_dict(),
                rng=rng,
                progress={
                    "epochs_done": epoch + 1,
                    "global_step": global_step,
                    "best_val_t_m": best if math.isfinite(best) else None,
                },
                git=git_description(),
            )
            save_checkpoint(ckpt_path, ck)
            if improved:
                save_checkpoint(run / BEST, ck)
        if dd.world > 1:
            dist.barrier()
        last = ep
        epochs_this_call += 1
    done = start_epoch + epochs_this_call
    return TrainResult(run, done, global_step, best if math.isfinite(best) else None, last)


def _gather_rng_states(dd: _Dist, device: torch.device) -> list[torch.Tensor]:
    """The global torch CPU RNG state of every rank (rank order), gathered to all ranks."""
    state = torch.get_rng_state()
    if dd.world == 1:
        return [state]
    comm_dev = device if device.type == "cuda" else torch.device("cpu")
    local = state.to(comm_dev)
    out = [torch.empty_like(local) for _ in range(dd.world)]
    dist.all_gather(out, local)
    return [o.cpu() for o in out]


def _prefixed(sd: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v for k, v in sd.items()}


def _unprefixed(sd: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) + 1 :]: v for k, v in sd.items() if k.startswith(prefix + ".")}


def _comparable(d: dict) -> dict:
    """A config dict with ``model.overrides`` as the chosen preset gets them (``preset_overrides`` merged in), so a
    run started before a recipe moved its overrides into ``model.preset_overrides`` still resumes."""
    d = dict(d)
    m = d.get("model")
    if isinstance(m, dict):
        m = dict(m)
        per_preset = m.pop("preset_overrides", None) or {}
        m["overrides"] = deep_merge(m.get("overrides") or {}, per_preset.get(m.get("preset")) or {})
        d["model"] = m
    return d


def _config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names whose values differ between two config dicts."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


@torch.no_grad()
def validate(
    model: Localizer,
    cache: FrameCache,
    cfg: RunConfig,
    seed: int,
    reference: tuple[FrameCache, np.ndarray] | None = None,
    reference_features: list[torch.Tensor] | None = None,
) -> dict[str, float]:
    """Validation loss (fixed per-window noise) and K=1 errors of the newest frames of up to
    ``eval.batch_size * 8`` evenly spaced windows (each frame encoded once).

    With ``reference`` = (training cache, global frame indices): also the place information in the features alone,
    as the position error (m) of nearest-neighbour retrieval of each newest frame among the reference frames
    (:func:`biloc_core.retrieval.nearest_by_feature`): ``val_feature_knn_mean_t_m`` / ``_median_t_m``. A fresh or
    collapsed encoder retrieves no better than chance; the decoder cannot localise better than its features allow.
    The reference frames' (n, D) features are appended to ``reference_features`` when it is given (the training
    loop hands them to the next epoch's feature standardisation, which would encode the same frames again).
    """
    was_training = model.training
    model.eval()
    windows, _ = window_indices(cache)
    if windows.shape[0] == 0:
        return {}
    n_max = max(cfg.eval.batch_size * 8, 1)
    sel = np.linspace(0, windows.shape[0] - 1, min(n_max, windows.shape[0])).round().astype(np.int64)
    win = windows[sel]
    uniq, inverse = np.unique(win, return_inverse=True)
    device = next(model.parameters()).device
    feats = encode_eval(model, cache, uniq, cfg.eval.batch_size)
    local = inverse.reshape(win.shape)
    t_all, q_all = frame_poses(cache, cfg.data.pose_frame)
    stats = model.pose_stats
    assert stats is not None
    poses = torch.from_numpy(stats.encode(t_all[win], q_all[win]).astype(np.float32)).to(device)
    tt, noise = (x.to(device) for x in window_noise(seed, -1, sel, model.schedule.timesteps))
    loss = localization_loss(model, feats[torch.from_numpy(local).to(device)], poses, tt, noise)
    hyp = decode_windows(
        lambda f, x: model.decode(f, k=1, x_init=x),
        feats,
        local,
        cache.stamps_ns[win[:, -1]],
        1,
        seed,
        cfg.eval.batch_size,
    )
    t_hat, q_hat = model.denormalize_poses(hyp[:, 0])
    te, re = pose_errors(t_hat, q_hat, t_all[win[:, -1]], q_all[win[:, -1]])
    out = {
        "val_loss": float(loss["loss"]),
        "val_mean_t_m": float(te.mean()),
        "val_mean_r_deg": float(re.mean()),
        "val_median_t_m": float(np.median(te)),
        "val_windows": int(win.shape[0]),
    }
    if reference is not None:
        ref_cache, ref_frames = reference
        ref_feats = encode_eval(model, ref_cache, ref_frames, cfg.eval.batch_size)
        if reference_features is not None:
            reference_features.append(ref_feats)
        nn_idx = nearest_by_feature(
            feats[torch.from_numpy(local[:, -1])].float().cpu().numpy(), ref_feats.float().cpu().numpy()
        )
        t_ref = frame_poses(ref_cache, cfg.data.pose_frame)[0][ref_frames]
        knn = np.linalg.norm(t_ref[nn_idx] - t_all[win[:, -1]], axis=1)
        out["val_feature_knn_mean_t_m"] = float(knn.mean())
        out["val_feature_knn_median_t_m"] = float(np.median(knn))
    model.train(was_training)
    return out
