"""BinaryViT student (Le & Li, CVPR-W 2023) adapted to 32 x 512 range images.

Source: Phuoc-Hoan-Le/BinaryViT ``transformer/modeling_qvit_extra_res_pyramid.py`` and
``configs/binaryvit-small-patch4-224``: four-stage pyramid, binary attention with K/V spatial reduction,
binary MLP with real shortcuts, LayerScale (0.1) on attention and MLP outputs, multi-branch average-pooling
residuals (1x3, 3x1, 1x5, 5x1) through zero-initialised LayerScale, BatchNorm on tokens, BiT 1-bit attention
quantizer, binary patch merging, real stem and real head.

Adaptation to range images (ImageNet 224 -> 56, 28, 14, 7 grids; here 8 x 32, 4 x 16, 2 x 8, 1 x 4):
- stem Conv2d with 4 x 16 patches (32 x 512 -> 8 x 32 tokens) + norm + learned position embedding;
- K/V spatial reduction per stage (rh, rw) = (4, 4), (2, 2), (1, 1), (1, 1): stages 1 and 2 attend over the
  2 x 8 = 16 pooled tokens of the stage-3 grid (the original pools stages 1-2 to 7 x 7 = the stage-4 grid; our
  stage-4 grid, 1 x 4, would keep only 4 tokens);
- pooling residuals: the 1 x k branches (along azimuth W) pad circularly, since azimuth wraps around; the k x 1
  branches (elevation H) zero-pad with count_include_pad as the original; on grids smaller than k the pool
  simply covers the whole axis.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.binary.attention import BinaryMLP, BinaryMultiHeadAttention
from biloc_core.binary.layers import (
    BinaryPatchMerging,
    FramePooling,
    LayerScale,
    RealPatchMerging,
    TokenNorm,
    grid_to_tokens,
    tokens_to_grid,
)
from biloc_core.binary.options import BinaryOptions
from biloc_core.errors import ConfigError
from biloc_core.models.reactnet_vit import check_image, token_grid

#: BinaryViT's binary options (its code): centred weights of the linears (``QuantizeLinear``), RSign binarizers,
#: 1-bit attention; a configuration's flat keys override them (``models.registry.build_backbone``).
BINARYVIT_OPTIONS = BinaryOptions(weight_mode="centred", input_binarizer="rsign", qkv_binarizer="rsign")


def avg_pool_w_circular(grid: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a 1 x k window along W with circular (azimuth-wrapping) padding. (B, C, H, W) -> same shape."""
    pad = (k - 1) // 2
    return F.avg_pool2d(F.pad(grid, (pad, pad, 0, 0), mode="circular"), (1, k), stride=1)


def avg_pool_h_zero(grid: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x 1 window along H with zero padding counted in the mean. (B, C, H, W) -> same shape."""
    pad = (k - 1) // 2
    return F.avg_pool2d(grid, (k, 1), stride=1, padding=(pad, 0), count_include_pad=True)


class BinaryViTBlock(nn.Module):
    """One BinaryViT layer on an H x W token grid (pre-norm, real shortcuts).

    Forward: ``x = x + Attn(norm_1(x))``; ``n = norm_2(x)``; ``y = x + MLP(n) + sum_b LS_b(pool_b(n))`` with the
    multi-branch average pools b in {1x3, 3x1, 1x5, 5x1} (``pool_kernels``) through zero-init LayerScale.
    Shapes: (B, H*W, D) -> (B, H*W, D).
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_dim: int,
        hw: tuple[int, int],
        kv_reduction: tuple[int, int],
        options: BinaryOptions,
        pool_kernels: Sequence[int],
        layerscale_init: float | None,
        dropout: float,
    ):
        super().__init__()
        self.hw = hw
        self.norm1 = TokenNorm(dim, options.norm)
        self.attn = BinaryMultiHeadAttention(
            dim, heads, options, kv_reduction=kv_reduction, layerscale_init=layerscale_init, dropout=dropout
        )
        self.norm2 = TokenNorm(dim, options.norm)
        self.mlp = BinaryMLP(dim, mlp_dim, options, layerscale_init, dropout)
        self.pool_kernels = tuple(int(k) for k in pool_kernels)
        self.pool_scales_w = nn.ModuleList(LayerScale(dim, 0.0) for _ in self.pool_kernels)
        self.pool_scales_h = nn.ModuleList(LayerScale(dim, 0.0) for _ in self.pool_kernels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), self.hw)
        n = self.norm2(x)
        y = x + self.mlp(n)
        if self.pool_kernels:
            grid = tokens_to_grid(n, self.hw)
            for k, ls_w, ls_h in zip(self.pool_kernels, self.pool_scales_w, self.pool_scales_h, strict=True):
                y = y + ls_w(grid_to_tokens(avg_pool_w_circular(grid, k)))
                y = y + ls_h(grid_to_tokens(avg_pool_h_zero(grid, k)))
        return y


def _per_stage(name: str, values: Sequence, n: int) -> list:
    if len(values) != n:
        raise ConfigError(f"{name} needs one entry per stage ({n}), found {len(values)}: {list(values)}")
    return list(values)


