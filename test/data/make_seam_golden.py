"""Writes test/data/seam_golden.npz: what the committed standard BiLoc deploy model computes on sim-town tiny's
test drive, stored BEFORE the inference seam moved the loader and the encode / decode loops (issue 17), so that
test_inference_golden.py can check that the refactor changed no bit. (Rerun today, it writes the same features and
fixed-x_T decodes; its evaluate_model predictions then follow the seam's per-window noise.)

Run from the repository root:  .venv/bin/python test/data/make_seam_golden.py  (about 30 s on one core).

Contents: the drive's cached stamps and float16 range images are rebuilt by the test from the same simulator seeds;
this file holds the encoder features of every frame, the hypotheses of every window decoded from fixed x_T (K = 1 and
K = 8, the model's 10 DDIM steps), the old ``evaluate_model`` predictions (K = 1 and K = 8: one generator seeded once
for the whole drive) and the CPU that produced them (bit-identity is only expected on the same kernel path and CPU).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from biloc_core.platform_info import cpu_name as cpu_model

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
OUT = REPO / "test/data/seam_golden.npz"


def main() -> None:
    from biloc_core import kernels
    from biloc_core.data.cache import CacheSettings, FrameCache, build_cache
    from biloc_core.data.windows import window_indices
    from biloc_core.evaluate import evaluate_model
    from biloc_core.inference import load_localizer

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="seam-golden-"))
    subprocess.run(
        [str(Path(sys.executable).parent / "biloc"), "simulate", "--preset", "tiny", "--out", str(tmp / "sim")],
        check=True,
        capture_output=True,
    )
    bag = tmp / "sim" / "test_00"
    model, info = load_localizer(MODEL)
    settings = CacheSettings(
        projection=info.projection,
        cloud_topic="/velodyne_points",
        pose_topic="/ground_truth",
    )
    build_cache([bag], tmp / "cache", settings)
    cache = FrameCache.open(tmp / "cache", [bag], settings)
    windows, _ = window_indices(cache)
    with torch.inference_mode():
        feats = model.encode(torch.from_numpy(cache.images(np.arange(len(cache))).astype(np.float32)))
        g = torch.Generator().manual_seed(1234)
        x1 = torch.randn(len(windows), 1, 3, 6, generator=g)
        x8 = torch.randn(len(windows), 8, 3, 6, generator=g)
        w = torch.from_numpy(windows)
        dec1 = model.decode(feats[w], k=1, x_init=x1)
        dec8 = model.decode(feats[w], k=8, x_init=x8)
    arrays = {
        "stamps_ns": cache.stamps_ns,
        "windows": windows,
        "features": feats.numpy(),
        "x_init_k1": x1.numpy(),
        "x_init_k8": x8.numpy(),
        "decode_k1": dec1.numpy(),
        "decode_k8": dec8.numpy(),
    }
    for k in (1, 8):
        ev = evaluate_model(str(MODEL), [str(bag)], tmp / f"eval{k}", train_bags=[], hypotheses=k, seed=0)
        p = ev.predictions[0]
        arrays[f"eval_k{k}_stamp_ns"] = p.stamp_ns
        arrays[f"eval_k{k}_t_hyp"] = p.t_hyp
        arrays[f"eval_k{k}_q_hyp"] = p.q_hyp
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    np.savez_compressed(
        OUT, cpu=np.array(cpu_model()), kernel_path=np.array(kernels.best_path()), commit=np.array(commit), **arrays
    )
    print(
        f"wrote {OUT} ({OUT.stat().st_size} B): {len(cache)} frames, {len(windows)} windows, "
        f"cpu {cpu_model()!r}, path {kernels.best_path()}"
    )


if __name__ == "__main__":
    main()
