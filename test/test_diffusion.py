"""Diffusion schedule, forward process and DDIM sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from biloc_core.diffusion import DiffusionConfig, DiffusionSchedule, ddim_timesteps, x0_bounds
from biloc_core.errors import ConfigError


def test_schedule_values_match_numpy() -> None:
    s = DiffusionSchedule()
    betas = np.linspace(1e-4, 0.1, 100)
    abar = np.cumprod(1.0 - betas)
    np.testing.assert_allclose(s.betas.numpy(), betas, rtol=1e-6)
    np.testing.assert_allclose(s.alpha_bar.numpy(), abar, rtol=1e-5)
    assert s.alpha_bar[-1].item() == pytest.approx(abar[-1], rel=1e-4)
    assert abar[-1] < 1e-2  # x_T is nearly pure noise


def test_ddim_timesteps_as_diffloc_spaces_them() -> None:
    assert ddim_timesteps(100, 10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    t15 = ddim_timesteps(100, 15)
    assert len(t15) == 15 and t15[0] == 99 and t15 == sorted(t15, reverse=True) and t15[-1] >= 0
    assert ddim_timesteps(100, 100) == list(range(99, -1, -1))
    with pytest.raises(ConfigError, match="DDIM steps"):
        ddim_timesteps(100, 0)


def test_q_sample_formula() -> None:
    s = DiffusionSchedule()
    x0 = torch.randn(4, 3, 6)
    eps = torch.randn(4, 3, 6)
    t = torch.tensor([0, 10, 50, 99])
    xt = s.q_sample(x0, t, eps)
    a = s.alpha_bar[t].reshape(4, 1, 1)
    torch.testing.assert_close(xt, a.sqrt() * x0 + (1 - a).sqrt() * eps)
    torch.testing.assert_close(s.predict_x0(xt, t, eps), x0, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("steps", [10, 15, 1])
def test_ddim_oracle_returns_x0(steps: int) -> None:
    """x_T from a known x0 by the forward process, denoised with the true noise, returns x0."""
    s = DiffusionSchedule()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 3, 6, generator=g) * 2.0
    eps = torch.randn(5, 3, 6, generator=g)
    x_t = s.q_sample(x0, torch.full((5,), ddim_timesteps(100, steps)[0]), eps)
    calls: list[int] = []

    def oracle(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(int(t[0]))
        return eps

    out = s.ddim_sample(oracle, x_t, steps)
    assert calls == ddim_timesteps(100, steps)  # every call is used, no wasted last step
    assert (out - x0).abs().max().item() < 1e-5


@pytest.mark.parametrize("clip", [0.0, 3.0])
def test_ddim_x0_prediction_runs_the_chain_the_noise_prediction_implies(clip: float) -> None:
    """A network that outputs x0_hat gives the same chain as one that outputs the eps_hat that x0_hat implies."""
    s = DiffusionSchedule()
    g = torch.Generator().manual_seed(3)
    x_t = torch.randn(4, 3, 6, generator=g)
    target = 4.0 * torch.randn(4, 3, 6, generator=g)  # partly outside the clip: the clamp must act the same
    bounds = x0_bounds(clip)

    def x0_net(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return target * (1.0 + 0.01 * t.reshape(-1, 1, 1)) + 0.1 * x  # depends on x_t and t

    def eps_net(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return s.eps_from_x0(x, t, x0_net(x, t))

    out_x0 = s.ddim_sample(x0_net, x_t, 10, bounds, prediction="x0")
    out_eps = s.ddim_sample(eps_net, x_t, 10, bounds)
    torch.testing.assert_close(out_x0, out_eps, atol=1e-4, rtol=1e-5)
    # the oracle: a network returning the true x0 recovers it in one step or ten
    x0 = torch.rand(4, 3, 6, generator=g) - 0.5
    x_99 = s.q_sample(x0, torch.full((4,), 99), torch.randn(4, 3, 6, generator=g))
    for steps in (1, 10):
        torch.testing.assert_close(s.ddim_sample(lambda x, t: x0, x_99, steps, prediction="x0"), x0)
    with pytest.raises(ConfigError, match="prediction"):
        s.ddim_sample(x0_net, x_t, 10, prediction="v")


def test_ddim_uses_last_prediction() -> None:
    """The result is the LAST call's x0 estimate (DiffLoc returned the previous one)."""
    s = DiffusionSchedule()
    x = torch.zeros(1, 3, 6)

    def fn(xt: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return torch.full_like(xt, 1.0 if int(t[0]) == 9 else 0.0)

    out = s.ddim_sample(fn, x, 10)
    a = s.alpha_bar[9]
    # all earlier steps keep x = 0; the last maps x_9 = 0 with eps = 1 to -sqrt(1-a)/sqrt(a)
    torch.testing.assert_close(out, torch.full_like(x, float(-(1 - a).sqrt() / a.sqrt())))


def test_x0_clip_bounds_every_estimate_and_leaves_poses_inside_alone() -> None:
    s = DiffusionSchedule()
    bounds = x0_bounds(2.0)
    assert bounds is not None and bounds.tolist() == pytest.approx(
        [2.0, 2.0, 2.0, math.pi / 2, math.pi / 2, math.pi / 2]
    )
    assert x0_bounds(0.0) is None
    with pytest.raises(ConfigError, match="x0_clip"):
        x0_bounds(-1.0)
    g = torch.Generator().manual_seed(1)
    # the oracle of an x0 inside the bounds is unchanged by clipping
    x0 = torch.rand(4, 3, 6, generator=g) * 2.0 - 1.0
    eps = torch.randn(4, 3, 6, generator=g)
    x_t = s.q_sample(x0, torch.full((4,), 99), eps)
    out = s.ddim_sample(lambda x, t: eps, x_t, 10, bounds)
    assert (out - x0).abs().max().item() < 1e-5
    # a noise predictor that throws the estimate far away: every step's x0 is clamped, so the chain stays bounded
    seen: list[torch.Tensor] = []

    def wild(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.append(x.clone())
        return -50.0 * torch.ones_like(x)

    out = s.ddim_sample(wild, x_t, 10, bounds)
    torch.testing.assert_close(out, bounds.expand_as(out), atol=1e-4, rtol=0)  # the estimate sits on the bound
    free = s.ddim_sample(lambda x, t: -50.0 * torch.ones_like(x), x_t, 10)
    assert float(free.abs().max()) > 100.0  # without the clamp the same chain leaves the map
    assert all(float(x.abs().max()) < 60.0 for x in seen)


def test_config_validation_and_round_trip() -> None:
    c = DiffusionConfig(ddim_steps=15, hypotheses=4)
    assert DiffusionConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ConfigError, match="ddim_steps"):
        DiffusionConfig(ddim_steps=101)
    assert DiffusionConfig.from_dict({"timesteps": 100}).x0_clip == 0.0  # files from before the option: off
    assert DiffusionConfig.from_dict(DiffusionConfig(x0_clip=3.0).to_dict()).x0_clip == 3.0
    with pytest.raises(ConfigError, match="x0_clip"):
        DiffusionConfig(x0_clip=float("nan"))
    with pytest.raises(ConfigError, match="betas"):
        DiffusionConfig(beta_start=0.2, beta_end=0.1)
    assert DiffusionConfig.from_dict({"timesteps": 100}).prediction == "eps"  # files from before the option
    assert DiffusionConfig.from_dict(DiffusionConfig(prediction="x0").to_dict()).prediction == "x0"
    with pytest.raises(ConfigError, match="prediction"):
        DiffusionConfig(prediction="v")
