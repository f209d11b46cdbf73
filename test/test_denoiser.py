"""The PoseDiffusion / DiffLoc denoiser: embeddings, pivot flag, real and binary trunks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from biloc_core.binary.layers import BinaryLinear
from biloc_core.errors import ConfigError
from biloc_core.models.denoiser import HarmonicEmbedding, PoseDenoiser, RealEncoderLayer, TimeEmbedding


def test_harmonic_embedding_matches_formula() -> None:
    x = torch.tensor([[0.3, -1.2, 0.0, 2.0, 0.5, -0.7]])
    e = HarmonicEmbedding(10)(x)
    assert e.shape == (1, 126)
    xn = x.numpy()[0]
    f = 2.0 ** np.arange(10)
    arg = (xn[:, None] * f).reshape(-1)  # channel-major
    np.testing.assert_allclose(e.numpy()[0], np.concatenate([np.sin(arg), np.cos(arg), xn]), rtol=1e-5, atol=1e-6)


def test_time_embedding_sinusoid() -> None:
    te = TimeEmbedding(8, 4)
    t = torch.tensor([0, 7])
    half = 4
    freqs = np.exp(-math.log(10000) * np.arange(half) / half)
    sin = np.concatenate([np.cos(7 * freqs), np.sin(7 * freqs)])
    h = torch.nn.functional.silu(te.fc1(torch.tensor(sin, dtype=torch.float32)))
    torch.testing.assert_close(te(t)[1], te.fc2(h))
    assert te(t).shape == (2, 4)


def test_paper_scale_real_denoiser_size_and_input_width() -> None:
    d = PoseDenoiser(384)
    assert d.input_proj.in_features == 639 and d.input_proj.out_features == 512
    assert sum(p.numel() for p in d.parameters()) == 17_266_054  # DiffLoc's denoiser: 17.27 M
    assert len(d.layers) == 8 and all(isinstance(layer, RealEncoderLayer) for layer in d.layers)
    assert d.head[0].out_features == 128 and isinstance(d.head[1], torch.nn.LayerNorm) and d.head[3].out_features == 6


def test_real_layer_matches_torch_transformer_layer() -> None:
    """Same computation as torch.nn.TransformerEncoderLayer(norm_first=True, ReLU) with copied weights."""
    torch.manual_seed(0)
    ours = RealEncoderLayer(16, 4, 32, dropout=0.0).eval()
    ref = torch.nn.TransformerEncoderLayer(16, 4, 32, dropout=0.0, batch_first=True, norm_first=True).eval()
    ref.self_attn.in_proj_weight.data.copy_(ours.in_proj.weight.data)
    ref.self_attn.in_proj_bias.data.copy_(ours.in_proj.bias.data)
    ref.self_attn.out_proj.weight.data.copy_(ours.out_proj.weight.data)
    ref.self_attn.out_proj.bias.data.copy_(ours.out_proj.bias.data)
    for a, b in (
        (ref.linear1, ours.linear1),
        (ref.linear2, ours.linear2),
        (ref.norm1, ours.norm1),
        (ref.norm2, ours.norm2),
    ):
        a.weight.data.copy_(b.weight.data)
        a.bias.data.copy_(b.bias.data)
    x = torch.randn(2, 3, 16)
    torch.testing.assert_close(ours(x), ref(x), atol=1e-5, rtol=1e-5)


def test_pivot_flag_marks_first_frame() -> None:
    torch.manual_seed(0)
    d = PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32, head_hidden=8, time_dim=8, time_out=8).eval()
    seen = {}
    d.input_proj.register_forward_hook(lambda m, i, o: seen.update(inp=i[0]))
    d(torch.zeros(2, 3, 6), torch.tensor([1, 2]), torch.zeros(2, 3, 8))
    flag = seen["inp"][..., -1]
    assert flag.tolist() == [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]


def test_binary_trunk_keeps_input_projection_and_head_real() -> None:
    d = PoseDenoiser(
        32, d_model=64, layers=2, heads=4, ffn_dim=128, head_hidden=16, time_dim=32, time_out=16, binary=True
    )
    binary = [n for n, m in d.named_modules() if getattr(m, "binary", False)]
    assert binary and all(n.startswith("layers.") for n in binary)
    assert any(isinstance(m, BinaryLinear) for m in d.layers[0].modules())
    assert not getattr(d.input_proj, "binary", False) and not getattr(d.head[0], "binary", False)
    out = d(torch.randn(5, 3, 6), torch.randint(0, 100, (5,)), torch.randn(5, 3, 32))
    assert out.shape == (5, 3, 6)
    out.abs().mean().backward()
    assert all(
        p.grad is not None and p.grad.abs().sum() > 0
        for n, p in d.named_parameters()
        if "layers.0.attn.attention.query.weight" in n
    )


def test_errors() -> None:
    d = PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32)
    with pytest.raises(ConfigError, match="features"):
        d(torch.zeros(1, 3, 6), torch.zeros(1, dtype=torch.long), torch.zeros(1, 3, 9))
    with pytest.raises(ConfigError, match="binary_options"):
        PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32, binary_options={"norm": "ln"})
    with pytest.raises(ConfigError, match="unknown binary decoder options"):
        PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32, binary=True, binary_options={"foo": 1})


@pytest.mark.parametrize("binary", [False, True])
def test_feature_standardisation_set_refresh_and_fold(binary: bool) -> None:
    torch.manual_seed(3)
    d = PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32, binary=binary).eval()
    x, t, z = torch.randn(5, 3, 6), torch.randint(0, 100, (5,)), 0.1 * torch.randn(5, 3, 8) + 2.0
    mean, std = z.reshape(-1, 8).mean(0), z.reshape(-1, 8).std(0)
    n_params = sum(p.numel() for p in d.parameters())
    with torch.no_grad():
        ref = d(x, t, (z - mean) / std)
        d.set_feature_standardisation(mean, std, preserve=False)  # a fresh decoder now sees standardised z
        torch.testing.assert_close(d(x, t, z), ref, rtol=1e-5, atol=1e-5)
        # a refresh with other statistics keeps the function of raw z
        d.set_feature_standardisation(mean + 0.3, 2.5 * std)
        assert torch.allclose(d.feature_inv_std, 1.0 / (2.5 * std))
        torch.testing.assert_close(d(x, t, z), ref, rtol=1e-4, atol=1e-4)
        # folding gives the plain architecture (identity constants) computing the same function
        d.fold_feature_standardisation()
        assert bool((d.feature_mean == 0).all()) and bool((d.feature_inv_std == 1).all())
        torch.testing.assert_close(d(x, t, z), ref, rtol=1e-4, atol=1e-4)
    assert sum(p.numel() for p in d.parameters()) == n_params
    with pytest.raises(ConfigError, match="shape"):
        d.set_feature_standardisation(mean[:4], std)
    with pytest.raises(ConfigError, match="positive"):
        d.set_feature_standardisation(mean, torch.zeros(8))


def test_a_state_dict_without_standardisation_buffers_loads_as_identity() -> None:
    torch.manual_seed(4)
    d = PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32).eval()
    old = {k: v for k, v in d.state_dict().items() if not k.startswith("feature_")}
    e = PoseDenoiser(8, d_model=16, layers=1, heads=2, ffn_dim=32).eval()
    e.set_feature_standardisation(torch.ones(8), 2 * torch.ones(8), preserve=False)
    e.load_state_dict(old)  # strict
    assert bool((e.feature_mean == 0).all()) and bool((e.feature_inv_std == 1).all())
    x, t, z = torch.randn(2, 3, 6), torch.randint(0, 100, (2,)), torch.randn(2, 3, 8)
    with torch.no_grad():
        torch.testing.assert_close(e(x, t, z), d(x, t, z))
