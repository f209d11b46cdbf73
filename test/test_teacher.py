"""The real-valued DiffLoc encoder and its DINOv2 initialisation from a local file."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from biloc_core.errors import ConfigError, ModelFileError
from biloc_core.models.teacher import (
    TeacherEncoder,
    adapt_patch_kernel,
    interpolate_pos_embed,
    load_dinov2_weights,
    read_state_dict,
)

SMALL = dict(dim=24, depth=2, heads=3, stem_base=4, stem_hidden=8, drop_path=0.0)


def test_paper_scale_parameter_counts() -> None:
    m = TeacherEncoder()
    count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    assert count(m.patch_embed) == 1_290_688  # DiffLoc ConvStem: 1.29 M
    vit = count(m.blocks) + m.pos_embed.numel() + m.cls_token.numel() + count(m.norm)
    assert abs(vit / 1e6 - 21.40) < 0.01  # ViT-S: 21.40 M
    assert m.grid == (8, 32) and m.pos_embed.shape == (1, 257, 384)


@pytest.mark.parametrize("stem", ["conv", "patch"])
def test_shapes_and_weighted_mean(stem: str) -> None:
    torch.manual_seed(0)
    m = TeacherEncoder(stem=stem, **SMALL).eval()
    x = torch.randn(2, 5, 32, 512)
    z = m(x)
    assert z.shape == (2, 24)
    tok = m.tokens(x)
    assert tok.shape == (2, 256, 24)
    w = torch.sigmoid(tok @ m.token_weight.weight.T + m.token_weight.bias)  # (2, 256, 1)
    torch.testing.assert_close(z, (tok * (1 + w)).mean(dim=1))
    torch.testing.assert_close(m(x), z)  # eval mode is deterministic


def test_rejects_bad_input() -> None:
    m = TeacherEncoder(**SMALL)
    with pytest.raises(ConfigError, match="expected images"):
        m(torch.zeros(1, 3, 32, 512))
    with pytest.raises(ConfigError, match="stem"):
        TeacherEncoder(stem="resnet", **SMALL)


def _dinov2_state(dim: int = 24, depth: int = 3, grid: int = 5, seed: int = 1) -> dict[str, torch.Tensor]:
    """A tiny checkpoint with DINOv2's key names and layout (ViT/14, 3-channel patch kernel, square grid)."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    sd = {
        "cls_token": r(1, 1, dim),
        "pos_embed": r(1, 1 + grid * grid, dim),
        "mask_token": r(1, dim),
        "patch_embed.proj.weight": r(dim, 3, 14, 14),
        "patch_embed.proj.bias": r(dim),
        "norm.weight": r(dim),
        "norm.bias": r(dim),
    }
    for i in range(depth):
        p = f"blocks.{i}."
        sd.update(
            {
                p + "norm1.weight": r(dim),
                p + "norm1.bias": r(dim),
                p + "attn.qkv.weight": r(3 * dim, dim),
                p + "attn.qkv.bias": r(3 * dim),
                p + "attn.proj.weight": r(dim, dim),
                p + "attn.proj.bias": r(dim),
                p + "ls1.gamma": r(dim),
                p + "norm2.weight": r(dim),
                p + "norm2.bias": r(dim),
                p + "mlp.fc1.weight": r(4 * dim, dim),
                p + "mlp.fc1.bias": r(4 * dim),
                p + "mlp.fc2.weight": r(dim, 4 * dim),
                p + "mlp.fc2.bias": r(dim),
                p + "ls2.gamma": r(dim),
            }
        )
    return sd


