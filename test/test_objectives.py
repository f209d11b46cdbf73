"""Auxiliary objective: Sinkhorn marginals, a hand-solved 2x2 plan, mask range, pose cost, gradient flow."""

from __future__ import annotations

import math

import pytest
import torch

from biloc_core.errors import ConfigError
from biloc_core.objectives import (
    AuxiliaryObjective,
    aux_active,
    cosine_cost,
    plan_entropy,
    pose_distance,
    sinkhorn_log,
    stop_epoch_for,
)


def _quat_yaw(yaw: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], -1)


def test_sinkhorn_2x2_matches_closed_form() -> None:
    # C = [[0, 1], [1, 0]], uniform marginals: pi_11 = 1 / (2 (1 + e^(-1/eps))), <pi, C> = 1 / (1 + e^(1/eps)).
    cost = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
    for eps in (1.0, 0.5):
        plan = sinkhorn_log(cost, eps=eps, iters=20).exp()
        p11 = 1.0 / (2.0 * (1.0 + math.exp(-1.0 / eps)))
        assert plan[0, 0].item() == pytest.approx(p11, abs=1e-12)
        assert plan[0, 1].item() == pytest.approx(0.5 - p11, abs=1e-12)
        assert (plan * cost).sum().item() == pytest.approx(1.0 / (1.0 + math.exp(1.0 / eps)), abs=1e-12)
    # eps = 1: numbers by hand: 0.365529..., loss 0.268941...
    plan = sinkhorn_log(cost, eps=1.0, iters=20).exp()
    assert plan[0, 0].item() == pytest.approx(0.3655293, abs=1e-7)


def test_sinkhorn_marginals_and_entropy_bounds() -> None:
    gen = torch.Generator().manual_seed(0)
    cost = torch.rand(7, 5, generator=gen, dtype=torch.float64) * 3
    log_a = torch.log(torch.tensor([0.1, 0.2, 0.1, 0.2, 0.1, 0.2, 0.1], dtype=torch.float64))
    plan = sinkhorn_log(cost, eps=0.2, iters=500, log_a=log_a).exp()
    assert torch.allclose(plan.sum(1), log_a.exp(), atol=1e-9)
    assert torch.allclose(plan.sum(0), torch.full((5,), 0.2, dtype=torch.float64), atol=1e-12)
    # Uniform cost -> uniform plan, entropy 2 log N; strongly diagonal cost -> ~identity/N, entropy log N.
    n = 6
    flat = sinkhorn_log(torch.zeros(n, n), eps=0.1, iters=5)
    assert plan_entropy(flat).item() == pytest.approx(2 * math.log(n), abs=1e-5)
    diag = sinkhorn_log(10.0 * (1 - torch.eye(n)), eps=0.1, iters=50)
    assert plan_entropy(diag).item() == pytest.approx(math.log(n), abs=1e-3)


def test_sinkhorn_rejects_bad_settings() -> None:
    with pytest.raises(ConfigError, match="eps > 0"):
        sinkhorn_log(torch.zeros(2, 2), eps=0.0, iters=3)


def test_pose_distance_and_cosine_cost_values() -> None:
    t = torch.tensor([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]])
    q = _quat_yaw(torch.tensor([0.0, math.pi / 2]))
    dist, ang = pose_distance(t, q, t, q)
    assert dist[0, 1].item() == pytest.approx(5.0)
    assert ang[0, 1].item() == pytest.approx(math.pi / 2, abs=1e-5)
    assert ang[0, 0].item() == pytest.approx(0.0, abs=1e-3)
    # q and -q are the same rotation
    _, ang2 = pose_distance(t[:1], q[:1], t[:1], -q[:1])
    assert ang2.item() == pytest.approx(0.0, abs=1e-3)
    a = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    b = torch.tensor([[1.0, 1.0], [-3.0, 0.0]])
    c = cosine_cost(a, b)
    assert c[0, 0].item() == pytest.approx(1 - 1 / math.sqrt(2))
    assert c[0, 1].item() == pytest.approx(2.0)
    assert c[1, 1].item() == pytest.approx(1.0)


