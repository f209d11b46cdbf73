"""Binary layers: BinaryLinear, BinaryConv2d, activation x activation products (BinaryMatmul), binary patch
merging, and the real-valued helpers the binary blocks keep (token norms, LayerScale, frame pooling).

A module with the attribute ``binary = True`` is a binary multiply-accumulate site: cost counters count its MACs as
BOPs; real ``nn.Linear`` / ``nn.Conv2d`` and :class:`Matmul` (``binary = False``) are FLOPs. A BinaryLinear /
BinaryConv2d built with ``weight_mode="real"`` or ``input_binarizer="real"`` (a full-precision twin) sets
``binary = False`` on the instance: it is a real layer. The binary layers and blocks take their quantization choices
as one :class:`~biloc_core.binary.options.BinaryOptions` (``options``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.binary.options import DEFAULT_OPTIONS, NORM_KINDS, BinaryOptions
from biloc_core.binary.quantizers import REAL, RPReLU, binarize_weight, make_input_binarizer
from biloc_core.errors import ConfigError


class BinaryLinear(nn.Linear):
    """Linear layer with 1-bit weights and 1-bit inputs: ``y = binarize(x) @ binarize_weight(W).T + b``.

    Forward: the input goes through the ``input_binarizer`` (per input channel, last dim):
    "eq1" = BiLoc Eq. 1 (learnable alpha > 0 and beta), "rsign" = ReActNet RSign (learnable beta),
    "none" = the input is ALREADY in {-1, +1} (the caller binarized it, e.g. a shared binarizer) and is used as is.
    The weight is binarized per output channel by :func:`binarize_weight` with ``weight_mode``
    ("eq2" = BiLoc Eq. 2, "ste" = unscaled STE of the ReActNet/BinaryViT/BHViT code, "centred" = BinaryViT/BHViT).
    The product of {-1, +1} inputs and ±rho weights is a binary MAC (XNOR-popcount) scaled per output channel.
    ``weight_mode="real"`` and ``input_binarizer="real"`` leave weight / input in full precision (``binary`` is
    then False: a real layer). Pseudo-gradients: those of the two binarizers.
    Sources: BiLoc Eqs. 1-2; BinaryViT/BHViT ``QuantizeLinear``.

    Args:
        in_features, out_features: sizes; bias: add a real bias (default False, as the anchors).
        options: its ``weight_mode`` and ``input_binarizer`` are this layer's.
    Shapes: (..., in_features) -> (..., out_features).
    """

    binary = True

    def __init__(
        self,
        in_features: int,
        out_features: int,
        bias: bool = False,
        options: BinaryOptions = DEFAULT_OPTIONS,
    ):
        super().__init__(in_features, out_features, bias=bias)
        self.weight_mode = options.weight_mode
        self.input_binarizer = options.input_binarizer
        self.binary = self.weight_mode != REAL and self.input_binarizer != REAL
        self.binarize_input = make_input_binarizer(self.input_binarizer, in_features, channel_dim=-1)

    def binary_weight(self) -> torch.Tensor:
        """The binarized weight (out_features, in_features), values ±rho per row."""
        return binarize_weight(self.weight, self.weight_mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(self.binarize_input(x), self.binary_weight(), self.bias)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, weight_mode={self.weight_mode}, input_binarizer={self.input_binarizer}"


class BinaryConv2d(nn.Conv2d):
    """2-D convolution with 1-bit weights and 1-bit inputs (grouped and dilated as ``nn.Conv2d``).

    Forward: ``conv2d(binarize(x), binarize_weight(W)) + b``; the input binarizer works per input channel (dim 1):
    "eq1" (BiLoc Eq. 1), "rsign" (ReActNet) or "none" (input ALREADY in {-1, +1}). Zero padding adds zeros to
    the binary input, as the anchors' code does. Weight binarizer per output channel (``weight_mode``).
    "real" weight mode / input binarizer: full precision, as in :class:`BinaryLinear`.
    Pseudo-gradients: those of the two binarizers. Sources: BiLoc Eqs. 1-2; BHViT/BinaryViT ``QuantizeConv2d``.

    Args: as ``nn.Conv2d`` (padding an int, a pair or "same"), plus ``options`` (its weight_mode and
    input_binarizer).
    Shapes: (B, in_channels, H, W) -> (B, out_channels, H', W').
    """

    binary = True

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int],
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] | str = 0,
        dilation: int | tuple[int, int] = 1,
        groups: int = 1,
        bias: bool = False,
        options: BinaryOptions = DEFAULT_OPTIONS,
    ):
        super().__init__(
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=padding,
            dilation=dilation,
            groups=groups,
            bias=bias,
        )
        self.weight_mode = options.weight_mode
        self.input_binarizer = options.input_binarizer
        self.binary = self.weight_mode != REAL and self.input_binarizer != REAL
        self.binarize_input = make_input_binarizer(self.input_binarizer, in_channels, channel_dim=1)

    def binary_weight(self) -> torch.Tensor:
        """The binarized weight (out, in / groups, kh, kw), values ±rho per output channel."""
        return binarize_weight(self.weight, self.weight_mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._conv_forward(self.binarize_input(x), self.binary_weight(), self.bias)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, weight_mode={self.weight_mode}, input_binarizer={self.input_binarizer}"


class Matmul(nn.Module):
    """``a @ b`` of two activations as a module (``binary = False``: counted as real FLOPs).

    Shapes: a (..., N, K), b (..., K, M) -> (..., N, M). MACs = prod(batch dims) * N * K * M (:meth:`macs`).
    """

    binary = False
    planes = 1

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.matmul(a, b)

    @staticmethod
    def macs(a_shape: tuple[int, ...] | torch.Size, b_shape: tuple[int, ...] | torch.Size) -> int:
        """Multiply-accumulates of one ``a @ b`` with broadcast batch dims."""
        batch = torch.broadcast_shapes(tuple(a_shape[:-2]), tuple(b_shape[:-2]))
        return int(math.prod(batch)) * int(a_shape[-2]) * int(a_shape[-1]) * int(b_shape[-1])


class BinaryMatmul(Matmul):
    """Activation x activation product of binary operands (``binary = True``): Q K^T, A V in binary attention.

    Forward: plain ``a @ b`` of values that are already quantized ({-1, +1} signs, or attention levels times a
    scale); this module makes every binary MAC visible to hook-based cost counters.
    ``planes``: how many binary products the operation stands for: 1 for {-1,+1} x {-1,+1} (XNOR-popcount) and for
    BinaryViT's 1-bit attention x signs (AND-popcount), 3 for BHViT's 2-bit attention (three {0, 1} planes).
    BOPs = planes * :meth:`Matmul.macs`.
    """

    binary = True

    def __init__(self, planes: int = 1):
        super().__init__()
        if planes < 1:
            raise ConfigError(f"BinaryMatmul needs planes >= 1, found {planes}")
        self.planes = planes

    def extra_repr(self) -> str:
        return f"planes={self.planes}"


class TokenNorm(nn.Module):
    """Norm over the channel (last) dim of tokens (..., C): BatchNorm1d ("bn") or LayerNorm ("ln"). Real-valued.

    BatchNorm treats every token of every sample as one observation of C channels (BinaryViT / BHViT replace
    LayerNorm by BatchNorm this way).
    """

    def __init__(self, dim: int, kind: str = "bn", eps: float = 1e-5):
        super().__init__()
        if kind not in NORM_KINDS:
            raise ConfigError(f"norm kind must be one of {NORM_KINDS}, found {kind!r}")
        self.kind = kind
        self.norm: nn.Module = nn.BatchNorm1d(dim, eps=eps) if kind == "bn" else nn.LayerNorm(dim, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "ln":
            return self.norm(x)
        shape = x.shape
        return self.norm(x.reshape(-1, shape[-1])).reshape(shape)


class LayerScale(nn.Module):
    """``x * s + m`` per channel (last dim), s initialised to ``init`` (0.1, or 0 for the zero-init residual
    branches), m to 0. Source: BinaryViT / BHViT ``LayerScale``. Real-valued."""

    def __init__(self, dim: int, init: float = 0.1):
        super().__init__()
        self.scale = nn.Parameter(torch.full((dim,), float(init)))
        self.shift = nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.shift


class FramePooling(nn.Module):
    """DiffLoc's per-token weighted mean, one feature per frame: ``z = mean_n(x_n * (1 + sigmoid(w(x_n))))``,
    ``w = Linear(D -> 1)`` (real-valued). Shapes: (B, N, D) -> (B, D)."""

    def __init__(self, dim: int):
        super().__init__()
        self.weight_head = nn.Linear(dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x * (1 + torch.sigmoid(self.weight_head(x)))).mean(dim=1)


def tokens_to_grid(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """(B, H*W, C) row-major tokens -> (B, C, H, W)."""
    b, n, c = x.shape
    h, w = hw
    if n != h * w:
        raise ConfigError(f"expected {h} x {w} = {h * w} tokens, found {n}")
    return x.transpose(1, 2).reshape(b, c, h, w)


def grid_to_tokens(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, H*W, C) row-major tokens."""
    return x.flatten(2).transpose(1, 2)


