"""Binary multi-head attention, the binary MLP and a fully binary transformer encoder layer.

The block structure is BinaryViT's / BHViT's (both inherit it from ReActNet-style binary DeiT):
every linear layer is a :class:`~biloc_core.binary.layers.BinaryLinear` with a real shortcut around it,
``RPReLU(norm(BinaryLinear(x)) + x)``; Q, K and V are sign-binarized; Q K^T and A V are binary products
(:class:`~biloc_core.binary.layers.BinaryMatmul`); the softmax, the norms, RPReLU, LayerScale and every shortcut
stay real-valued.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.binary.layers import (
    BinaryLinear,
    BinaryMatmul,
    LayerScale,
    Matmul,
    TokenNorm,
    grid_to_tokens,
    tokens_to_grid,
)
from biloc_core.binary.options import DEFAULT_OPTIONS, BinaryOptions
from biloc_core.binary.quantizers import (
    REAL,
    RPReLU,
    make_attention_quantizer,
    make_input_binarizer,
)
from biloc_core.errors import ConfigError


class BinarySelfAttention(nn.Module):
    """Binary self-attention core (BinaryViT / BHViT ``SelfAttention``), up to and including the context shortcut.

    Forward on tokens x (B, N, D):
        ``q = RPReLU_q(norm_q(BinLinear_q(x)) + x)``; with a K/V spatial reduction (rh, rw) > (1, 1) (BinaryViT):
        ``s = AvgPool_{rh x rw}(x)``, ``s = RPReLU_r(norm_r(BinLinear_r(s)) + s)``, else ``s = x``;
        ``k = RPReLU_k(norm_k(BinLinear_k(s)) + s)``, ``v`` likewise;
        ``Q, K, V = sign-binarize(q), sign-binarize(k), sign-binarize(v)`` (per-channel learnable threshold,
        :func:`~biloc_core.binary.quantizers.make_input_binarizer` ``qkv_binarizer``);
        ``P = softmax(Q K^T / sqrt(d_head))`` (real), quantized by ``attn_quant`` ("none" keeps P real,
        "1bit" = BinaryViT, "2bit" = BHViT);
        ``out = RPReLU_c(norm_c(P V) + q + up(k) + up(v))`` (up = nearest upsampling back to the grid when reduced).
    Binary products: Q K^T unless ``qkv_binarizer`` is "real"; P V when P is quantized and V binary (otherwise
    P V is counted as a real product).
    Pseudo-gradients: those of the binarizers and of the attention quantizer.
    Sources: Phuoc-Hoan-Le/BinaryViT ``modeling_qvit_extra_res_pyramid.py`` ``ViTSelfAttention``;
    IMRL/BHViT ``BHViT.py`` ``BHViTSelfAttention``.

    Args:
        dim: token width D; num_heads: heads (D divisible by it);
        options: ``attn_quant`` ("none" | "1bit" | "2bit"), ``weight_mode`` and ``input_binarizer`` of every
        BinaryLinear, ``qkv_binarizer`` ("eq1" | "rsign" for Q, K, V; "real": kept real), ``norm`` ("bn" | "ln");
        kv_reduction: (rh, rw) K/V average-pool reduction (needs ``hw`` at forward); attn_dropout: on P.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        options: BinaryOptions = DEFAULT_OPTIONS,
        kv_reduction: tuple[int, int] = (1, 1),
        attn_dropout: float = 0.0,
    ):
        super().__init__()
        if dim % num_heads != 0:
            raise ConfigError(f"attention width {dim} must be divisible by the number of heads {num_heads}")
        norm, qkv_binarizer = options.norm, options.qkv_binarizer
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.attn_quant = options.attn_quant
        self.kv_reduction = (int(kv_reduction[0]), int(kv_reduction[1]))

        def lin() -> BinaryLinear:
            return BinaryLinear(dim, dim, options=options)

        self.query, self.key, self.value = lin(), lin(), lin()
        self.norm_q, self.norm_k, self.norm_v = TokenNorm(dim, norm), TokenNorm(dim, norm), TokenNorm(dim, norm)
        self.act_q, self.act_k, self.act_v = RPReLU(dim), RPReLU(dim), RPReLU(dim)
        if self.kv_reduction != (1, 1):
            self.reduction = lin()
            self.norm_r = TokenNorm(dim, norm)
            self.act_r = RPReLU(dim)
        self.bin_q = make_input_binarizer(qkv_binarizer, dim, -1)
        self.bin_k = make_input_binarizer(qkv_binarizer, dim, -1)
        self.bin_v = make_input_binarizer(qkv_binarizer, dim, -1)
        binary_qkv = qkv_binarizer != REAL
        self.qk_matmul = BinaryMatmul(planes=1) if binary_qkv else Matmul()
        self.attn_quantizer = make_attention_quantizer(options.attn_quant, num_heads)
        if self.attn_quantizer is None or not binary_qkv:
            self.av_matmul: Matmul = Matmul()
        else:
            self.av_matmul = BinaryMatmul(planes=self.attn_quantizer.planes_count)
        self.dropout = nn.Dropout(attn_dropout)
        self.norm_c = TokenNorm(dim, norm)
        self.act_c = RPReLU(dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, self.head_dim).transpose(1, 2)  # (B, h, N, dh)

    def forward(self, x: torch.Tensor, hw: tuple[int, int] | None = None) -> torch.Tensor:
        """x (B, N, D) (N = H*W when ``hw`` is given) -> (B, N, D)."""
        b, n, d = x.shape
        q = self.act_q(self.norm_q(self.query(x)) + x)
        s = x
        if self.kv_reduction != (1, 1):
            if hw is None:
                raise ConfigError("a K/V spatial reduction needs the token grid hw=(H, W) at forward")
            s = grid_to_tokens(F.avg_pool2d(tokens_to_grid(x, hw), self.kv_reduction))
            s = self.act_r(self.norm_r(self.reduction(s)) + s)
        k = self.act_k(self.norm_k(self.key(s)) + s)
        v = self.act_v(self.norm_v(self.value(s)) + s)
        qh, kh, vh = self._heads(self.bin_q(q)), self._heads(self.bin_k(k)), self._heads(self.bin_v(v))
        scores = self.qk_matmul(qh, kh.transpose(-1, -2)) / math.sqrt(self.head_dim)  # (B, h, N, M)
        probs = torch.softmax(scores, dim=-1)
        if self.attn_quantizer is not None:
            probs = self.attn_quantizer(probs)
        probs = self.dropout(probs)
        context = self.av_matmul(probs, vh).transpose(1, 2).reshape(b, n, d)
        if self.kv_reduction != (1, 1):
            assert hw is not None
            red_hw = (hw[0] // self.kv_reduction[0], hw[1] // self.kv_reduction[1])
            k = grid_to_tokens(F.interpolate(tokens_to_grid(k, red_hw), size=hw, mode="nearest"))
            v = grid_to_tokens(F.interpolate(tokens_to_grid(v, red_hw), size=hw, mode="nearest"))
        return self.act_c(self.norm_c(context) + q + k + v)


class BinaryProjection(nn.Module):
    """Binary output projection with a real shortcut: ``LayerScale(RPReLU(norm(BinLinear(x)) + x))``.

    LayerScale (init ``layerscale_init``, BinaryViT / BHViT: 0.1) is skipped when ``layerscale_init`` is None
    (ReActNet-DeiT: ``--disable-layerscale``). Source: BinaryViT / BHViT ``ViTSelfOutput``. Shapes (B, N, D).
    """

    def __init__(
        self,
        dim: int,
        options: BinaryOptions = DEFAULT_OPTIONS,
        layerscale_init: float | None = 0.1,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.dense = BinaryLinear(dim, dim, options=options)
        self.norm = TokenNorm(dim, options.norm)
        self.act = RPReLU(dim)
        self.dropout = nn.Dropout(dropout)
        self.layerscale: nn.Module = LayerScale(dim, layerscale_init) if layerscale_init is not None else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layerscale(self.dropout(self.act(self.norm(self.dense(x)) + x)))


class BinaryMultiHeadAttention(nn.Module):
    """Binary multi-head attention = :class:`BinarySelfAttention` followed by :class:`BinaryProjection`.

    Shapes: x (B, N, D) -> (B, N, D). Arguments as the two parts (``kv_reduction`` needs ``hw`` at forward).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        options: BinaryOptions = DEFAULT_OPTIONS,
        kv_reduction: tuple[int, int] = (1, 1),
        layerscale_init: float | None = 0.1,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.attention = BinarySelfAttention(dim, num_heads, options, kv_reduction=kv_reduction, attn_dropout=dropout)
        self.output = BinaryProjection(dim, options, layerscale_init, dropout)

    def forward(self, x: torch.Tensor, hw: tuple[int, int] | None = None) -> torch.Tensor:
        return self.output(self.attention(x, hw))


class BinaryMLP(nn.Module):
    """Binary MLP with real shortcuts (BinaryViT / BHViT ``ViTIntermediate`` + ``ViTOutput``).

    Forward on x (B, N, D), r = hidden / D:
        ``h = RPReLU_1(norm_1(BinLinear_1(x)) + repeat_r(x))`` (x's channels concatenated r times);
        ``y = RPReLU_2(norm_2(BinLinear_2(h)) + AvgPool1d_r(h))`` (means of consecutive groups of r channels);
        ``out = LayerScale(y)`` (skipped when ``layerscale_init`` is None).
    There is no GELU: RPReLU is the non-linearity. Shapes (B, N, D) -> (B, N, D).

    Args: dim D; hidden: a multiple of D; options (weight_mode, input_binarizer, norm); layerscale_init; dropout.
    """

    def __init__(
        self,
        dim: int,
        hidden: int,
        options: BinaryOptions = DEFAULT_OPTIONS,
        layerscale_init: float | None = 0.1,
        dropout: float = 0.0,
    ):
        super().__init__()
        if hidden % dim != 0 or hidden < dim:
            raise ConfigError(f"binary MLP needs hidden a multiple of dim, found dim {dim}, hidden {hidden}")
        self.dim = dim
        self.ratio = hidden // dim
        self.fc1 = BinaryLinear(dim, hidden, options=options)
        self.norm1 = TokenNorm(hidden, options.norm)
        self.act1 = RPReLU(hidden)
        self.fc2 = BinaryLinear(hidden, dim, options=options)
        self.norm2 = TokenNorm(dim, options.norm)
        self.act2 = RPReLU(dim)
        self.dropout = nn.Dropout(dropout)
        self.layerscale: nn.Module = LayerScale(dim, layerscale_init) if layerscale_init is not None else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.act1(self.norm1(self.fc1(x)) + x.repeat(*([1] * (x.dim() - 1)), self.ratio))
        pooled = h.reshape(*h.shape[:-1], self.dim, self.ratio).mean(dim=-1)
        y = self.act2(self.norm2(self.fc2(h)) + pooled)
        return self.layerscale(self.dropout(y))


class BinaryTransformerEncoderLayer(nn.Module):
    """A fully binary pre-norm transformer encoder layer: ``x = x + Attn(norm_1(x)); x = x + MLP(norm_2(x))``.

    Attention = :class:`BinaryMultiHeadAttention` (no K/V reduction), MLP = :class:`BinaryMLP`; every linear
    layer is binary, the two norms, the shortcuts and the softmax are real. Works on short sequences (the
    binarized PoseDiffusion decoder runs it on the 3 frame tokens of a window).

    Args:
        d_model: width; nhead: heads; dim_feedforward: MLP width (a multiple of d_model);
        options: the binary options (``norm`` also for the two pre-norms);
        layerscale_init: LayerScale init of both branches (None: no LayerScale); dropout.
    Shapes: (B, L, d_model) -> (B, L, d_model).
    """

    def __init__(
        self,
        d_model: int,
        nhead: int,
        dim_feedforward: int,
        options: BinaryOptions = DEFAULT_OPTIONS,
        layerscale_init: float | None = None,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.norm1 = TokenNorm(d_model, options.norm)
        self.attn = BinaryMultiHeadAttention(d_model, nhead, options, layerscale_init=layerscale_init, dropout=dropout)
        self.norm2 = TokenNorm(d_model, options.norm)
        self.mlp = BinaryMLP(d_model, dim_feedforward, options, layerscale_init, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, L, d_model) -> (B, L, d_model)."""
        if x.dim() != 3:
            raise ConfigError(f"BinaryTransformerEncoderLayer expects (B, L, D), found shape {tuple(x.shape)}")
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))
