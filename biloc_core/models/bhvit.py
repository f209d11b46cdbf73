"""BHViT student (Gao et al., CVPR 2025) adapted to 32 x 512 range images; the BiLoc student uses this
architecture (BiLoc is a training recipe on top of it).

Source: IMRL/BHViT ``transformer/BHViT.py`` + ``transformer/utils_quant.py``, ``configs/BHViT/config.json`` and
``scripts/run_BHViT.sh`` (``--replace-ln-bn --weight-bits 1 --input-bits 1 --shift3 --shift5 --some-fp``):
- real stem Conv2d(k = stride = patch) -> norm -> GELU + learned 2-D position embedding;
- stages 1-2: MSGDC token mixer (learnable threshold, three binary 3 x 3 grouped convs, groups 4, dilations
  1 / 3 / 5, each followed by RPReLU, summed, normed), residual ``GC(norm(x)) + x``, then the binary MLP;
- stages 3-4: MSMHA (window attention + global tokens ``a1 * MaxPool + (1 - a1) * AvgPool`` appended to every
  window, output blend ``parm * window + (1 - parm) * global``) with the 2-bit attention quantizer (three binary
  planes), binary output projection, then the binary MLP;
- shift branches (3- and 5-tap rolling means and a channel-mix roll) through zero-init LayerScale;
- patch merging between stages (real with ``--some-fp`` as the official run script; ``real_merging=False``
  gives the binary merging: binary 2 x 2 / s2 conv + BN + average-pool residual with repeated channels + RPReLU);
- BatchNorm on tokens; real final norm; real head.

Adaptation to range images (grids 8 x 32, 4 x 16, 2 x 8, 1 x 4 instead of 56, 28, 14, 7):
- windows per attention stage: stage 3 (2 x 8 grid) uses 2 x 4 windows (2 windows of 8 tokens + 2 global
  tokens each), stage 4 (1 x 4 grid) one 1 x 4 window = global attention (+ 1 global token, as the original's
  stage 4, whose single 7 x 7 window also gets one pooled token). A window larger than the grid is clipped to it
  (the stage attends globally). The global-token pools use kernel = stride = window, so they tile exactly.
- every shift rolls along azimuth W only (torch.roll wraps around, which is right for the 360-degree azimuth and
  wrong for elevation); the channel-mix branch keeps its two W-rolled channel quarters and leaves the two
  H-rolled quarters unshifted.
- the MSGDC convs pad azimuth W circularly and elevation H with zeros (the original zero-pads both).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.binary.attention import BinaryMLP, BinaryProjection, BinarySelfAttention
from biloc_core.binary.layers import (
    BinaryConv2d,
    BinaryPatchMerging,
    FramePooling,
    LayerScale,
    RealPatchMerging,
    TokenNorm,
    grid_to_tokens,
    tokens_to_grid,
)
from biloc_core.binary.options import BinaryOptions
from biloc_core.binary.quantizers import REAL, RPReLU, make_input_binarizer
from biloc_core.errors import ConfigError
from biloc_core.models.binaryvit import PyramidBackbone, _per_stage

#: BHViT's binary options (its code): centred weights, RSign binarizers, 2-bit attention; a configuration's flat
#: keys override them (``models.registry.build_backbone``; BiLoc: Eq. 1 binarizers; ``bhvit-fp``: all "real").
BHVIT_OPTIONS = BinaryOptions(weight_mode="centred", input_binarizer="rsign", qkv_binarizer="rsign", attn_quant="2bit")


def shift_mean_w(grid: torch.Tensor, k: int) -> torch.Tensor:
    """Mean of the k azimuth rolls ``roll(x, s, W)``, s = -(k-1)/2 .. (k-1)/2 (BHViT ``Shift`` / ``Shift2``
    along W only). (B, C, H, W) -> same shape."""
    r = (k - 1) // 2
    return sum(torch.roll(grid, s, dims=3) for s in range(-r, r + 1)) / k


def shift_channel_mix_w(grid: torch.Tensor, s: int) -> torch.Tensor:
    """BHViT ``Shift_channel_mix`` restricted to azimuth: channel quarters 3 and 4 rolled by +s / -s along W,
    quarters 1 and 2 (rolled along H in the original) left in place. (B, C, H, W) -> same shape."""
    x1, x2, x3, x4 = grid.chunk(4, dim=1)
    return torch.cat([x1, x2, torch.roll(x3, s, dims=3), torch.roll(x4, -s, dims=3)], dim=1)


class ShiftBranches(nn.Module):
    """Sum of BHViT's shift residual branches on an H x W grid, each through a zero-init LayerScale.

    For every k in ``kernels``: ``LS(shift_mean_w(n, k)) + LS(shift_channel_mix_w(n, (k - 1) / 2))``.
    Shapes: tokens (B, H*W, C) -> (B, H*W, C). Real-valued (no MACs).
    """

    def __init__(self, dim: int, hw: tuple[int, int], kernels: Sequence[int] = (3, 5)):
        super().__init__()
        self.hw = hw
        self.kernels = tuple(int(k) for k in kernels)
        self.scale_mean = nn.ModuleList(LayerScale(dim, 0.0) for _ in self.kernels)
        self.scale_mix = nn.ModuleList(LayerScale(dim, 0.0) for _ in self.kernels)

    def forward(self, n: torch.Tensor) -> torch.Tensor:
        grid = tokens_to_grid(n, self.hw)
        out = torch.zeros_like(n)
        for k, ls_mean, ls_mix in zip(self.kernels, self.scale_mean, self.scale_mix, strict=True):
            out = out + ls_mean(grid_to_tokens(shift_mean_w(grid, k)))
            out = out + ls_mix(grid_to_tokens(shift_channel_mix_w(grid, (k - 1) // 2)))
        return out


class MSGDC(nn.Module):
    """Multi-scale grouped dilated binary convolution token mixer (BHViT ``token_mixer``).

    Forward on a grid x (B, C, H, W): ``b = binarize(x)`` (one shared learnable threshold, the options'
    ``input_binarizer``);
    ``y_d = RPReLU_d(BinaryConv2d_{3x3, groups 4, dilation d}(pad_d(b)))`` for d in ``dilations``;
    ``out = norm(sum_d y_d)`` -> (B, C, H, W). pad_d pads W circularly and H with zeros by d.
    The convs take the already-binary ``b`` (their ``input_binarizer`` is "none") and have a real bias. With
    ``input_binarizer="real"`` (full-precision twin) ``b = x`` and the convs are real.
    """

    def __init__(
        self,
        dim: int,
        dilations: Sequence[int] = (1, 3, 5),
        groups: int = 4,
        options: BinaryOptions = BHVIT_OPTIONS,
    ):
        super().__init__()
        if dim % groups:
            raise ConfigError(f"MSGDC needs dim divisible by groups {groups}, found {dim}")
        input_binarizer = options.input_binarizer
        if input_binarizer == "none":
            raise ConfigError("MSGDC binarizes its real input: input_binarizer must be 'eq1', 'rsign' or 'real'")
        self.dilations = tuple(int(d) for d in dilations)
        self.binarize = make_input_binarizer(input_binarizer, dim, channel_dim=1)
        conv_options = options.with_(input_binarizer=REAL if input_binarizer == REAL else "none")
        self.convs = nn.ModuleList(
            BinaryConv2d(dim, dim, 3, dilation=d, groups=groups, bias=True, options=conv_options)
            for d in self.dilations
        )
        self.acts = nn.ModuleList(RPReLU(dim, channel_dim=1) for _ in self.dilations)
        self.norm = TokenNorm(dim, options.norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = self.binarize(x)
        total = torch.zeros_like(x)
        for d, conv, act in zip(self.dilations, self.convs, self.acts, strict=True):
            padded = F.pad(F.pad(b, (d, d, 0, 0), mode="circular"), (0, 0, d, d))
            total = total + act(conv(padded))
        return tokens_to_grid(self.norm(grid_to_tokens(total)), (x.shape[2], x.shape[3]))


class MSGDCBlock(nn.Module):
    """BHViT stage-1/2 layer (``GCLayer``): ``x = x + MSGDC(norm_1(x))``; ``n = norm_2(x)``;
    ``y = x + MLP(n) + shifts(n)``. Shapes: tokens (B, H*W, D) -> (B, H*W, D)."""

    def __init__(
        self,
        dim: int,
        mlp_dim: int,
        hw: tuple[int, int],
        options: BinaryOptions,
        shift_kernels: Sequence[int],
        layerscale_init: float | None,
        dropout: float,
    ):
        super().__init__()
        self.hw = hw
        self.norm1 = TokenNorm(dim, options.norm)
        self.mixer = MSGDC(dim, options=options)
        self.norm2 = TokenNorm(dim, options.norm)
        self.mlp = BinaryMLP(dim, mlp_dim, options, layerscale_init, dropout)
        self.shifts = ShiftBranches(dim, hw, shift_kernels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + grid_to_tokens(self.mixer(tokens_to_grid(self.norm1(x), self.hw)))
        n = self.norm2(x)
        return x + self.mlp(n) + self.shifts(n)


class MSMHA(nn.Module):
    """Multi-scale multi-head attention (BHViT ``Token_for_Attention`` + ``BHViTSelfAttention``).

    Forward on tokens x (B, H*W, C) of an H x W grid with windows (wh, ww) tiling it, nW = (H/wh)(W/ww):
        windows ``w`` (B*nW, wh*ww, C); global tokens ``g = a1 * MaxPool_{wh x ww}(x) + (1 - a1) * AvgPool(x)``
        (B, nW, C), a1 learnable per channel (init 0.5), appended to every window;
        ``t = LayerNorm(cat(w, g))`` (B*nW, wh*ww + nW, C); ``o = BinarySelfAttention(t)`` (2-bit attention);
        window part folded back to the grid; global part averaged over the windows and upsampled (nearest)
        to the grid; ``out = parm * window + (1 - parm) * global`` (parm per channel, init 0.5).
    Output tokens (B, H*W, C) (the binary output projection follows in :class:`MSMHABlock`).
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        hw: tuple[int, int],
        window: tuple[int, int],
        options: BinaryOptions,
        dropout: float,
    ):
        super().__init__()
        h, w = hw
        wh, ww = min(int(window[0]), h), min(int(window[1]), w)
        if h % wh or w % ww:
            raise ConfigError(f"window {wh} x {ww} must tile the {h} x {w} token grid")
        self.hw = (h, w)
        self.window = (wh, ww)
        self.n_windows = (h // wh) * (w // ww)
        self.a1 = nn.Parameter(torch.full((dim,), 0.5))
        self.token_norm = nn.LayerNorm(dim)
        self.attention = BinarySelfAttention(dim, heads, options, attn_dropout=dropout)
        self.parm = nn.Parameter(torch.full((dim,), 0.5))

    def _split(self, grid: torch.Tensor) -> torch.Tensor:
        b, c, h, w = grid.shape
        wh, ww = self.window
        x = grid.reshape(b, c, h // wh, wh, w // ww, ww).permute(0, 2, 4, 3, 5, 1)
        return x.reshape(b * self.n_windows, wh * ww, c)

    def _merge(self, windows: torch.Tensor, b: int) -> torch.Tensor:
        h, w = self.hw
        wh, ww = self.window
        c = windows.shape[-1]
        x = windows.reshape(b, h // wh, w // ww, wh, ww, c).permute(0, 5, 1, 3, 2, 4)
        return x.reshape(b, c, h, w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        grid = tokens_to_grid(x, self.hw)
        windows = self._split(grid)
        a1 = self.a1.view(1, 1, c)
        g_max = grid_to_tokens(F.max_pool2d(grid, self.window))
        g_avg = grid_to_tokens(F.avg_pool2d(grid, self.window))
        glob = a1 * g_max + (1 - a1) * g_avg  # (B, nW, C)
        glob = glob.repeat_interleave(self.n_windows, dim=0)  # (B*nW, nW, C)
        n_w = windows.shape[1]
        out = self.attention(self.token_norm(torch.cat([windows, glob], dim=1)))
        local = self._merge(out[:, :n_w], b)
        g_hw = (self.hw[0] // self.window[0], self.hw[1] // self.window[1])
        g = out[:, n_w:].reshape(b, self.n_windows, self.n_windows, c).mean(dim=1)  # (B, nW, C)
        g = F.interpolate(tokens_to_grid(g, g_hw), size=self.hw, mode="nearest")
        parm = self.parm.view(1, c, 1, 1)
        return grid_to_tokens(parm * local + (1 - parm) * g)


class MSMHABlock(nn.Module):
    """BHViT stage-3/4 layer: ``x = x + Proj(MSMHA(norm_1(x)))``; ``n = norm_2(x)``; ``y = x + MLP(n) + shifts(n)``.
    Proj = binary output projection with LayerScale. Shapes: tokens (B, H*W, D) -> (B, H*W, D)."""

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_dim: int,
        hw: tuple[int, int],
        window: tuple[int, int],
        options: BinaryOptions,
        shift_kernels: Sequence[int],
        layerscale_init: float | None,
        dropout: float,
    ):
        super().__init__()
        self.norm1 = TokenNorm(dim, options.norm)
        self.mixer = MSMHA(dim, heads, hw, window, options, dropout)
        self.proj = BinaryProjection(dim, options, layerscale_init, dropout)
        self.norm2 = TokenNorm(dim, options.norm)
        self.mlp = BinaryMLP(dim, mlp_dim, options, layerscale_init, dropout)
        self.shifts = ShiftBranches(dim, hw, shift_kernels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.proj(self.mixer(self.norm1(x)))
        n = self.norm2(x)
        return x + self.mlp(n) + self.shifts(n)


class BHViT(PyramidBackbone):
    """BHViT backbone: range image (B, C_in, H, W) -> one real feature per frame (B, dims[-1]).

    Layout: real stem Conv2d(C_in, dims[0], patch, stride=patch) -> norm -> GELU + learned position embedding;
    stages 0 .. conv_stages-1 of :class:`MSGDCBlock`, the others of :class:`MSMHABlock`; patch merging after every
    stage but the last (real, or binary with ``real_merging=False``); real final norm; real DiffLoc weighted-mean
    pooling.
    Real-valued: stem conv + norm + GELU + position embeddings, all norms (incl. MSMHA's LayerNorm), RPReLU,
    LayerScale, the global-token pools and blends, shift branches, shortcuts, softmax, the (default real) patch
    merging convs, the pooling head. Binary: MSGDC convs, every linear of attention / projection / MLP, the
    Q K^T and A V products (A V as three binary planes).

    Args:
        in_channels, image_hw, patch: input and stem patch (4 x 16: 8 x 32 tokens);
        dims, depths, heads, mlp_dims: per stage (paper: [64,128,256,512], [3,4,8,4], [1,1,4,8],
        [512,1024,1024,2048]; tiny depths [2,2,6,2]); windows: per-stage (wh, ww), used by attention stages;
        conv_stages: number of leading MSGDC stages (2); shift_kernels: rolling-mean sizes ((3, 5); () disables);
        options: the binary options (default :data:`BHVIT_OPTIONS`; ``weight_mode``, ``input_binarizer``,
        ``qkv_binarizer`` "real" and ``attn_quant`` "none" give the full-precision twin, preset ``bhvit-fp``: the
        same network with every binary site real);
        real_merging: real patch merging (``--some-fp``, default) or binary; layerscale_init: 0.1; dropout.
    Attribute ``feature_dim`` = dims[-1].
    """

    stem_gelu = True

    def __init__(
        self,
        in_channels: int = 5,
        image_hw: tuple[int, int] = (32, 512),
        patch: tuple[int, int] = (4, 16),
        dims: Sequence[int] = (64, 128, 256, 512),
        depths: Sequence[int] = (3, 4, 8, 4),
        heads: Sequence[int] = (1, 1, 4, 8),
        mlp_dims: Sequence[int] = (512, 1024, 1024, 2048),
        windows: Sequence[tuple[int, int]] = ((4, 8), (2, 8), (2, 4), (1, 4)),
        conv_stages: int = 2,
        shift_kernels: Sequence[int] = (3, 5),
        options: BinaryOptions = BHVIT_OPTIONS,
        real_merging: bool = True,
        layerscale_init: float | None = 0.1,
        dropout: float = 0.0,
    ):
        super().__init__()
        n = len(dims)
        if n < 1:
            raise ConfigError("BHViT needs at least one stage")
        depths = _per_stage("depths", depths, n)
        heads = _per_stage("heads", heads, n)
        mlp_dims = _per_stage("mlp_dims", mlp_dims, n)
        windows = [(int(w[0]), int(w[1])) for w in _per_stage("windows", windows, n)]
        norm = options.norm
        hw = self._init_pyramid(in_channels, image_hw, patch, dims, norm)
        for s in range(n):
            self.grids.append(hw)
            if s < conv_stages:
                blocks = [
                    MSGDCBlock(
                        dims[s],
                        mlp_dims[s],
                        hw,
                        options,
                        shift_kernels,
                        layerscale_init,
                        dropout,
                    )
                    for _ in range(depths[s])
                ]
            else:
                blocks = [
                    MSMHABlock(
                        dims[s],
                        heads[s],
                        mlp_dims[s],
                        hw,
                        windows[s],
                        options,
                        shift_kernels,
                        layerscale_init,
                        dropout,
                    )
                    for _ in range(depths[s])
                ]
            self.stages.append(nn.ModuleList(blocks))
            if s < n - 1:
                if real_merging:
                    merge: nn.Module = RealPatchMerging(dims[s], dims[s + 1], hw, norm)
                else:
                    merge = BinaryPatchMerging(dims[s], dims[s + 1], hw, options)
                self.merges.append(merge)
                hw = (hw[0] // 2, hw[1] // 2)
        self.norm = TokenNorm(self.feature_dim, norm)
        self.pool = FramePooling(self.feature_dim)