class BinaryPatchMerging(nn.Module):
    """Binary patch merging between pyramid stages (BinaryViT / BHViT ``BinaryPatchEmbed``).

    Forward on tokens x (B, H*W, C_in) of an H x W grid:
        ``x = norm0(x)``; ``y = norm(BinaryConv2d_{2x2, stride 2}(x))`` (input binarized by ``input_binarizer``,
        no bias); ``r = repeat_channels(AvgPool_{2x2}(x), C_out / C_in)``;
        ``out = RPReLU(y + r) + pos`` (learned position embedding of the H/2 x W/2 grid, trunc-normal std 0.02).
    Output: (B, H/2 * W/2, C_out). Real parts: the norms, the average-pool residual, RPReLU, the position
    embedding. Pseudo-gradients: those of the binary conv.

    Args:
        in_dim, out_dim: channels (out_dim a multiple of in_dim); in_hw: the input grid (H, W), both even;
        options: of the conv (weight_mode, input_binarizer) and the norms (norm); pos_embed: add the embedding.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        in_hw: tuple[int, int],
        options: BinaryOptions = DEFAULT_OPTIONS,
        pos_embed: bool = True,
    ):
        super().__init__()
        if out_dim % in_dim != 0:
            raise ConfigError(f"patch merging needs out_dim a multiple of in_dim, found {in_dim} -> {out_dim}")
        h, w = in_hw
        if h % 2 or w % 2:
            raise ConfigError(f"patch merging needs an even grid, found {h} x {w}")
        self.in_hw = (h, w)
        self.out_hw = (h // 2, w // 2)
        self.repeat = out_dim // in_dim
        self.norm0 = TokenNorm(in_dim, options.norm)
        self.conv = BinaryConv2d(in_dim, out_dim, 2, stride=2, bias=False, options=options)
        self.norm = TokenNorm(out_dim, options.norm)
        self.act = RPReLU(out_dim)
        if pos_embed:
            self.pos = nn.Parameter(torch.zeros(1, self.out_hw[0] * self.out_hw[1], out_dim))
            nn.init.trunc_normal_(self.pos, std=0.02)
        else:
            self.register_parameter("pos", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H*W, C_in) -> (B, H/2*W/2, C_out)."""
        x = self.norm0(x)
        grid = tokens_to_grid(x, self.in_hw)
        residual = grid_to_tokens(F.avg_pool2d(grid, 2)).repeat(1, 1, self.repeat)
        y = self.norm(grid_to_tokens(self.conv(grid)))
        out = self.act(y + residual)
        if self.pos is not None:
            out = out + self.pos
        return out


