"""Binary layers against NumPy references: BinaryLinear, BinaryConv2d (grouped, dilated), BinaryMatmul,
patch merging, token norms and the frame pooling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.binary.attention import BinarySelfAttention
from biloc_core.binary.layers import (
    BinaryConv2d,
    BinaryLinear,
    BinaryMatmul,
    BinaryPatchMerging,
    FramePooling,
    LayerScale,
    Matmul,
    RealPatchMerging,
    TokenNorm,
    grid_to_tokens,
    tokens_to_grid,
)
from biloc_core.binary.options import BinaryOptions
from biloc_core.complexity import count_macs
from biloc_core.errors import ConfigError
from biloc_core.optim import build_adamw

pytestmark = pytest.mark.usefixtures("float64_default")


def np_sign(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0, 1.0, -1.0)


def np_approx_grad(u: np.ndarray) -> np.ndarray:
    return np.where((u >= -1) & (u < 0), 2 + 2 * u, np.where((u >= 0) & (u < 1), 2 - 2 * u, 0.0))


def np_binary_weight(w: np.ndarray) -> np.ndarray:
    axes = tuple(range(1, w.ndim))
    return np.abs(w).mean(axis=axes, keepdims=True) * np_sign(w)


def np_conv2d(x: np.ndarray, w: np.ndarray, stride: int, padding: int, dilation: int, groups: int) -> np.ndarray:
    """Direct grouped, dilated convolution (cross-correlation) with zero padding; x (B, C, H, W)."""
    b, c, h, wd = x.shape
    co, cig, kh, kw = w.shape
    xp = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    ho = (h + 2 * padding - dilation * (kh - 1) - 1) // stride + 1
    wo = (wd + 2 * padding - dilation * (kw - 1) - 1) // stride + 1
    out = np.zeros((b, co, ho, wo))
    cog = co // groups
    for o in range(co):
        g = o // cog
        for i in range(ho):
            for j in range(wo):
                patch = xp[
                    :,
                    g * cig : (g + 1) * cig,
                    i * stride : i * stride + dilation * (kh - 1) + 1 : dilation,
                    j * stride : j * stride + dilation * (kw - 1) + 1 : dilation,
                ]
                out[:, o, i, j] = (patch * w[o]).sum(axis=(1, 2, 3))
    return out


def test_binary_linear_forward_with_each_input_binarizer():
    rng = np.random.default_rng(0)
    x_np = rng.normal(0, 1, (3, 4, 6))
    for kind in ("eq1", "rsign"):
        lin = BinaryLinear(6, 5, bias=True, options=BinaryOptions(weight_mode="ste", input_binarizer=kind))
        assert lin.binary is True and isinstance(lin, nn.Linear)
        with torch.no_grad():
            lin.binarize_input.beta.copy_(torch.tensor(rng.normal(0, 0.3, 6)))
            lin.bias.copy_(torch.tensor(rng.normal(0, 1, 5)))
        beta = lin.binarize_input.beta.detach().numpy()
        ref = np_sign(x_np - beta) @ np_binary_weight(lin.weight.detach().numpy()).T + lin.bias.detach().numpy()
        np.testing.assert_allclose(lin(torch.tensor(x_np)).detach().numpy(), ref, atol=1e-12)
    # "none": the input is taken as already binary and used as is
    lin = BinaryLinear(6, 5, options=BinaryOptions(input_binarizer="none"))
    xb = np_sign(x_np)
    ref = xb @ np_binary_weight(lin.weight.detach().numpy()).T
    np.testing.assert_allclose(lin(torch.tensor(xb)).detach().numpy(), ref, atol=1e-12)
    with pytest.raises(ConfigError, match="weight mode must be one of"):
        BinaryLinear(6, 5, options=BinaryOptions(weight_mode="dorefa"))


def test_binary_linear_gradients_eq2():
    rng = np.random.default_rng(1)
    lin = BinaryLinear(6, 4, options=BinaryOptions(weight_mode="eq2", input_binarizer="eq1"))
    with torch.no_grad():
        lin.weight.mul_(4.0)  # push some weights outside [-1, 1]
    w_np = lin.weight.detach().numpy().copy()
    assert (np.abs(w_np) > 1).any()
    x_np = rng.normal(0, 1, (5, 6))
    g_np = rng.normal(0, 1, (5, 4))
    x = torch.tensor(x_np, requires_grad=True)
    lin(x).backward(torch.tensor(g_np))
    alpha = np.abs(lin.binarize_input.alpha_raw.detach().numpy()) + 1e-4
    u = x_np / alpha  # beta = 0
    xb = np_sign(u)
    rho = np.abs(w_np).mean(axis=1, keepdims=True)
    np.testing.assert_allclose(lin.weight.grad.numpy(), rho * (g_np.T @ xb) * (np.abs(w_np) <= 1), atol=1e-10)
    wb = np_binary_weight(w_np)
    np.testing.assert_allclose(x.grad.numpy(), (g_np @ wb) * np_approx_grad(u) / alpha, atol=1e-10)


@pytest.mark.parametrize("groups, dilation, padding, stride", [(1, 1, 0, 1), (2, 2, 2, 1), (4, 3, 3, 1), (1, 1, 0, 2)])
def test_binary_conv2d_matches_reference(groups, dilation, padding, stride):
    rng = np.random.default_rng(2)
    conv = BinaryConv2d(
        8,
        8,
        3 if stride == 1 else 2,
        stride=stride,
        padding=padding,
        dilation=dilation,
        groups=groups,
        bias=True,
        options=BinaryOptions(weight_mode="centred", input_binarizer="rsign"),
    )
    assert conv.binary is True and isinstance(conv, nn.Conv2d)
    with torch.no_grad():
        conv.binarize_input.beta.copy_(torch.tensor(rng.normal(0, 0.2, 8)))
    x_np = rng.normal(0, 1, (2, 8, 6, 7))
    w_np = conv.weight.detach().numpy()
    rho = np.abs(w_np).mean(axis=(1, 2, 3), keepdims=True)
    wb = rho * np_sign(w_np - w_np.mean(axis=(1, 2, 3), keepdims=True))
    xb = np_sign(x_np - conv.binarize_input.beta.detach().numpy().reshape(1, -1, 1, 1))
    ref = np_conv2d(xb, wb, stride, padding, dilation, groups) + conv.bias.detach().numpy().reshape(1, -1, 1, 1)
    np.testing.assert_allclose(conv(torch.tensor(x_np)).detach().numpy(), ref, atol=1e-10)


def test_real_mode_layers_are_plain_real_layers():
    """weight_mode / input_binarizer "real": the layer computes F.linear / F.conv2d of the real input and weight,
    with the real gradients; it is no binary site (cost counters, AdamW's binary group, binary attention)."""
    torch.manual_seed(3)
    x = torch.randn(4, 6, requires_grad=True)
    real = BinaryOptions(weight_mode="real", input_binarizer="real", qkv_binarizer="real", attn_quant="none")
    lin = BinaryLinear(6, 5, bias=True, options=real)
    ref = nn.Linear(6, 5)
    ref.load_state_dict(lin.state_dict())
    xr = x.detach().clone().requires_grad_(True)
    lin(x).pow(2).sum().backward()
    ref(xr).pow(2).sum().backward()
    torch.testing.assert_close(lin(x), ref(xr), rtol=0, atol=0)
    torch.testing.assert_close(lin.weight.grad, ref.weight.grad)
    torch.testing.assert_close(x.grad, xr.grad)
    conv = BinaryConv2d(8, 8, 3, padding=1, groups=4, options=real)
    img = torch.randn(2, 8, 5, 7)
    torch.testing.assert_close(conv(img), F.conv2d(img, conv.weight, None, 1, 1, 1, 4), rtol=0, atol=0)
    assert lin.binary is False and conv.binary is False
    # a binary weight with real inputs (or the reverse) is not a binary product either
    assert BinaryLinear(6, 5, options=BinaryOptions(weight_mode="real")).binary is False
    assert BinaryLinear(6, 5, options=BinaryOptions(input_binarizer="real")).binary is False
    groups = {
        g["name"]: g["params"] for g in build_adamw([nn.Sequential(lin, BinaryLinear(5, 3))], 1e-3, 0.01).param_groups
    }
    assert any(p is lin.weight for p in groups["decay"]) and not any(p is lin.weight for p in groups["binary"])
    # attention with real Q / K / V: both products real, however the probabilities are quantized
    att = BinarySelfAttention(8, 2, real)
    assert type(att.qk_matmul) is Matmul and type(att.av_matmul) is Matmul
    with count_macs(att) as counted:
        att(torch.randn(2, 6, 8))
    assert sum(counted.binary.values()) == 0 and sum(counted.real.values()) > 0
    with pytest.raises(ConfigError, match="or be 'real'"):
        BinaryOptions(qkv_binarizer="none")


def test_matmul_modules_and_macs():
    a, b = torch.randn(2, 3, 4, 5), torch.randn(2, 3, 5, 6)
    mm = BinaryMatmul(planes=3)
    assert mm.binary is True and mm.planes == 3 and Matmul.binary is False
    np.testing.assert_allclose(mm(a, b).numpy(), (a @ b).numpy())
    assert Matmul.macs(a.shape, b.shape) == 2 * 3 * 4 * 5 * 6
    assert Matmul.macs((4, 5), (1, 5, 7)) == 4 * 5 * 7
    with pytest.raises(ConfigError, match="planes >= 1"):
        BinaryMatmul(planes=0)


def test_token_norm_bn_and_ln():
    x = torch.randn(3, 7, 4) * 3 + 1
    bn = TokenNorm(4, "bn").train()
    y = bn(x).detach().numpy().reshape(-1, 4)
    np.testing.assert_allclose(y.mean(axis=0), 0, atol=1e-10)
    np.testing.assert_allclose(y.var(axis=0), 1, atol=1e-4)
    ln = TokenNorm(4, "ln")
    np.testing.assert_allclose(ln(x).detach().numpy().mean(axis=-1), 0, atol=1e-10)
    with pytest.raises(ConfigError, match="norm kind must be one of"):
        TokenNorm(4, "gn")


def test_frame_pooling_and_layerscale():
    pool = FramePooling(3)
    x_np = np.random.default_rng(3).normal(0, 1, (2, 5, 3))
    w = pool.weight_head.weight.detach().numpy()
    bias = pool.weight_head.bias.detach().numpy()
    s = 1 / (1 + np.exp(-(x_np @ w.T + bias)))
    np.testing.assert_allclose(pool(torch.tensor(x_np)).detach().numpy(), (x_np * (1 + s)).mean(axis=1), atol=1e-12)
    ls = LayerScale(3, 0.0)
    assert torch.equal(ls(torch.randn(2, 3)), torch.zeros(2, 3))


def test_grid_tokens_round_trip():
    g = torch.randn(2, 3, 4, 5)
    t = grid_to_tokens(g)
    assert t.shape == (2, 20, 3)
    assert torch.equal(t[:, 6], g[:, :, 1, 1])  # row-major
    assert torch.equal(tokens_to_grid(t, (4, 5)), g)
    with pytest.raises(ConfigError, match="expected 4 x 4 = 16 tokens"):
        tokens_to_grid(t, (4, 4))


def test_binary_patch_merging_matches_reference():
    rng = np.random.default_rng(4)
    merge = BinaryPatchMerging(4, 8, (4, 6), BinaryOptions(weight_mode="ste", input_binarizer="rsign")).eval()
    x_np = rng.normal(0, 1, (2, 24, 4))
    out = merge(torch.tensor(x_np)).detach().numpy()
    assert out.shape == (2, 6, 8)
    eps = 1e-5
    xn = x_np / np.sqrt(1 + eps)  # fresh BatchNorm in eval: running mean 0, var 1
    grid = xn.transpose(0, 2, 1).reshape(2, 4, 4, 6)
    res = grid.reshape(2, 4, 2, 2, 3, 2).mean(axis=(3, 5)).reshape(2, 4, 6).transpose(0, 2, 1)
    res = np.concatenate([res, res], axis=-1)
    y = np_conv2d(np_sign(grid), np_binary_weight(merge.conv.weight.detach().numpy()), 2, 0, 1, 1)
    y = y.reshape(2, 8, 6).transpose(0, 2, 1) / np.sqrt(1 + eps)
    z = y + res
    ref = np.where(z >= 0, z, 0.25 * z) + merge.pos.detach().numpy()
    np.testing.assert_allclose(out, ref, atol=1e-10)
    with pytest.raises(ConfigError, match="multiple of in_dim"):
        BinaryPatchMerging(4, 6, (4, 6))
    with pytest.raises(ConfigError, match="even grid"):
        BinaryPatchMerging(4, 8, (3, 6))


def test_real_patch_merging_shape_and_no_binary_layers():
    merge = RealPatchMerging(4, 8, (4, 6))
    assert merge(torch.randn(2, 24, 4)).shape == (2, 6, 8)
    assert not any(getattr(m, "binary", False) for m in merge.modules())
