"""The inference path of the committed standard BiLoc deploy model against test/data/seam_golden.npz (written before
the inference seam and the core split moved the code; see test/data/make_seam_golden.py).

On the CPU and kernel path that wrote the file the features and the fixed-x_T decodes must be bit-identical; on
another CPU (other float summation orders in torch) they must agree within the model's own rounding sensitivity
(:func:`test_deploy._rounding_bound`). The golden predictions were decoded from ONE generator seeded once for the
drive (the noise of ``evaluate_model`` before the seam); today's ``evaluate_model`` keys each window's x_T by its
stamp (``inference.hypothesis_noise``), so its predictions are checked against the golden features decoded from
that noise, and the golden predictions against the golden features decoded from the old noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from test_deploy import _rel, _rounding_bound

from biloc_core import kernels
from biloc_core.data.cache import CacheSettings, FrameCache, build_cache
from biloc_core.data.windows import window_indices
from biloc_core.evaluate import evaluate_model
from biloc_core.inference import hypothesis_noise, load_localizer
from biloc_core.sim.generate import generate
from biloc_core.sim.presets import get_sim_preset

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
GOLDEN = np.load(REPO / "test/data/seam_golden.npz")
DRIVE = "test_00"


def _cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return ""


#: bit-identity is only expected where the file was written: the same CPU model and kernel path
SAME_MACHINE = _cpu_model() == str(GOLDEN["cpu"]) and kernels.best_path() == str(GOLDEN["kernel_path"])


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """sim-town tiny's test drive (the golden's simulator seeds), cached as the golden script cached it."""
    root = tmp_path_factory.mktemp("seam-golden")
    generate(get_sim_preset("tiny"), root / "sim", world_seed=0, drive_seed=0, drives=[DRIVE])
    bag = root / "sim" / DRIVE
    torch.set_num_threads(1)
    model, info = load_localizer(str(MODEL))
    settings = CacheSettings(projection=info.projection, cloud_topic="/velodyne_points", pose_topic="/ground_truth")
    build_cache([bag], root / "cache", settings)
    cache = FrameCache.open(root / "cache", [bag], settings)
    windows, _ = window_indices(cache)
    images = torch.from_numpy(cache.images(np.arange(len(cache))).astype(np.float32))
    return dict(root=root, bag=bag, model=model, info=info, cache=cache, windows=windows, images=images)


#: a trained 10-step decode turns a float32 rounding into a flipped binary decision in a window or two (measured on
#: an AMD EPYC against the golden's Xeon: 31 of 32 windows within 4e-5, one at 1.6e-2; the model's own sensitivity
#: to 1e-6 input perturbations is 5e-2), so the whole-array bound is loose and most rows must agree to rounding
ROW_TOL, FLIPPED_ROWS = 1e-4, 1 / 8


def _row_errors(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Relative error of each leading-axis row: |got - want| / |want| over the row's other axes."""
    d = (np.asarray(got, np.float64) - want).reshape(len(want), -1)
    return np.linalg.norm(d, axis=1) / np.maximum(np.linalg.norm(np.reshape(want, (len(want), -1)), axis=1), 1e-12)


def _assert_close(got: torch.Tensor, want: np.ndarray, run, x: torch.Tensor, what: str) -> None:
    """Bit-identical on the golden's machine; elsewhere within the rounding bound, most rows to rounding."""
    want_t = torch.from_numpy(np.asarray(want))
    if SAME_MACHINE:
        assert torch.equal(got.to(want_t.dtype), want_t), f"{what}: not bit-identical on the golden's CPU and path"
        return
    bound = _rounding_bound(run, x, 1e-5, limit=1e-1)
    assert _rel(got.to(want_t.dtype), want_t) <= bound, f"{what}: beyond the model's rounding bound {bound:.1e}"
    rows = _row_errors(got.numpy(), np.asarray(want))
    assert np.mean(rows > ROW_TOL) <= FLIPPED_ROWS, f"{what}: {np.sum(rows > ROW_TOL)} rows beyond {ROW_TOL}"


def test_drive_matches_the_golden_frames(drive: dict) -> None:
    assert len(drive["cache"]) == GOLDEN["stamps_ns"].shape[0] > 0
    np.testing.assert_array_equal(drive["cache"].stamps_ns, GOLDEN["stamps_ns"])
    np.testing.assert_array_equal(drive["windows"], GOLDEN["windows"])


def test_features_and_fixed_noise_decodes_match_the_golden(drive: dict) -> None:
    model, images = drive["model"], drive["images"]
    with torch.inference_mode():
        feats = model.encode(images)
    _assert_close(feats, GOLDEN["features"], model.encode, images, "features")
    window_feats = torch.from_numpy(GOLDEN["features"])[torch.from_numpy(GOLDEN["windows"])]
    for k in (1, 8):
        x_init = torch.from_numpy(GOLDEN[f"x_init_k{k}"])

        def decode(f: torch.Tensor, k: int = k, x_init: torch.Tensor = x_init) -> torch.Tensor:
            return model.decode(f, k=k, x_init=x_init)

        with torch.inference_mode():
            got = decode(window_feats)
        _assert_close(got, GOLDEN[f"decode_k{k}"], decode, window_feats, f"decode K={k}")


def _poses(model, window_feats: torch.Tensor, x_init: torch.Tensor) -> np.ndarray:
    """Denormalised hypotheses (N, K, 7) [t, q] of window features (N, 3, D) decoded from ``x_init`` (N, K, 3, 6)."""
    with torch.inference_mode():
        t, q = model.denormalize_poses(model.decode(window_feats, k=x_init.shape[1], x_init=x_init))
    return np.concatenate([np.asarray(t), np.asarray(q)], axis=-1)


@pytest.mark.parametrize("k", [1, 8])
def test_predictions_match_the_golden(drive: dict, k: int) -> None:
    model, windows = drive["model"], GOLDEN["windows"]
    assert drive["info"].pose_frame == "base_link"  # evaluate_model scores base_link: no frame conversion below
    window_feats = torch.from_numpy(GOLDEN["features"])[torch.from_numpy(windows)]
    n = windows.shape[0]
    golden = np.concatenate([GOLDEN[f"eval_k{k}_t_hyp"], GOLDEN[f"eval_k{k}_q_hyp"]], axis=-1)

    # the golden predictions: the golden features decoded from the old evaluate_model's noise (one generator)
    old_noise = torch.randn(n * k, 3, 6, generator=torch.Generator().manual_seed(0)).reshape(n, k, 3, 6)
    old = _poses(model, window_feats, old_noise)
    if SAME_MACHINE:
        np.testing.assert_array_equal(old, golden)
    else:
        rows = _row_errors(old, golden)
        assert np.mean(rows > ROW_TOL) <= FLIPPED_ROWS, f"{np.sum(rows > ROW_TOL)} windows beyond {ROW_TOL}"

    # today's evaluate_model: this machine's features, each window's x_T keyed by its stamp, nothing else
    ev = evaluate_model(str(MODEL), [str(drive["bag"])], drive["root"] / f"eval{k}", train_bags=[], hypotheses=k)
    (p,) = ev.predictions
    np.testing.assert_array_equal(p.stamp_ns, GOLDEN[f"eval_k{k}_stamp_ns"])
    with torch.inference_mode():
        feats = model.encode(drive["images"])
    new = _poses(model, feats[torch.from_numpy(windows)], hypothesis_noise(0, p.stamp_ns, k))
    np.testing.assert_array_equal(np.concatenate([p.t_hyp, p.q_hyp], axis=-1), new)