class RealPatchMerging(nn.Module):
    """Real-valued patch merging (BinaryViT / BHViT ``PatchEmbed``, their ``--some-fp`` option).

    Forward on tokens x (B, H*W, C_in): ``norm(Conv2d_{2x2, stride 2, no bias}(norm0(x))) + pos`` ->
    (B, H/2*W/2, C_out). Every part is real-valued (the conv counts as FLOPs).

    Args: in_dim, out_dim, in_hw (even H, W), norm ("bn" | "ln"), pos_embed.
    """

    def __init__(self, in_dim: int, out_dim: int, in_hw: tuple[int, int], norm: str = "bn", pos_embed: bool = True):
        super().__init__()
        h, w = in_hw
        if h % 2 or w % 2:
            raise ConfigError(f"patch merging needs an even grid, found {h} x {w}")
        self.in_hw = (h, w)
        self.out_hw = (h // 2, w // 2)
        self.norm0 = TokenNorm(in_dim, norm)
        self.conv = nn.Conv2d(in_dim, out_dim, 2, stride=2, bias=False)
        self.norm = TokenNorm(out_dim, norm)
        if pos_embed:
            self.pos = nn.Parameter(torch.zeros(1, self.out_hw[0] * self.out_hw[1], out_dim))
            nn.init.trunc_normal_(self.pos, std=0.02)
        else:
            self.register_parameter("pos", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H*W, C_in) -> (B, H/2*W/2, C_out)."""
        y = self.norm(grid_to_tokens(self.conv(tokens_to_grid(self.norm0(x), self.in_hw))))
        return y + self.pos if self.pos is not None else y
