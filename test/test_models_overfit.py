"""Every CPU-scale preset overfits 64 frames of a tiny sim-town recording (issue 5's criterion, with bounds).

Data: ``biloc_core.sim.generate`` with the ``tiny`` preset (what ``biloc simulate --preset tiny`` writes: the train
drive, 51 frames, then the validation drive's first 13 frames, 64 in all) cached with ``biloc_core.data``; windows
as ``WindowDataset`` defines them (never across bags), 64 windows. Score (:func:`position_error`): eval mode, DDIM
from noise x_T ~ N(0, I) with the model's default 10 steps and K = 1, 3-D error of the newest frame in metres
after de-normalisation, mean over all 64 windows. The centroid baseline (what no learning gives) is 33.3 m.

Recipe (:class:`Recipe`, :func:`overfit`; one thread): decoder dropout and the teacher's stochastic depth off
(regularisers, not architecture); ONE end-to-end encoder update (after 20 decoder steps), the encoder's BatchNorm
statistics recalibrated, then decoder steps on the fixed eval-mode features; full-batch AdamW (weight decay 0),
50 warm-up steps and cosine decay to 0; 4 (t, noise) draws per window per step; t from the 10 DDIM timesteps with
t = 9 / 19 / 29 drawn 6 / 3 / 2 times as often as the others; the training noise widened per sample by a factor
U[1, 2) (``Localizer.loss(noise_scale=1)``); the features fixed-standardised (constants, folded into the input
projection at the end). Teacher decoder (diffloc-t): 1,200 steps at lr 1e-2; binary decoders: 3,000 steps at 4e-2.

Measured (``python test/test_models_overfit.py NAME[:FIELD=VALUE,...]``, shared 2-core AMD EPYC, one thread, load
average 3-4 from other jobs, so times are ~2x an idle machine's), 2026-12-13:
diffloc-t 0.37 m (108 s, 1,200 steps);
binary decoders at 3,000 steps: reactnet-t 0.29 m (703 s), binaryvit-t 0.23 m (704 s), bhvit-t / biloc-t 0.46 m
(471 s). At 600 steps they plateaued at 1.0-1.8 m (bhvit-t 0.85 m at 1,200,
0.53 m at 2,400), and the plateau value moves by tenths of a metre with any numerical change (the binary chain is
chaotic), so the binary budget is what the issue's 0.5 m needs: every preset is asserted below 0.5 m (``BOUND_M``).
The file costs ~20-35 min of the CI run: it is marked ``slow`` (``make test`` runs it, ``make test-fast`` does not).

How the recipe was found (decoder alone on fixed features of a fresh encoder, same data and score):
- raw teacher features vary little between frames (per-channel std across frames 0.10): diffloc-t 37.9 m after
  1,000 steps (lr 3e-3, 2 draws); the same with standardised features 4.8 m; lr 1e-2 and 8 draws 1.9 m (106 s).
- exposure bias of the 10-step chain: one step from the forward process at t = 9 gave 1.19 m but the chain 2.97 m,
  the noise implied by its x_9 having grown to rms 1.55 (the early steps' x0 errors reappear as noise); training on
  noise widened by U[1, 1.6) made the chain match one step (600 steps: 1.42 m vs 1.29 m; implied noise rms 1.00).
- with that, weighting the last DDIM timesteps (t = 9, 19, 29 x 4, 3, 2): 0.88 m after 600 steps; 0.26 m after 1,200.
- binary decoder (bhvit-t, 600 steps): lr 3e-3 9.4 m, 1e-2 2.1 m, 2e-2 1.5 m, 4e-2 1.2 m, 8e-2 1.3 m; 2 draws
  x 900 steps 1.1 m; 8 draws x 400 steps 2.4 m; t = 9 drawn 11x: 1.2 m; stratified t (fixed batch composition for
  the token BatchNorms): 1.2 m; 10 encoder updates instead of one: 3.0 m (the decoder chases moving features).
- the previous attempt's BatchNorm on the feature (batch statistics) is not needed: fixed constants do the same
  without breaking DDP's gradient equality or needing deploy support.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from biloc_core.diffusion import ddim_timesteps
from biloc_core.models.localizer import Localizer
from biloc_core.models.poses import PoseStats
from biloc_core.models.registry import CPU_PRESETS, build_model

pytestmark = pytest.mark.slow

N_FRAMES = 64


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> dict:
    from biloc_core.data.cache import FrameCache, build_cache
    from biloc_core.data.windows import WindowDataset
    from biloc_core.sim.generate import generate
    from biloc_core.sim.presets import get_sim_preset

    root = tmp_path_factory.mktemp("simtown")
    generate(get_sim_preset("tiny"), root / "sim", drives=["train_00", "val_00"])
    build_cache([root / "sim" / "train_00", root / "sim" / "val_00"], root / "cache")
    cache = FrameCache.open(root / "cache")
    assert len(cache) >= N_FRAMES
    windows = WindowDataset(cache).windows
    windows = windows[(windows < N_FRAMES).all(axis=1)]
    images = torch.from_numpy(np.stack([cache.image(i)[0] for i in range(N_FRAMES)]))
    return {"images": images, "windows": windows, "t": cache.t[:N_FRAMES], "q": cache.q[:N_FRAMES]}


def _recalibrate_bn(encoder: torch.nn.Module, images: torch.Tensor) -> None:
    """Set every BatchNorm's running statistics to those of ``images`` (one full-batch pass, no gradient)."""
    bns = [m for m in encoder.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average: one pass gives exactly this batch's statistics
    encoder.train()
    with torch.no_grad():
        encoder(images)
    for m in bns:
        m.momentum = 0.1


def position_error(model: Localizer, data: dict, features: torch.Tensor | None = None) -> float:
    """Mean error (m) of the newest frame of every window: eval mode, DDIM from noise (10 steps, K = 1).

    ``features`` (64, D): the eval-mode encoder features when already computed (``model.encode`` otherwise).
    """
    model.eval()
    with torch.no_grad():
        feats = model.encode(data["images"]) if features is None else features
        poses = model.decode(
            feats[torch.from_numpy(data["windows"])], steps=10, k=1, generator=torch.Generator().manual_seed(123)
        )
    t, _ = model.denormalize_poses(poses[:, 0])
    return float(np.linalg.norm(t - data["t"][data["windows"][:, -1]], axis=1).mean())


def centroid_error(data: dict) -> float:
    """Mean position error of always answering the centroid of the scored frames (what no learning gives)."""
    t = data["t"][data["windows"][:, -1]]
    return float(np.linalg.norm(t - t.mean(axis=0), axis=1).mean())


@dataclass(frozen=True)
class Recipe:
    """Budget and settings of :func:`overfit`.

    ``encoder_updates`` end-to-end encoder steps (AdamW, ``encoder_lr``), each after ``inner`` decoder steps on the
    same features; then decoder steps on the final, fixed features up to ``steps`` decoder steps in all. Decoder:
    AdamW at ``lr``, weight decay 0, linear warm-up over ``warmup`` steps then cosine decay to 0 at ``steps``;
    every step is full batch (all 64 windows) with ``samples`` (t, noise) draws per window; t drawn from the DDIM
    timesteps (99, 89, ..., 9), each listed ``1 + extra`` times with ``extra`` from ``t_extra`` (the last steps of
    a decode weigh the most: the decoded pose is the last step's x0 estimate); noise widened by ``noise_scale``
    (see ``Localizer.loss``).
    """

    steps: int
    encoder_updates: int = 1
    inner: int = 20
    lr: float = 1e-2
    encoder_lr: float = 1e-3
    samples: int = 4
    warmup: int = 50
    noise_scale: float = 1.0
    t_extra: tuple[tuple[int, int], ...] = ((9, 5), (19, 2), (29, 1))


#: Per backbone kind. An encoder pass + backward over the 64 frames costs ~40 s for the teacher (full-resolution
#: ConvStem) and ~15 s for ReActNet-ViT (all 8 x 32 tokens in every block), a few s for the pyramids.
RECIPES = {
    "teacher": Recipe(steps=1200),
    "reactnet_vit": Recipe(steps=3000, lr=4e-2),
    "binaryvit": Recipe(steps=3000, lr=4e-2),
    "bhvit": Recipe(steps=3000, lr=4e-2),
}


def _timestep_choices(model: Localizer, recipe: Recipe) -> list[int]:
    extra = dict(recipe.t_extra)
    return [t for t in ddim_timesteps(model.schedule.timesteps, model.ddim_steps) for _ in range(1 + extra.get(t, 0))]


def overfit(name: str, data: dict, recipe: Recipe | None = None, seed: int = 0) -> tuple[float, float, float, float]:
    """Train preset ``name`` on ``data`` (see :class:`Recipe`) and score it with :func:`position_error`.

    The decoder sees the frame features through a FIXED per-channel standardisation (z - mean) / std: constants
    (no batch statistics), the 64 frames' feature mean and std, set at the start of each phase below
    (``PoseDenoiser.set_feature_standardisation(preserve=False)``); the last one is folded into the decoder's input
    projection at the end (``PoseDenoiser.fold_feature_standardisation``), so the scored model is the plain
    architecture fed raw features.
    1. ``encoder_updates`` times: encode the 64 frames with gradient (train mode), run ``inner`` decoder steps on
       those features accumulating the loss's gradient with respect to them, back-propagate its mean through the
       encoder (exact: the encoder is unchanged inside it).
    2. The encoder's BatchNorm statistics are recalibrated on the 64 frames; its eval-mode features (what
       deployment computes; the encoder no longer changes) are fixed and the decoder trains on them.
    Returns (mean position error m, largest encoder weight change, first loss, seconds).
    """
    torch.manual_seed(seed)
    cfg = CPU_PRESETS[name]
    recipe = recipe or RECIPES[cfg.backbone.kind]
    kw = dict(cfg.backbone.kwargs)
    if cfg.backbone.kind == "teacher":
        kw["drop_path"] = 0.0
    cfg = replace(cfg, backbone=replace(cfg.backbone, kwargs=kw), decoder=replace(cfg.decoder, dropout=0.0))
    model = build_model(cfg)
    model.pose_stats = PoseStats.from_translations(data["t"])
    win = torch.from_numpy(data["windows"])
    poses = model.normalize_poses(data["t"][data["windows"]], data["q"][data["windows"]])
    times = _timestep_choices(model, recipe)
    enc_opt = torch.optim.AdamW(model.backbone.parameters(), lr=recipe.encoder_lr, weight_decay=0.0)
    dec_opt = torch.optim.AdamW(model.denoiser.parameters(), lr=recipe.lr, weight_decay=0.0)
    total, warm = recipe.steps, recipe.warmup
    sched = torch.optim.lr_scheduler.LambdaLR(
        dec_opt, lambda i: min(1.0, (i + 1) / warm) * 0.5 * (1.0 + math.cos(math.pi * min(i, total) / total))
    )
    gen = torch.Generator().manual_seed(seed)
    before: list[torch.Tensor] = []
    start = time.perf_counter()
    losses: list[float] = []

    def standardise_with(feats: torch.Tensor) -> None:
        f = feats.detach()
        model.denoiser.set_feature_standardisation(f.mean(dim=0), f.std(dim=0).clamp_min(1e-6), preserve=False)

    def step(feats: torch.Tensor) -> None:
        model.denoiser.train()
        out = model.loss(
            {"features": feats[win], "poses": poses},
            noise_samples=recipe.samples,
            generator=gen,
            timesteps=times,
            noise_scale=recipe.noise_scale,
        )
        dec_opt.zero_grad()
        out["loss"].backward()
        dec_opt.step()
        sched.step()
        losses.append(float(out["loss"].detach()))

    for _ in range(recipe.encoder_updates):
        model.backbone.train()
        feats = model.encode(data["images"])  # (64, D) with the encoder's graph
        leaf = feats.detach().requires_grad_()
        if not before:  # the first encoder pass
            standardise_with(leaf)
            # after the first forward: BHViT's 2-bit attention quantizers set their alpha from the first batch
            before = [p.detach().clone() for p in model.backbone.parameters()]
        for _ in range(recipe.inner):
            step(leaf)
        enc_opt.zero_grad()
        feats.backward(leaf.grad / recipe.inner)
        enc_opt.step()
    _recalibrate_bn(model.backbone, data["images"])
    model.backbone.eval()
    with torch.no_grad():
        fixed = model.encode(data["images"])
    standardise_with(fixed)
    while len(losses) < total:
        step(fixed)
    model.denoiser.fold_feature_standardisation()
    moved = max(float((p.detach() - b).abs().max()) for p, b in zip(model.backbone.parameters(), before, strict=True))
    err = position_error(model, data, fixed)
    return err, moved, float(np.mean(losses[:5])), time.perf_counter() - start


#: Asserted mean position error (m) per architecture: the issue's 0.5 m for all (see the module docstring).
BOUND_M = {"diffloc-t": 0.5, "reactnet-t": 0.5, "binaryvit-t": 0.5, "bhvit-t": 0.5, "bhvit-fp-t": 0.5}


#: biloc-t is the bhvit-t architecture (BiLoc is a training recipe): the same network, trained the same way here.
ARCHITECTURES = [n for n in CPU_PRESETS if n != "biloc-t"]


def test_biloc_t_is_bhvit_t() -> None:
    a, b = CPU_PRESETS["biloc-t"].to_dict(), CPU_PRESETS["bhvit-t"].to_dict()
    a.pop("name"), b.pop("name")
    assert a == b


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_cpu_preset_overfits(drive: dict, name: str) -> None:
    torch.set_num_threads(1)
    err, moved, _, _ = overfit(name, drive)
    assert moved > 1e-4, f"{name}: the encoder did not change (largest weight change {moved:.2e})"
    assert err < BOUND_M[name], f"{name}: mean position error {err:.2f} m, expected < {BOUND_M[name]} m"


if __name__ == "__main__":  # measurements: python test/test_models_overfit.py NAME[:FIELD=VALUE,...] ...
    import sys
    import tempfile

    class _F:
        def __init__(self, d: str) -> None:
            self.d = Path(d)

        def mktemp(self, n: str) -> Path:
            p = self.d / n
            p.mkdir()
            return p

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        data = drive.__wrapped__(_F(d))  # type: ignore[attr-defined]
        print("centroid baseline m", centroid_error(data))
        for arg in sys.argv[1:]:  # NAME or NAME:FIELD=VALUE,... (Recipe fields, e.g. bhvit-t:steps=900,lr=0.02)
            n, _, over = arg.partition(":")
            r = RECIPES[CPU_PRESETS[n].backbone.kind]
            for item in filter(None, over.split(",")):
                key, _, value = item.partition("=")
                r = replace(r, **{key: type(getattr(r, key))(value)})
            print(n, r, "error m, encoder change, first loss, s:", overfit(n, data, r), flush=True)
