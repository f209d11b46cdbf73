"""ReActNet-ViT student: a DeiT-S-style isotropic ViT built from ReActNet-style binary blocks (the
"DiffLoc + ReActNet" row of BiLoc Table 1).

Source of the block: Phuoc-Hoan-Le/BinaryViT ``transformer/modeling_vit_extra_res.py`` run by
``scripts/run_reactdeit-small-patch16-224.sh`` (``--weight-bits 1 --input-bits 1 --replace-ln-bn
--enable-cls-token --disable-layerscale``): binary Q/K/V/output/MLP linears with real shortcuts and RPReLU,
sign-binarized Q/K/V, 1-bit attention matrix (BiT quantizer, alpha init 0.005), BatchNorm on tokens, CLS token,
no LayerScale, no multi-branch pooling.
"""

from __future__ import annotations

import torch
from torch import nn

from biloc_core.binary.attention import BinaryTransformerEncoderLayer
from biloc_core.binary.layers import FramePooling, TokenNorm, grid_to_tokens
from biloc_core.binary.options import BinaryOptions
from biloc_core.errors import ConfigError

#: ReActNet-DeiT's binary options (BinaryViT's code): centred weights, RSign binarizers, 1-bit attention; a
#: configuration's flat keys override them (``models.registry.build_backbone``).
REACTNET_OPTIONS = BinaryOptions(weight_mode="centred", input_binarizer="rsign", qkv_binarizer="rsign")


def check_image(x: torch.Tensor, in_channels: int, image_hw: tuple[int, int]) -> None:
    """Raise ConfigError unless x is (B, in_channels, H, W) with (H, W) = image_hw."""
    if x.dim() != 4 or x.shape[1] != in_channels or tuple(x.shape[2:]) != tuple(image_hw):
        raise ConfigError(
            f"expected a range image batch (B, {in_channels}, {image_hw[0]}, {image_hw[1]}), found {tuple(x.shape)}"
        )


def token_grid(image_hw: tuple[int, int], patch: tuple[int, int]) -> tuple[int, int]:
    """The token grid (H / ph, W / pw); raises ConfigError unless the patch tiles the image."""
    h, w = image_hw
    ph, pw = patch
    if h % ph or w % pw:
        raise ConfigError(f"patch {ph} x {pw} must tile the image {h} x {w}")
    return h // ph, w // pw


class ReActNetViT(nn.Module):
    """ReActNet-ViT backbone: range image (B, C_in, H, W) -> one real feature per frame (B, dim).

    Layout: real patch embedding Conv2d(C_in, dim, patch, stride=patch) (4 x 16 patches: 32 x 512 -> 8 x 32 = 256
    tokens) + CLS token + learned position embedding; ``depth`` x :class:`BinaryTransformerEncoderLayer`
    (binary attention with the ``attn_quant`` attention matrix, binary MLP of width ``mlp_dim``, no LayerScale);
    real final norm; real DiffLoc weighted-mean pooling over all tokens (CLS included).
    Real-valued layers: patch embedding, CLS/position embeddings, every norm, RPReLU, shortcuts, softmax,
    the pooling head. Binary: the 6 linear layers of every block and the Q K^T / A V products.

    Args:
        in_channels: input channels (5: range, x, y, z, intensity); image_hw: (H, W); patch: (ph, pw);
        dim: token width (DeiT-S 384); depth: layers (12); heads: attention heads (6); mlp_dim: MLP width (1536);
        options: the binary options (default :data:`REACTNET_OPTIONS`); cls_token: prepend a learned CLS token; dropout.
    Attribute ``feature_dim`` = dim.
    """

    def __init__(
        self,
        in_channels: int = 5,
        image_hw: tuple[int, int] = (32, 512),
        patch: tuple[int, int] = (4, 16),
        dim: int = 384,
        depth: int = 12,
        heads: int = 6,
        mlp_dim: int = 1536,
        options: BinaryOptions = REACTNET_OPTIONS,
        cls_token: bool = True,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.in_channels = in_channels
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.grid = token_grid(self.image_hw, (int(patch[0]), int(patch[1])))
        self.feature_dim = dim
        self.patch_embed = nn.Conv2d(in_channels, dim, kernel_size=tuple(patch), stride=tuple(patch))
        n_tokens = self.grid[0] * self.grid[1] + (1 if cls_token else 0)
        if cls_token:
            self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
            nn.init.trunc_normal_(self.cls_token, std=0.02)
        else:
            self.register_parameter("cls_token", None)
        self.pos_embed = nn.Parameter(torch.zeros(1, n_tokens, dim))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.blocks = nn.ModuleList(
            BinaryTransformerEncoderLayer(dim, heads, mlp_dim, options, layerscale_init=None, dropout=dropout)
            for _ in range(depth)
        )
        self.norm = TokenNorm(dim, options.norm)
        self.pool = FramePooling(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, H, W) normalised range image -> (B, dim) feature."""
        check_image(x, self.in_channels, self.image_hw)
        t = grid_to_tokens(self.patch_embed(x))  # (B, N, D)
        if self.cls_token is not None:
            t = torch.cat([self.cls_token.expand(t.shape[0], -1, -1), t], dim=1)
        t = t + self.pos_embed
        for block in self.blocks:
            t = block(t)
        return self.pool(self.norm(t))
