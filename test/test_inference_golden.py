"""The numbers of the inference path are those of before the seam (test/data/seam_golden.npz, written by
test/data/make_seam_golden.py from the committed standard BiLoc deploy model on sim-town tiny's test drive).

Checked: the encoder features of every frame and the hypotheses decoded from the file's fixed x_T at K = 1 and K = 8,
through today's loader. Bit-identical when this machine is the CPU model and kernel path that wrote the file; on
another CPU the binary layers are still bit-exact, but torch's real-valued kernels may round differently (features
differ by ~2e-7), and where such a difference moves an activation across a binariser's threshold the sign flips and
that window's decode moves visibly: the binary network is not continuous in its input. Measured on AMD EPYC (avx512)
against the file's Intel Xeon (avx2): features 1.8e-7; decodes median 1e-8, one of 32 windows off by 0.014 (K = 1) /
0.11 (K = 8, normalised units). So on another CPU: features within FEATURE_BOUND, and at most FLIP_SHARE of the
hypotheses beyond ROW_BOUND, none beyond FLIP_BOUND.
The file's old ``evaluate_model`` predictions (poses, de-normalised) are compared with the golden features decoded
from the old noise (one generator seeded once for the drive), under the same bounds; today's ``evaluate_model`` draws
other noise on purpose (x_T per window keyed by its stamp, issue 17), which test_inference's online-equals-offline
test pins instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from biloc_core import kernels
from biloc_core.data.cache import CacheSettings, FrameCache, build_cache
from biloc_core.inference import load_localizer
from biloc_core.platform_info import cpu_name as cpu_model
from biloc_core.sim.generate import generate
from biloc_core.sim.presets import get_sim_preset

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "test/data/seam_golden.npz"
MODEL = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
FEATURE_BOUND = 1e-5  # max |feature difference| (features are O(1)) on another CPU
ROW_BOUND = 1e-4  # a hypothesis (normalised pose) within this is unchanged
FLIP_SHARE = 0.1  # share of hypotheses allowed to move beyond ROW_BOUND on another CPU (sign flips)
FLIP_BOUND = 0.5  # no hypothesis moves further (normalised units; the poses span about +-1.7)


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory):
    g = np.load(GOLDEN)
    root = tmp_path_factory.mktemp("golden")
    generate(get_sim_preset("tiny"), root / "sim", drives=["test_00"])
    bag = root / "sim" / "test_00"
    torch.set_num_threads(1)
    model, info = load_localizer(MODEL)
    settings = CacheSettings(projection=info.projection, cloud_topic="/velodyne_points", pose_topic="/ground_truth")
    build_cache([bag], root / "cache", settings)
    cache = FrameCache.open(root / "cache", [bag], settings)
    assert np.array_equal(cache.stamps_ns, g["stamps_ns"]), "the simulator no longer writes the golden drive"
    with torch.inference_mode():
        feats = model.encode(torch.from_numpy(cache.images(np.arange(len(cache))).astype(np.float32)))
        w = torch.from_numpy(g["windows"])
        dec = {k: model.decode(feats[w], k=k, x_init=torch.from_numpy(g[f"x_init_k{k}"])).numpy() for k in (1, 8)}
    same_machine = str(g["cpu"]) == cpu_model() and str(g["kernel_path"]) == kernels.best_path()
    return g, feats.numpy(), dec, same_machine


def test_features_are_the_golden_ones(golden_run):
    g, feats, _, same = golden_run
    assert feats.shape == g["features"].shape == (32, 64)
    if same:
        assert np.array_equal(feats, g["features"])
    else:
        d = np.abs(feats - g["features"]).max()
        assert d <= FEATURE_BOUND, f"features differ by {d:.2e} on {cpu_model()} / {kernels.best_path()}"


@pytest.mark.parametrize("k", [1, 8])
def test_fixed_noise_decodes_are_the_golden_ones(golden_run, k):
    g, _, dec, same = golden_run
    want = g[f"decode_k{k}"]
    assert dec[k].shape == want.shape == (32, k, 6)
    assert np.abs(want).max() > 0.1, "the golden decodes are real poses"
    if same:
        assert np.array_equal(dec[k], want)
    else:
        d = np.abs(dec[k] - want).max(-1)  # (32, K) per hypothesis
        where = f"on {cpu_model()} / {kernels.best_path()}"
        assert np.median(d) < 1e-6, f"K={k}: median hypothesis difference {np.median(d):.2e} {where}"
        assert (d > ROW_BOUND).mean() <= FLIP_SHARE, f"K={k}: {(d > ROW_BOUND).sum()} of {d.size} moved {where}"
        assert d.max() <= FLIP_BOUND, f"K={k}: a hypothesis moved by {d.max():.3f} {where}"


@pytest.mark.parametrize("k", [1, 8])
def test_the_golden_predictions_are_the_golden_features_decoded_from_the_old_noise(golden_run, k):
    g, _, _, same = golden_run
    model, info = load_localizer(MODEL)
    assert info.pose_frame == "base_link"  # the frame the old evaluate_model scored: no conversion
    n = g["windows"].shape[0]
    old_noise = torch.randn(n * k, 3, 6, generator=torch.Generator().manual_seed(0)).reshape(n, k, 3, 6)
    with torch.inference_mode():
        feats = torch.from_numpy(g["features"])[torch.from_numpy(g["windows"])]
        t, q = model.denormalize_poses(model.decode(feats, k=k, x_init=old_noise))
    np.testing.assert_array_equal(g[f"eval_k{k}_stamp_ns"], g["stamps_ns"][g["windows"][:, -1]])
    got = np.concatenate([np.asarray(t), np.asarray(q)], -1)  # (32, K, 7) metres and unit quaternions
    want = np.concatenate([g[f"eval_k{k}_t_hyp"], g[f"eval_k{k}_q_hyp"]], -1)
    if same:
        assert np.array_equal(got, want)
    else:  # a sign flip that moves a normalised hypothesis by FLIP_BOUND moves its pose by metres: count them
        d = np.abs(got - want).max(-1)
        assert np.median(d) < 1e-4, f"K={k}: median pose difference {np.median(d):.2e}"
        assert (d > 1e-3).mean() <= FLIP_SHARE, f"K={k}: {(d > 1e-3).sum()} of {d.size} poses moved"
