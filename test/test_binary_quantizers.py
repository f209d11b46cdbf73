"""Quantizers against NumPy references of the same formulas: values and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from biloc_core.binary.quantizers import (
    ApproxSign,
    BinaryActivation,
    LearnableBias,
    OneBitAttentionQuantizer,
    RPReLU,
    RSign,
    TwoBitAttentionQuantizer,
    binarize_weight,
    make_attention_quantizer,
    make_input_binarizer,
    sign_pm1,
)
from biloc_core.errors import ConfigError

pytestmark = pytest.mark.usefixtures("float64_default")


def np_sign(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0, 1.0, -1.0)


def np_approx_grad(u: np.ndarray) -> np.ndarray:
    return np.where((u >= -1) & (u < 0), 2 + 2 * u, np.where((u >= 0) & (u < 1), 2 - 2 * u, 0.0))


def test_sign_of_zero_is_plus_one():
    x = torch.tensor([-2.0, -0.0, 0.0, 1e-12, -1e-12, 3.0])
    assert sign_pm1(x).tolist() == [-1.0, 1.0, 1.0, 1.0, -1.0, 1.0]


def test_approx_sign_values_and_gradient():
    u_np = np.array([-1.5, -1.0, -0.75, -0.25, 0.0, 0.25, 0.5, 0.999, 1.0, 2.0])
    u = torch.tensor(u_np, requires_grad=True)
    g_np = np.linspace(0.5, 1.5, u_np.size)
    y = ApproxSign.apply(u)
    y.backward(torch.tensor(g_np))
    np.testing.assert_array_equal(y.detach().numpy(), np_sign(u_np))
    np.testing.assert_allclose(u.grad.numpy(), g_np * np_approx_grad(u_np), rtol=0, atol=1e-12)
    # hand-checked points: 2 + 2u at -0.75 = 0.5, 2 - 2u at 0.25 = 1.5, 0 outside [-1, 1)
    assert np_approx_grad(np.array([-0.75, 0.25, 1.0, -1.0])).tolist() == [0.5, 1.5, 0.0, 0.0]


@pytest.mark.parametrize("channel_dim, shape", [(-1, (4, 3, 6)), (1, (2, 6, 3, 4))])
def test_eq1_activation_forward_and_gradients(channel_dim, shape):
    rng = np.random.default_rng(0)
    a_np = rng.normal(0, 1, shape)
    c = shape[channel_dim]
    mod = BinaryActivation(c, channel_dim=channel_dim)
    with torch.no_grad():
        mod.alpha_raw.copy_(torch.tensor(rng.uniform(0.3, 2.0, c)))
        mod.beta.copy_(torch.tensor(rng.normal(0, 0.3, c)))
    a_np.flat[0] = mod.beta[0].item()  # exactly at the threshold: u = 0 -> +1
    bshape = [1] * len(shape)
    bshape[channel_dim] = c
    alpha = np.abs(mod.alpha_raw.detach().numpy()) + 1e-4
    beta = mod.beta.detach().numpy()
    a = torch.tensor(a_np, requires_grad=True)
    g_np = rng.normal(0, 1, shape)
    y = mod(a)
    y.backward(torch.tensor(g_np))
    u = (a_np - beta.reshape(bshape)) / alpha.reshape(bshape)
    np.testing.assert_array_equal(y.detach().numpy(), np_sign(u))
    assert y.detach().numpy().flat[0] == 1.0
    k = g_np * np_approx_grad(u)
    axes = tuple(i for i in range(len(shape)) if i != channel_dim % len(shape))
    np.testing.assert_allclose(a.grad.numpy(), k / alpha.reshape(bshape), atol=1e-12)
    np.testing.assert_allclose(mod.beta.grad.numpy(), (-k / alpha.reshape(bshape)).sum(axis=axes), atol=1e-12)
    # d alpha / d alpha_raw = sign(alpha_raw) = +1 here
    np.testing.assert_allclose(mod.alpha_raw.grad.numpy(), (-k * u / alpha.reshape(bshape)).sum(axis=axes), atol=1e-12)
    assert np.abs(mod.alpha_raw.grad.numpy()).sum() > 0


def test_eq1_alpha_stays_positive():
    mod = BinaryActivation(3)
    with torch.no_grad():
        mod.alpha_raw.copy_(torch.tensor([-0.5, 0.0, 2.0]))
    np.testing.assert_allclose(mod.alpha().detach().numpy(), [0.5001, 1e-4, 2.0001])


def test_rsign_is_threshold_then_approx_sign():
    mod = RSign(2)
    assert mod.alpha_raw is None
    with torch.no_grad():
        mod.beta.copy_(torch.tensor([0.5, -0.5]))
    a_np = np.array([[0.5, -0.2], [0.1, -0.5], [2.0, -2.0]])
    a = torch.tensor(a_np, requires_grad=True)
    y = mod(a)
    y.sum().backward()
    u = a_np - np.array([0.5, -0.5])
    np.testing.assert_array_equal(y.detach().numpy(), np_sign(u))
    np.testing.assert_allclose(a.grad.numpy(), np_approx_grad(u))
    np.testing.assert_allclose(mod.beta.grad.numpy(), -np_approx_grad(u).sum(axis=0))


def test_input_binarizer_factory():
    assert isinstance(make_input_binarizer("eq1", 4, -1), BinaryActivation)
    assert isinstance(make_input_binarizer("rsign", 4, -1), RSign)
    x = torch.randn(3, 4)
    assert torch.equal(make_input_binarizer("none", 4, -1)(x), x)
    with pytest.raises(ConfigError, match="input binarizer must be one of"):
        make_input_binarizer("sign", 4, -1)
    with pytest.raises(ConfigError, match="expects 4 channels"):
        BinaryActivation(4)(torch.randn(2, 5))


def _weight_case(shape: tuple[int, ...]) -> np.ndarray:
    rng = np.random.default_rng(1)
    w = rng.normal(0, 0.8, shape)
    w.flat[0] = 0.0  # sign(0) = +1
    w.flat[1] = 1.5  # outside the STE window
    w.flat[2] = -1.0  # on the window's edge (kept)
    return w


@pytest.mark.parametrize("shape", [(5, 7), (4, 3, 2, 2)])
def test_weight_eq2_forward_and_gradient(shape):
    w_np = _weight_case(shape)
    axes = tuple(range(1, len(shape)))
    rho = np.abs(w_np).mean(axis=axes, keepdims=True)
    g_np = np.random.default_rng(2).normal(0, 1, shape)
    w = torch.tensor(w_np, requires_grad=True)
    wb = binarize_weight(w, "eq2")
    wb.backward(torch.tensor(g_np))
    np.testing.assert_allclose(wb.detach().numpy(), rho * np_sign(w_np), atol=1e-12)
    assert wb.detach().numpy().flat[0] == pytest.approx(rho.flat[0])
    mask = (np.abs(w_np) <= 1).astype(float)
    np.testing.assert_allclose(w.grad.numpy(), rho * g_np * mask, atol=1e-12)
    assert w.grad.numpy().flat[1] == 0.0 and w.grad.numpy().flat[2] != 0.0


@pytest.mark.parametrize("shape", [(5, 7), (4, 3, 2, 2)])
def test_weight_unscaled_ste(shape):
    w_np = _weight_case(shape)
    axes = tuple(range(1, len(shape)))
    rho = np.abs(w_np).mean(axis=axes, keepdims=True)
    g_np = np.random.default_rng(3).normal(0, 1, shape)
    w = torch.tensor(w_np, requires_grad=True)
    wb = binarize_weight(w, "ste")
    wb.backward(torch.tensor(g_np))
    np.testing.assert_allclose(wb.detach().numpy(), rho * np_sign(w_np), atol=1e-12)
    np.testing.assert_allclose(w.grad.numpy(), g_np * (np.abs(w_np) <= 1), atol=1e-12)


@pytest.mark.parametrize("shape", [(5, 7), (4, 3, 2, 2)])
def test_weight_centred(shape):
    w_np = _weight_case(shape) + 0.3
    axes = tuple(range(1, len(shape)))
    rho = np.abs(w_np).mean(axis=axes, keepdims=True)  # before centring
    wc = w_np - w_np.mean(axis=axes, keepdims=True)
    g_np = np.random.default_rng(4).normal(0, 1, shape)
    w = torch.tensor(w_np, requires_grad=True)
    wb = binarize_weight(w, "centred")
    wb.backward(torch.tensor(g_np))
    np.testing.assert_allclose(wb.detach().numpy(), rho * np_sign(wc), atol=1e-12)
    gp = g_np * (np.abs(wc) <= 1)
    np.testing.assert_allclose(w.grad.numpy(), gp - gp.mean(axis=axes, keepdims=True), atol=1e-12)
    with pytest.raises(ConfigError, match="weight mode must be one of"):
        binarize_weight(w, "xnor")


def test_rprelu_and_learnable_bias():
    mod = RPReLU(3)
    with torch.no_grad():
        mod.gamma.copy_(torch.tensor([0.1, -0.2, 0.0]))
        mod.zeta.copy_(torch.tensor([1.0, 0.0, -1.0]))
        mod.slope.copy_(torch.tensor([0.25, 0.5, 0.1]))
    x_np = np.random.default_rng(5).normal(0, 1, (4, 2, 3))
    y = mod(torch.tensor(x_np)).detach().numpy()
    z = x_np - np.array([0.1, -0.2, 0.0])
    ref = np.where(z >= 0, z, np.array([0.25, 0.5, 0.1]) * z) + np.array([1.0, 0.0, -1.0])
    np.testing.assert_allclose(y, ref, atol=1e-12)
    img = RPReLU(3, channel_dim=1)
    img.load_state_dict(mod.state_dict())
    y_img = img(torch.tensor(np.transpose(x_np, (0, 2, 1)))).detach().numpy()
    np.testing.assert_allclose(np.transpose(y_img, (0, 2, 1)), ref, atol=1e-12)
    mid = RPReLU(3, channel_dim=2)
    mid.load_state_dict(mod.state_dict())
    x4 = torch.tensor(x_np[:, None].repeat(2, axis=1).transpose(0, 1, 3, 2).copy())
    y_mid = mid(x4).detach().numpy()  # (4, 2, 3, 2): channels on dim 2
    np.testing.assert_allclose(np.transpose(y_mid, (0, 1, 3, 2))[:, 0], ref, atol=1e-12)
    # gradients of the fused PReLU path against the piecewise derivative
    x = torch.tensor(x_np, requires_grad=True)
    (mod(x) * torch.tensor(x_np)).sum().backward()
    slope = np.where(z >= 0, 1.0, np.array([0.25, 0.5, 0.1]))
    np.testing.assert_allclose(x.grad.numpy(), slope * x_np, atol=1e-12)
    np.testing.assert_allclose(mod.zeta.grad.numpy(), x_np.sum(axis=(0, 1)), atol=1e-6)
    np.testing.assert_allclose(mod.slope.grad.numpy(), np.where(z < 0, z * x_np, 0).sum(axis=(0, 1)), atol=1e-6)
    lb = LearnableBias(3, channel_dim=1)
    with torch.no_grad():
        lb.bias.copy_(torch.tensor([1.0, 2.0, 3.0]))
    out = lb(torch.zeros(2, 3, 4, 5))
    assert out[:, 1].unique().tolist() == [2.0]


def test_one_bit_attention_quantizer():
    rng = np.random.default_rng(6)
    a_np = rng.uniform(0, 0.02, (2, 3, 4, 5))
    a_np[0, 0, 0, 0] = 0.0025  # exactly half a step: round(0.5) = 0 (round half to even)
    quant = OneBitAttentionQuantizer()
    assert quant.alpha.item() == pytest.approx(0.005)
    a = torch.tensor(a_np, requires_grad=True)
    g_np = rng.normal(0, 1, a_np.shape)
    y = quant(a)
    y.backward(torch.tensor(g_np))
    alpha = 0.005
    q = a_np / alpha
    ref = np.clip(np.round(q), 0, 1) * alpha
    np.testing.assert_allclose(y.detach().numpy(), ref, atol=1e-15)
    middle = (q >= 0) & (q <= 1)
    np.testing.assert_allclose(a.grad.numpy(), g_np * middle, atol=1e-12)
    grad_alpha = ((middle * (np.round(q) - q) + (q > 1)) * g_np).sum()
    assert quant.alpha.grad.item() == pytest.approx(grad_alpha, rel=1e-10)
    planes = quant.planes(a.detach())
    assert planes.shape == (1, *a_np.shape)
    assert set(planes.unique().tolist()) <= {0.0, 1.0}
    np.testing.assert_allclose((quant.scale() * planes.sum(0)).numpy(), ref, atol=1e-15)


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def test_two_bit_attention_quantizer_init_values_planes_and_gradients():
    rng = np.random.default_rng(7)
    heads = 3
    a_np = _softmax(rng.normal(0, 2, (2, heads, 5, 6)))
    quant = TwoBitAttentionQuantizer(heads)
    quant.train()
    a = torch.tensor(a_np, requires_grad=True)
    g_np = rng.normal(0, 1, a_np.shape)
    y = quant(a)
    y.backward(torch.tensor(g_np))
    x = 3 * a_np
    alpha = 2 * np.abs(x).mean(axis=(0, 2, 3)) / math.sqrt(3)
    zp = 0.1 * x.min(axis=(0, 2, 3))
    np.testing.assert_allclose(quant.alpha.detach().numpy(), alpha, rtol=1e-12)
    np.testing.assert_allclose(quant.zero_point.detach().numpy(), zp, rtol=1e-12)
    al, z = alpha.reshape(1, -1, 1, 1), zp.reshape(1, -1, 1, 1)
    v = x / al + z
    q = np.clip(np.round(v), 0, 3)
    np.testing.assert_allclose(y.detach().numpy(), q * al, atol=1e-12)
    assert set(np.unique(q).tolist()) <= {0.0, 1.0, 2.0, 3.0} and q.max() == 3.0 and q.min() == 0.0
    # clamp acts on the rounded value, so the gradient passes where 0 <= round(v) <= 3
    inside = ((np.round(v) >= 0) & (np.round(v) <= 3)).astype(float)
    assert (inside * ((v < 0) | (v > 3))).sum() > 0  # the case exists in this batch
    gs = heads / math.sqrt(x.size * 3)
    np.testing.assert_allclose(a.grad.numpy(), 3 * inside * g_np, atol=1e-12)
    np.testing.assert_allclose(
        quant.alpha.grad.numpy(), gs * ((q - inside * x / al) * g_np).sum(axis=(0, 2, 3)), atol=1e-12
    )
    np.testing.assert_allclose(quant.zero_point.grad.numpy(), gs * (al * inside * g_np).sum(axis=(0, 2, 3)), atol=1e-12)
    # three binary planes [q>=1] + [q>=2] + [q>=3] reconstruct the levels and the output
    planes = quant.planes(a.detach())
    assert planes.shape == (3, *a_np.shape)
    assert set(planes.unique().tolist()) <= {0.0, 1.0}
    np.testing.assert_array_equal(planes.sum(0).numpy(), q)
    np.testing.assert_array_equal(planes[1].numpy(), (q >= 2).astype(float))
    np.testing.assert_allclose((quant.scale() * planes.sum(0)).numpy(), y.detach().numpy(), atol=1e-12)
    # initialisation happens once: a second batch keeps alpha unless gradients move it
    before = quant.alpha.detach().clone()
    quant(torch.tensor(_softmax(rng.normal(0, 5, (2, heads, 5, 6)))))
    assert torch.equal(quant.alpha.detach(), before)


def test_two_bit_attention_quantizer_eval_does_not_initialise():
    quant = TwoBitAttentionQuantizer(2).eval()
    a = torch.full((1, 2, 2, 2), 0.5)
    out = quant(a)
    assert not bool(quant.initialized)
    np.testing.assert_allclose(out.detach().numpy(), np.full((1, 2, 2, 2), 2.0))  # round(1.5 + 0) = 2, times alpha 1
    with pytest.raises(ConfigError, match=r"expects \(B, 2, N, M\)"):
        quant(torch.zeros(1, 3, 2, 2))


def test_attention_quantizer_factory():
    assert make_attention_quantizer("none", 2) is None
    assert isinstance(make_attention_quantizer("1bit", 2), OneBitAttentionQuantizer)
    assert isinstance(make_attention_quantizer("2bit", 2), TwoBitAttentionQuantizer)
    with pytest.raises(ConfigError, match="attention quantizer must be one of"):
        make_attention_quantizer("4bit", 2)
