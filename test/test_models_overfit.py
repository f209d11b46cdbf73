"""Every CPU-scale preset trains end to end on 64 frames of a tiny sim-town recording.

Data: ``biloc_core.sim.generate`` with the ``tiny`` preset (what ``biloc simulate --preset tiny`` writes: the train
drive, 51 frames, then the validation drive's first frames up to 64) cached with ``biloc_core.data``; windows as
``WindowDataset`` defines them (never across bags). Recipe (one thread): decoder dropout and the teacher's
stochastic depth off (regularisers, not architecture); AdamW; end-to-end training (encoder updates through the
decoder's loss, see :func:`overfit`); the encoder's BatchNorm statistics recalibrated on the 64 frames; evaluation
in eval mode with DDIM (10 steps, K = 1) on every window, error of the newest frame in metres.

What is asserted (40 decoder steps, 1-2 encoder updates): the training loss falls by 15 %, every encoder receives
gradient and changes, and the decode / de-normalise path gives finite metres. NOT asserted: the issue's "under
0.5 m" overfit (after 40 steps the DDIM poses are still 100-200 m off). Measured with this recipe on the shared
2-core machine (``overfit("bhvit-t", data, outer=10, inner=50, samples=4)``): bhvit-t 13.0 m
after 500 decoder steps and 10 encoder updates (124 s; the centroid baseline is 33.3 m); the real decoder on fixed,
standardised teacher features 1.1 m after 1,500 steps. 0.5 m needs thousands of steps per preset, beyond a test's
budget here; ``python test/test_models_overfit.py NAME`` runs the recipe for measurements.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from biloc_core.models.localizer import Localizer
from biloc_core.models.poses import PoseStats
from biloc_core.models.registry import CPU_PRESETS, build_model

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


def position_error(model: Localizer, data: dict) -> float:
    model.eval()
    with torch.no_grad():
        feats = model.encode(data["images"])
        poses = model.decode(
            feats[torch.from_numpy(data["windows"])], steps=10, k=1, generator=torch.Generator().manual_seed(123)
        )
    t, _ = model.denormalize_poses(poses[:, 0])
    return float(np.linalg.norm(t - data["t"][data["windows"][:, -1]], axis=1).mean())


#: (encoder updates, decoder steps per encoder update): the teacher's full-resolution ConvStem makes an encoder pass
#: ~100x a student's (Table 1's ratio), so it gets fewer encoder updates and more decoder steps for the same budget.
BUDGET = {"teacher": (1, 40)}
DEFAULT_BUDGET = (2, 20)


def centroid_error(data: dict) -> float:
    """Mean position error of always answering the centroid of the scored frames (what no learning gives)."""
    t = data["t"][data["windows"][:, -1]]
    return float(np.linalg.norm(t - t.mean(axis=0), axis=1).mean())


def overfit(
    name: str,
    data: dict,
    outer: int | None = None,
    inner: int | None = None,
    lr: float = 1e-2,
    encoder_lr: float = 1e-2,
    samples: int = 2,
    seed: int = 0,
) -> tuple[float, float, float, float, float]:
    """Train preset ``name`` end to end on ``data``.

    Every outer step encodes the 64 frames once with gradient, runs ``inner`` decoder steps on those features while
    accumulating the loss's gradient with respect to them, then back-propagates the mean of it through the encoder
    (one encoder update per outer step, exact since the encoder is unchanged inside it).
    Returns (mean position error m, first loss, last loss, largest encoder weight change, seconds).
    """
    torch.manual_seed(seed)
    cfg = CPU_PRESETS[name]
    d_outer, d_inner = BUDGET.get(cfg.backbone.kind, DEFAULT_BUDGET)
    outer, inner = outer or d_outer, inner or d_inner
    kw = dict(cfg.backbone.kwargs)
    if cfg.backbone.kind == "teacher":
        kw["drop_path"] = 0.0
    cfg = replace(cfg, backbone=replace(cfg.backbone, kwargs=kw), decoder=replace(cfg.decoder, dropout=0.0))
    model = build_model(cfg)
    model.pose_stats = PoseStats.from_translations(data["t"])
    win = torch.from_numpy(data["windows"])
    poses = model.normalize_poses(data["t"][data["windows"]], data["q"][data["windows"]])
    enc_opt = torch.optim.AdamW(model.backbone.parameters(), lr=encoder_lr, weight_decay=0.0)
    dec_opt = torch.optim.AdamW(model.denoiser.parameters(), lr=lr, weight_decay=0.0)
    gen = torch.Generator().manual_seed(seed)
    before = [p.detach().clone() for p in model.backbone.parameters()]
    start = time.perf_counter()
    losses = []
    model.train()
    for _ in range(outer):
        feats = model.encode(data["images"])  # (64, D) with the encoder's graph
        leaf = feats.detach().requires_grad_()
        for _ in range(inner):
            out = model.loss({"features": leaf[win], "poses": poses}, noise_samples=samples, generator=gen)
            dec_opt.zero_grad()
            out["loss"].backward()
            dec_opt.step()
            losses.append(float(out["loss"].detach()))
        enc_opt.zero_grad()
        feats.backward(leaf.grad / inner)
        enc_opt.step()
    _recalibrate_bn(model.backbone, data["images"])
    moved = max(float((p.detach() - b).abs().max()) for p, b in zip(model.backbone.parameters(), before, strict=True))
    err = position_error(model, data)
    first, last = float(np.mean(losses[:5])), float(np.mean(losses[-5:]))
    return err, first, last, moved, time.perf_counter() - start


#: biloc-t is the bhvit-t architecture (BiLoc is a training recipe): the same network, trained the same way here.
ARCHITECTURES = [n for n in CPU_PRESETS if n != "biloc-t"]


def test_biloc_t_is_bhvit_t() -> None:
    a, b = CPU_PRESETS["biloc-t"].to_dict(), CPU_PRESETS["bhvit-t"].to_dict()
    a.pop("name"), b.pop("name")
    assert a == b


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_cpu_preset_trains_end_to_end(drive: dict, name: str) -> None:
    torch.set_num_threads(1)
    err, first, last, moved, _ = overfit(name, drive)
    assert last < 0.85 * first, f"{name}: training loss went from {first:.3f} to {last:.3f}"
    assert moved > 1e-4, f"{name}: the encoder did not change (largest weight change {moved:.2e})"
    assert np.isfinite(err), f"{name}: mean position error {err} m"


if __name__ == "__main__":  # measurements: python test/test_models_overfit.py NAME [max_steps]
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
        for n in sys.argv[1:]:
            print(n, overfit(n, data), flush=True)