class PyramidBackbone(nn.Module):
    """The skeleton the pyramid students (BinaryViT, BHViT) share: a real patch stem Conv2d(C_in, dims[0], patch,
    stride=patch) -> token norm (-> GELU when ``stem_gelu``) + learned position embedding; ``stages`` of blocks with
    ``merges`` between them; a real final ``norm`` and the DiffLoc frame ``pool`` (both set by the subclass).
    Input (B, C_in, H, W) normalised range image, output (B, dims[-1]) feature."""

    stem_gelu = False

    def _init_pyramid(
        self, in_channels: int, image_hw: Sequence[int], patch: Sequence[int], dims: Sequence[int], norm: str
    ) -> tuple[int, int]:
        """Create the stem and the empty stage lists; returns the first token grid (h, w)."""
        self.in_channels = in_channels
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        hw = token_grid(self.image_hw, (int(patch[0]), int(patch[1])))
        self.feature_dim = int(dims[-1])
        self.stem = nn.Conv2d(in_channels, dims[0], kernel_size=tuple(patch), stride=tuple(patch))
        self.stem_norm = TokenNorm(dims[0], norm)
        self.pos_embed = nn.Parameter(torch.zeros(1, hw[0] * hw[1], dims[0]))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.grids: list[tuple[int, int]] = []
        self.stages = nn.ModuleList()
        self.merges = nn.ModuleList()
        return hw

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, H, W) normalised range image -> (B, dims[-1]) feature."""
        check_image(x, self.in_channels, self.image_hw)
        t = self.stem_norm(grid_to_tokens(self.stem(x)))
        if self.stem_gelu:
            t = F.gelu(t)
        t = t + self.pos_embed
        for s, blocks in enumerate(self.stages):
            for block in blocks:
                t = block(t)
            if s < len(self.merges):
                t = self.merges[s](t)
        return self.pool(self.norm(t))


class BinaryViT(PyramidBackbone):
    """BinaryViT backbone: range image (B, C_in, H, W) -> one real feature per frame (B, dims[-1]).

    Layout: real stem Conv2d(C_in, dims[0], patch, stride=patch) + norm + learned position embedding;
    stages s = 0..3 of ``depths[s]`` :class:`BinaryViTBlock` (width dims[s], heads[s], MLP mlp_dims[s],
    K/V reduction kv_reductions[s]); :class:`BinaryPatchMerging` (binary 2 x 2 / s2 conv) after stages 0..2;
    real final norm; real DiffLoc weighted-mean pooling.
    Real-valued: stem conv + norm + position embeddings, all norms, RPReLU, LayerScale, average-pool residuals,
    shortcuts, softmax, the pooling head. Binary: every linear of the blocks (Q, K, V, K/V reduction, output,
    MLP), the patch-merging convs (unless real_merging) and the Q K^T / A V products.

    Args:
        in_channels, image_hw, patch: the input and the stem patch (4 x 16: 8 x 32 tokens);
        dims, depths, heads, mlp_dims: per stage (paper: [64,128,256,512], [3,4,8,4], [1,2,4,8],
        [512,1024,1024,2048]); kv_reductions: per-stage (rh, rw); pool_kernels: multi-branch pool sizes ((3, 5);
        () disables them); options: the binary options (default :data:`BINARYVIT_OPTIONS`; its weight_mode is
        that of the linears); conv_weight_mode: of the patch-merging convs ("ste" as BinaryViT's QuantizeConv2d,
        which does not centre); real_merging: real patch merging (BinaryViT's ``--some-fp``) instead of binary
        (default False, as ``run_binaryvit-small-patch4-224.sh``); layerscale_init: 0.1 (None disables); dropout.
    Attribute ``feature_dim`` = dims[-1].
    """

    def __init__(
        self,
        in_channels: int = 5,
        image_hw: tuple[int, int] = (32, 512),
        patch: tuple[int, int] = (4, 16),
        dims: Sequence[int] = (64, 128, 256, 512),
        depths: Sequence[int] = (3, 4, 8, 4),
        heads: Sequence[int] = (1, 2, 4, 8),
        mlp_dims: Sequence[int] = (512, 1024, 1024, 2048),
        kv_reductions: Sequence[tuple[int, int]] = ((4, 4), (2, 2), (1, 1), (1, 1)),
        pool_kernels: Sequence[int] = (3, 5),
        options: BinaryOptions = BINARYVIT_OPTIONS,
        conv_weight_mode: str = "ste",
        real_merging: bool = False,
        layerscale_init: float | None = 0.1,
        dropout: float = 0.0,
    ):
        super().__init__()
        n = len(dims)
        if n < 1:
            raise ConfigError("BinaryViT needs at least one stage")
        depths = _per_stage("depths", depths, n)
        heads = _per_stage("heads", heads, n)
        mlp_dims = _per_stage("mlp_dims", mlp_dims, n)
        kv_reductions = [(int(r[0]), int(r[1])) for r in _per_stage("kv_reductions", kv_reductions, n)]
        norm = options.norm
        hw = self._init_pyramid(in_channels, image_hw, patch, dims, norm)
        for s in range(n):
            rh, rw = kv_reductions[s]
            if hw[0] % rh or hw[1] % rw:
                raise ConfigError(f"stage {s}: K/V reduction {rh} x {rw} must tile the {hw[0]} x {hw[1]} grid")
            self.grids.append(hw)
            self.stages.append(
                nn.ModuleList(
                    BinaryViTBlock(
                        dims[s],
                        heads[s],
                        mlp_dims[s],
                        hw,
                        (rh, rw),
                        options,
                        pool_kernels,
                        layerscale_init,
                        dropout,
                    )
                    for _ in range(depths[s])
                )
            )
            if s < n - 1:
                if real_merging:
                    merge: nn.Module = RealPatchMerging(dims[s], dims[s + 1], hw, norm)
                else:
                    merge = BinaryPatchMerging(dims[s], dims[s + 1], hw, options.with_(weight_mode=conv_weight_mode))
                self.merges.append(merge)
                hw = (hw[0] // 2, hw[1] // 2)
        self.norm = TokenNorm(self.feature_dim, norm)
        self.pool = FramePooling(self.feature_dim)
