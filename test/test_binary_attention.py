"""Binary attention, MLP and encoder layer: a NumPy reference of the attention core, binary operands at every
binary product, K/V reduction, shapes on 3-token sequences, determinism and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from biloc_core.binary.attention import (
    BinaryMLP,
    BinaryMultiHeadAttention,
    BinarySelfAttention,
    BinaryTransformerEncoderLayer,
)
from biloc_core.binary.layers import BinaryMatmul, Matmul
from biloc_core.binary.options import BinaryOptions
from biloc_core.errors import ConfigError

pytestmark = pytest.mark.usefixtures("one_thread", "float64_default")


def np_sign(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0, 1.0, -1.0)


def np_bw(w: np.ndarray) -> np.ndarray:
    """Centred binary weight: rho (before centring) * sign(W - rowmean(W))."""
    return np.abs(w).mean(axis=1, keepdims=True) * np_sign(w - w.mean(axis=1, keepdims=True))


def np_prelu(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0, x, 0.25 * x)


def test_self_attention_matches_numpy_reference():
    rng = np.random.default_rng(0)
    d, h, n = 8, 2, 5
    att = BinarySelfAttention(
        d, h, BinaryOptions(attn_quant="1bit", weight_mode="centred", input_binarizer="rsign", qkv_binarizer="rsign")
    ).eval()
    with torch.no_grad():
        att.attn_quantizer.alpha.fill_(0.2)
        for mod in (att.query.binarize_input, att.key.binarize_input, att.value.binarize_input, att.bin_q):
            mod.beta.copy_(torch.tensor(rng.normal(0, 0.2, d)))
    x_np = rng.normal(0, 1, (2, n, d))
    out = att(torch.tensor(x_np)).detach().numpy()
    bn = 1 / np.sqrt(1 + 1e-5)

    def branch(lin):
        beta = lin.binarize_input.beta.detach().numpy()
        return np_prelu(bn * (np_sign(x_np - beta) @ np_bw(lin.weight.detach().numpy()).T) + x_np)

    q, k, v = branch(att.query), branch(att.key), branch(att.value)
    qb = np_sign(q - att.bin_q.beta.detach().numpy())
    kb, vb = np_sign(k), np_sign(v)

    def heads(t):
        return t.reshape(2, n, h, d // h).transpose(0, 2, 1, 3)

    s = heads(qb) @ heads(kb).transpose(0, 1, 3, 2) / math.sqrt(d // h)
    p = np.exp(s - s.max(-1, keepdims=True))
    p = p / p.sum(-1, keepdims=True)
    pq = np.clip(np.round(p / 0.2), 0, 1) * 0.2
    ctx = (pq @ heads(vb)).transpose(0, 2, 1, 3).reshape(2, n, d)
    ref = np_prelu(bn * ctx + q + k + v)
    np.testing.assert_allclose(out, ref, atol=1e-10)


@pytest.mark.parametrize("quant, levels", [("1bit", 1), ("2bit", 3), ("none", None)])
def test_binary_products_see_binary_operands(quant, levels):
    att = BinarySelfAttention(16, 4, BinaryOptions(attn_quant=quant)).train()
    seen: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    att.qk_matmul.register_forward_hook(lambda m, i, o: seen.__setitem__("qk", i))
    att.av_matmul.register_forward_hook(lambda m, i, o: seen.__setitem__("av", i))
    att(torch.randn(3, 6, 16))
    q, kt = seen["qk"]
    assert set(q.unique().tolist()) <= {-1.0, 1.0} and set(kt.unique().tolist()) <= {-1.0, 1.0}
    probs, v = seen["av"]
    assert set(v.unique().tolist()) <= {-1.0, 1.0}
    if levels is None:
        assert type(att.av_matmul) is Matmul and not att.av_matmul.binary
    else:
        assert isinstance(att.av_matmul, BinaryMatmul) and att.av_matmul.planes == levels
        scale = att.attn_quantizer.scale().detach()
        q_levels = (probs.detach() / scale).round()
        assert set(q_levels.unique().tolist()) <= set(float(i) for i in range(levels + 1))
        np.testing.assert_allclose((q_levels * scale).numpy(), probs.detach().numpy(), atol=1e-12)


def test_kv_reduction_needs_grid_and_keeps_shape():
    att = BinaryMultiHeadAttention(8, 2, kv_reduction=(2, 4))
    x = torch.randn(2, 4 * 8, 8)
    seen = {}
    att.attention.qk_matmul.register_forward_hook(lambda m, i, o: seen.__setitem__("k", i[1].shape))
    assert att(x, (4, 8)).shape == (2, 32, 8)
    assert seen["k"] == (2, 2, 4, 2 * 2)  # K^T: (B, heads, d_head, 4 pooled tokens)
    with pytest.raises(ConfigError, match="needs the token grid"):
        att(x)
    with pytest.raises(ConfigError, match="divisible by the number of heads"):
        BinarySelfAttention(10, 3)


def test_binary_mlp_shortcuts():
    mlp = BinaryMLP(4, 8, layerscale_init=None).eval()
    with torch.no_grad():
        mlp.fc1.weight.zero_()  # rho = 0: the binary branch vanishes, the shortcuts remain
        mlp.fc2.weight.zero_()
    x = torch.randn(2, 3, 4)
    h = torch.cat([x, x], dim=-1)
    h = torch.where(h >= 0, h, 0.25 * h)
    pooled = h.reshape(2, 3, 4, 2).mean(-1)
    ref = torch.where(pooled >= 0, pooled, 0.25 * pooled)
    np.testing.assert_allclose(mlp(x).detach().numpy(), ref.numpy(), atol=1e-12)
    with pytest.raises(ConfigError, match="multiple of dim"):
        BinaryMLP(4, 6)


@pytest.mark.parametrize("quant", ["none", "1bit", "2bit"])
@pytest.mark.parametrize("norm", ["bn", "ln"])
def test_encoder_layer_on_three_tokens(quant, norm):
    torch.manual_seed(0)
    layer = BinaryTransformerEncoderLayer(32, 4, 64, BinaryOptions(norm=norm, attn_quant=quant))
    x = torch.randn(6, 3, 32)
    y = layer(x)
    assert y.shape == (6, 3, 32) and torch.isfinite(y).all()
    y.square().mean().backward()
    for name, mod in layer.named_modules():
        if getattr(mod, "binary", False) and hasattr(mod, "weight"):
            assert mod.weight.grad is not None and mod.weight.grad.abs().sum() > 0, name
    layer.eval()
    with torch.no_grad():
        a, b = layer(x), layer(x)
        single = layer(x[:1])
    assert torch.equal(a, b)
    np.testing.assert_allclose(single.numpy(), a[:1].numpy(), atol=1e-12)
    with pytest.raises(ConfigError, match=r"expects \(B, L, D\)"):
        layer(torch.randn(3, 32))