@pytest.mark.parametrize("fmt", ["safetensors", "torch"])
def test_dinov2_loading_patch_stem(tmp_path, fmt: str) -> None:
    sd = _dinov2_state()
    path = tmp_path / ("dinov2.safetensors" if fmt == "safetensors" else "dinov2.pth")
    if fmt == "safetensors":
        save_file(sd, str(path))
    else:
        torch.save({"model": {"backbone." + k: v for k, v in sd.items()}}, path)
    m = TeacherEncoder(stem="patch", **SMALL)
    rep = load_dinov2_weights(m, path)
    # blocks copied exactly (the model has 2 of the checkpoint's 3 blocks)
    torch.testing.assert_close(m.blocks[1].attn.qkv.weight.data, sd["blocks.1.attn.qkv.weight"])
    torch.testing.assert_close(m.blocks[0].ls2.gamma.data, sd["blocks.0.ls2.gamma"])
    torch.testing.assert_close(m.norm.weight.data, sd["norm.weight"])
    torch.testing.assert_close(m.cls_token.data, sd["cls_token"])
    assert "blocks.2.attn.qkv.weight" in rep.skipped and "mask_token" in rep.skipped
    # patch kernel: 3 -> 5 channels (RGB repeated as R, G, B, R, G times 3/5), 14x14 -> 4x16 keeping each sum
    w = m.patch_embed.proj.weight.data
    assert w.shape == (24, 5, 4, 16)
    s = sd["patch_embed.proj.weight"].sum(dim=(2, 3)).numpy()  # (24, 3)
    want = np.stack([s[:, 0], s[:, 1], s[:, 2], s[:, 0], s[:, 1]], axis=1) * 3 / 5
    np.testing.assert_allclose(w.sum(dim=(2, 3)).numpy(), want, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(m.patch_embed.proj.bias.data, sd["patch_embed.proj.bias"])
    # position embedding: CLS kept, 5x5 grid resampled to 8x32; the corner follows the checkpoint's corner trend
    pe = m.pos_embed.data
    assert pe.shape == (1, 257, 24)
    torch.testing.assert_close(pe[:, 0], sd["pos_embed"][:, 0])
    const = torch.ones(1, 26, 24) * 0.5
    torch.testing.assert_close(interpolate_pos_embed(const, (8, 32)), torch.ones(1, 257, 24) * 0.5)
    assert set(rep.adapted) == {"patch_embed.proj.weight", "pos_embed"}
    assert m(torch.randn(1, 5, 32, 512)).shape == (1, 24)


def test_dinov2_loading_conv_stem_keeps_stem(tmp_path) -> None:
    save_file(_dinov2_state(), str(tmp_path / "d.safetensors"))
    m = TeacherEncoder(stem="conv", **SMALL)
    before = m.patch_embed.proj.weight.clone()
    rep = load_dinov2_weights(m, tmp_path / "d.safetensors")
    torch.testing.assert_close(m.patch_embed.proj.weight, before)
    assert "patch_embed.proj.weight" in rep.skipped and "ConvStem" in rep.skipped["patch_embed.proj.weight"]
    assert "blocks.0.mlp.fc1.weight" in rep.loaded


def test_adapt_patch_kernel_channels() -> None:
    w = torch.arange(2 * 3 * 14 * 14, dtype=torch.float32).reshape(2, 3, 14, 14)
    out = adapt_patch_kernel(w, 5, (14, 14))  # spatially unchanged
    torch.testing.assert_close(out[:, 3], w[:, 0] * 3 / 5)
    torch.testing.assert_close(out[:, 4], w[:, 1] * 3 / 5)


def test_dinov2_errors(tmp_path) -> None:
    m = TeacherEncoder(stem="patch", **SMALL)
    with pytest.raises(ModelFileError, match="does not exist"):
        load_dinov2_weights(m, tmp_path / "missing.safetensors")
    (tmp_path / "junk.pth").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ModelFileError, match="cannot read"):
        read_state_dict(tmp_path / "junk.pth")
    save_file(_dinov2_state(dim=32), str(tmp_path / "wide.safetensors"))
    with pytest.raises(ConfigError, match="shape"):
        load_dinov2_weights(m, tmp_path / "wide.safetensors")
    save_file({"foo.weight": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ModelFileError, match="no transformer block"):
        load_dinov2_weights(m, tmp_path / "other.safetensors")