def _batch(f: int = 8, ds: int = 6, dt: int = 10, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(f, ds, generator=gen, requires_grad=True)
    z_star = torch.randn(f, dt, generator=gen)
    t = torch.cumsum(torch.rand(f, 3, generator=gen) * torch.tensor([2.0, 2.0, 0.0]), 0)
    q = _quat_yaw(torch.rand(f, generator=gen))
    return z, z_star, t, q


def test_mask_lies_in_half_open_unit_interval_and_variance_learns_mean_residual() -> None:
    z, z_star, t, q = _batch()
    obj = AuxiliaryObjective(6, 10, sinkhorn_iters=1)  # the variance does not depend on the plan
    out = obj(z, z_star, t, q)
    assert out.mask.shape == (10,)
    assert torch.all(out.mask >= 0.5) and torch.all(out.mask < 1.0)
    # The variance's NLL has its minimum at sigma^2 = mean r^2: descend on log_var only.
    opt = torch.optim.SGD([obj.log_var], lr=0.5)
    for _ in range(200):
        opt.zero_grad()
        obj(z, z_star, t, q).var_nll.backward()
        opt.step()
    with torch.no_grad():
        r2 = (obj.projection(z) - z_star).pow(2).mean()
    assert obj.log_var.exp().item() == pytest.approx(r2.item(), rel=1e-4)
    out = obj(z, z_star, t, q)
    # mean_c d_c^2 = 1 then, so the mask is neither all 0.5 nor all ~1.
    d2 = torch.log(out.mask / (1 - out.mask))
    assert d2.mean().item() == pytest.approx(1.0, rel=1e-3)


def test_feature_term_hand_values_and_detached_mask() -> None:
    obj = AuxiliaryObjective(2, 2, lambda1=1.0, lambda2=0.0)
    z = torch.tensor([[1.0, 0.0], [3.0, 0.0]], requires_grad=True)
    z_star = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    t = torch.zeros(2, 3)
    q = _quat_yaw(torch.zeros(2))
    out = obj(z, z_star, t, q)
    # residual r = [[1, 0], [2, 0]]; sigma^2 = 1; d^2 = [2.5, 0]; m = [sigmoid(2.5), 0.5]
    m0 = 1 / (1 + math.exp(-2.5))
    assert out.mask.tolist() == pytest.approx([m0, 0.5])
    assert out.feat.item() == pytest.approx(m0 * (1 + 2) / 4)
    out.feat.backward()
    # The mask is a detached weight: d feat / d z_00 = m0 / 4 (no term through the mask).
    assert z.grad[0, 0].item() == pytest.approx(m0 / 4)
    literal = AuxiliaryObjective(2, 2, lambda1=1.0, lambda2=0.0, mask_form="literal")
    lit = literal(z, z_star, t, q)
    # |m z - z*| = [m0 * 1 - 0, m0 * 3 - 1] on channel 0, 0 on channel 1
    assert lit.feat.item() == pytest.approx((m0 + (3 * m0 - 1)) / 4)


def test_ot_gradient_matches_finite_differences_unrolled() -> None:
    z, z_star, t, q = _batch(f=4, ds=3, dt=3)
    obj = AuxiliaryObjective(3, 3, lambda1=0.0, lambda2=1.0, sinkhorn_eps=0.3, sinkhorn_iters=30).double()
    z = z.detach().double().requires_grad_(True)
    z_star, t, q = z_star.double(), t.double(), q.double()
    out = obj(z, z_star, t, q)
    out.ot.backward()
    g = z.grad.clone()
    h = 1e-6
    for i, j in [(0, 0), (2, 1), (3, 2)]:
        zp = z.detach().clone()
        zm = z.detach().clone()
        zp[i, j] += h
        zm[i, j] -= h
        fd = (obj(zp, z_star, t, q).ot - obj(zm, z_star, t, q).ot).item() / (2 * h)
        assert g[i, j].item() == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_pose_scale_makes_the_plan_non_trivial() -> None:
    # Frames 1 m apart along a line whose teacher features vary smoothly with position (as neighbouring scans do):
    # with s_t = 10 m, eps = 0.1 neighbours share mass (entropy well above log F, below uniform 2 log F);
    # with metres unscaled against the cosine term (s_t = 1e-3 m) the plan collapses onto the diagonal.
    f = 8
    x = torch.arange(f) * 1.0
    t = torch.stack([x, torch.zeros(f), torch.zeros(f)], -1)
    q = _quat_yaw(torch.zeros(f))
    z_star = torch.stack([torch.cos(x / 20), torch.sin(x / 20), torch.ones(f), 0.5 * torch.cos(x / 10)], -1)
    z = z_star + 0.01
    spread = AuxiliaryObjective(4, 4, sinkhorn_eps=0.1, pose_scale_m=10.0)(z, z_star, t, q)
    collapsed = AuxiliaryObjective(4, 4, sinkhorn_eps=0.1, pose_scale_m=1e-3)(z, z_star, t, q)
    assert collapsed.plan_entropy.item() == pytest.approx(math.log(f), abs=1e-3)
    assert math.log(f) + 0.5 < spread.plan_entropy.item() < 2 * math.log(f) - 0.5
    assert spread.cost_pose.item() > 0.01


def test_projection_only_when_widths_differ_and_gradients_reach_z() -> None:
    z, z_star, t, q = _batch(ds=6, dt=10)
    obj = AuxiliaryObjective(6, 10, sinkhorn_iters=1)  # the variance does not depend on the plan
    assert isinstance(obj.projection, torch.nn.Linear)
    assert isinstance(AuxiliaryObjective(10, 10).projection, torch.nn.Identity)
    out = obj(z, z_star, t, q)
    out.total.backward()
    assert z.grad is not None and z.grad.abs().sum().item() > 0
    assert obj.projection.weight.grad.abs().sum().item() > 0
    with pytest.raises(ConfigError, match="expected z"):
        obj(z[:, :5], z_star, t, q)


def test_stop_epoch() -> None:
    assert stop_epoch_for(200, 0.4) == 80
    assert aux_active(79, 80) and not aux_active(80, 80)
    with pytest.raises(ConfigError):
        stop_epoch_for(10, 1.5)
