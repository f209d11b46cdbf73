"""The full localizer: encode once per frame, decode windows, DiffLoc's loss, pose (de)normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from biloc_core import geometry
from biloc_core.errors import ConfigError
from biloc_core.models.poses import PoseStats, quat_exp_torch, quat_log_torch
from biloc_core.models.registry import build_model, get_config


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model(get_config("bhvit-t"))


def test_encode_decode_shapes(model) -> None:
    model.eval()
    feats = model.encode(torch.randn(4, 5, 32, 512))
    assert feats.shape == (4, model.feature_dim)
    win = feats[torch.tensor([[0, 1, 2], [1, 2, 3]])]
    out = model.decode(win, steps=5, k=3, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 3, 6)
    full = model.decode_window(win, steps=5, k=3, generator=torch.Generator().manual_seed(0))
    assert full.shape == (2, 3, 3, 6)
    torch.testing.assert_close(full[:, :, -1], out)  # the newest frame's pose is the output
    assert model.forward(torch.randn(1, 3, 5, 32, 512), steps=2).shape == (1, 1, 6)


def test_eval_mode_is_deterministic(model) -> None:
    model.eval()
    x = torch.randn(3, 5, 32, 512)
    with torch.no_grad():
        f1, f2 = model.encode(x), model.encode(x)
        torch.testing.assert_close(f1, f2, rtol=0, atol=0)
        a = model.decode(f1[None], steps=3, generator=torch.Generator().manual_seed(5))
        b = model.decode(f1[None], steps=3, generator=torch.Generator().manual_seed(5))
        c = model.decode(f1[None], steps=3, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(a, c)


def test_hypotheses_are_one_batch(model) -> None:
    """K hypotheses in one batch equal K separate decodes from the same x_T."""
    model.eval()
    f = torch.randn(1, 3, model.feature_dim)
    x_init = torch.randn(1, 4, 3, 6, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        batched = model.decode(f, steps=3, k=4, x_init=x_init)
        single = [model.decode(f, steps=3, k=1, x_init=x_init[:, i : i + 1]) for i in range(4)]
    torch.testing.assert_close(batched, torch.cat(single, dim=1), atol=1e-3, rtol=1e-3)


def test_loss_is_diffloc_l1(model) -> None:
    model.train()
    feats = torch.randn(2, 3, model.feature_dim)
    poses = torch.randn(2, 3, 6)
    out = model.loss({"features": feats, "poses": poses}, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    t = torch.randint(0, 100, (2,), generator=g)
    noise = torch.randn(2, 3, 6, generator=g)
    assert out["loss"].item() == pytest.approx(out["noise_l1"].item() + out["delta_l1"].item())
    assert out["features"] is feats and out["loss"].requires_grad
    # recompute with the same draws in eval mode (no dropout) and compare the two terms' definitions
    model.eval()
    with torch.no_grad():
        eps = model.denoiser(model.schedule.q_sample(poses, t, noise), t, feats)
        ref = model.loss({"features": feats, "poses": poses}, generator=torch.Generator().manual_seed(1))
    assert ref["noise_l1"].item() == pytest.approx((eps - noise).abs().mean().item(), rel=1e-5)
    d_eps, d_noise = eps[:, 1:] - eps[:, :-1], noise[:, 1:] - noise[:, :-1]
    assert ref["delta_l1"].item() == pytest.approx((d_eps - d_noise).abs().mean().item(), rel=1e-5)
    s = model.loss({"features": feats, "poses": poses}, noise_samples=5)
    assert s["loss"].ndim == 0
    with pytest.raises(ConfigError, match="poses"):
        model.loss({"features": feats, "poses": torch.zeros(2, 3, 7)})


def test_loss_noise_scale_widens_the_noise_it_predicts(model) -> None:
    model.eval()
    feats, poses = torch.randn(4, 3, model.feature_dim), torch.randn(4, 3, 6)
    with torch.no_grad():
        plain = model.loss({"features": feats, "poses": poses}, generator=torch.Generator().manual_seed(2))
        zero = model.loss(
            {"features": feats, "poses": poses}, generator=torch.Generator().manual_seed(2), noise_scale=0.0
        )
        wide = model.loss(
            {"features": feats, "poses": poses}, generator=torch.Generator().manual_seed(2), noise_scale=1.0
        )
        g = torch.Generator().manual_seed(2)
        t = torch.randint(0, 100, (4,), generator=g)
        noise = torch.randn(4, 3, 6, generator=g)
        noise = noise * (1.0 + torch.rand((4, 1, 1), generator=g))  # per-sample scale in [1, 2)
        eps = model.denoiser(model.schedule.q_sample(poses, t, noise), t, feats)
    assert zero["loss"].item() == plain["loss"].item()
    assert wide["noise_l1"].item() == pytest.approx((eps - noise).abs().mean().item(), rel=1e-5)
    assert wide["noise_l1"].item() != plain["noise_l1"].item()
    with pytest.raises(ConfigError, match="noise_scale"):
        model.loss({"features": feats, "poses": poses}, noise_scale=-0.5)


def test_decode_validates_shapes(model) -> None:
    with pytest.raises(ConfigError, match="window features"):
        model.decode(torch.zeros(1, 2, model.feature_dim))
    with pytest.raises(ConfigError, match="x_init"):
        model.decode(torch.zeros(1, 3, model.feature_dim), k=2, x_init=torch.zeros(1, 1, 3, 6))


def test_pose_normalisation_round_trip(model) -> None:
    rng = np.random.default_rng(0)
    t = rng.normal(size=(5, 3)) * 100 + np.array([5.7e6, 6.2e5, -110.0])
    q = geometry.quat_from_euler(rng.uniform(-0.2, 0.2, 5), rng.uniform(-0.2, 0.2, 5), rng.uniform(-3, 3, 5))
    model.pose_stats = PoseStats.from_translations(t)
    x = model.normalize_poses(t, q)
    assert x.dtype == torch.float32 and x.shape == (5, 6)
    t2, q2 = model.denormalize_poses(x)
    assert np.abs(t2 - t).max() < 0.05  # float32 normalised values, metres
    assert geometry.rotation_error_deg(q2, q).max() < 1e-3
    model.pose_stats = None
    with pytest.raises(ConfigError, match="pose statistics"):
        model.denormalize_poses(x)


def test_pose_statistics_keep_a_flat_axis_in_metres() -> None:
    # sim-town's poses lie on z = 0; an augmented copy lowered by 0.8 m must stay a small target, not 800 std.
    t = np.array([[0.0, 0.0, 0.0], [100.0, 50.0, 0.0], [200.0, -50.0, 0.0], [300.0, 0.0, 0.0]])
    stats = PoseStats.from_translations(t)
    assert stats.std[2] == 1.0 and stats.std[0] == pytest.approx(np.std(t[:, 0]))
    x = stats.encode(np.array([150.0, 0.0, -0.8]), np.array([1.0, 0.0, 0.0, 0.0]))
    assert x[2] == pytest.approx(-0.8)
    assert PoseStats.from_translations(t, min_std=0.5).std[2] == 0.5


def test_torch_quaternion_log_exp_match_numpy() -> None:
    rng = np.random.default_rng(1)
    q = geometry.quat_normalize(rng.normal(size=(20, 4)))
    lq = quat_log_torch(torch.from_numpy(q))
    np.testing.assert_allclose(lq.numpy(), geometry.quat_log(q), atol=1e-9)
    np.testing.assert_allclose(quat_exp_torch(lq).numpy(), geometry.quat_exp(geometry.quat_log(q)), atol=1e-9)
