"""Runtime fusion of the deploy model: fewer, larger ops around the C kernels, the same function.

:func:`fuse_runtime` rewrites a deploy runtime in memory (after :func:`~biloc_core.deploy.layers.convert_binary_layers`
and :func:`~biloc_core.deploy.layers.fold_batchnorms`, once the weights are in place). It changes no parameter or
buffer, so the state dict and the file format stay what they were, and every kernel module is still called as a
module (cost hooks and decision hooks see every binary layer).

The rule: a module that passes its fusability check (the ``_*_fusable`` functions below) has its class swapped, in
place, for a SUBCLASS of its class with the same parameters and buffers and a leaner ``forward``; nothing else
ever changes a module's class, and every swap goes through :func:`_swap` with this table (:data:`FUSED_CLASSES`):

========================  ========================  ====================================================================
original class            fused class               when
========================  ========================  ====================================================================
``BinarySelfAttention``   ``_FusedSelfAttention``   folded BNs, kernel Q / K / V / QK / AV, a quantizer, RPReLUs
``BinaryActivation``      ``_KernelThreshold``      the Q / K / V sign binarizers (RSign, ...) of a fused attention
``BinaryProjection``      ``_FusedProjection``      folded BN, RPReLU
``BinaryMLP``             ``_FusedMLP``             folded BNs, RPReLUs
``MSGDCBlock``            ``_FusedMSGDCBlock``      kernel convs, folded BNs (``_msgdc_fusable``)
``ShiftBranches``         ``_DepthwiseShifts``      kernels no wider than the azimuth
``TimeEmbedding``         ``_CachedTimeEmbedding``  always (every fusion empties its cache)
``RealPatchMerging``      ``_TokenPatchMerging``    a 2 x 2 / s2 conv (``_merging_fusable``)
``TokenNorm``             ``_ChannelLastAffine``    a folded BatchNorm
``RPReLU``                ``_FastRPReLU``           always
``ModuleList``            ``_TrunkLayers``          trunk=True: blocks that ONE C call runs (``_fuse_trunks``)
``Localizer``             ``_FusedLocalizer``       trunk and decode: a C trunk and a fusable head (``_decode_fusable``)
========================  ========================  ====================================================================

Running :func:`fuse_runtime` again re-applies the table (idempotent: a fused class counts as its original); with
``decode=False`` a ``_FusedLocalizer`` goes back to ``Localizer``, the only swap back. What the fused forms do:

- the real-valued chain after a kernel linear, ``RPReLU(norm(linear(x)) + residual)`` (Q / K / V and the context
  of binary attention, the output projection, both MLP layers), and BHViT's MSGDC ``sum_d RPReLU(conv_d(b))`` run
  as ONE C pass each (:func:`biloc_core.kernels.rprelu`): the folded BatchNorm ``x * s + t``, the residual add (the
  MLP's channel repeat read in place), RPReLU and the running sum, op by op as torch does them: bit-equal.
- every other folded token BatchNorm is one broadcast ``x * s + t`` on the channel (last) axis (no reshapes);
  any RPReLU left is ``prelu(x - gamma) + zeta`` (torch's PReLU kernel, bit-equal to ``where``).
- the Q / K / V sign binarizers of binary attention become ``x - beta``: their only consumers are the Q K^T and A V
  kernels, which pack the sign of their float input (bit = value < 0, sign(0) = +1, the training rule); the
  attention quantizer hands its integer levels straight to the A V kernel.
- BHViT's shift branches (four rolls + LayerScales per block) are one circular depthwise conv along azimuth
  (weights built from the LayerScale values when :func:`fuse_runtime` runs): equal up to the rounding of the sum.
- the real patch merging's 2 x 2 / s2 conv is one GEMM of the patch matrix gathered from the token rows; the
  denoiser's time embedding (a function of the integer timesteps only) is kept per timestep tuple.
- BHViT's MSGDC block runs on channel-last tokens end to end: the shared sign binarizer is one ``where``, the
  circular azimuth padding one concatenation, the elevation zero padding the conv kernel's own (``known_border``),
  the convs read the channels-last buffer in place (the kernels' NHWC layout); the MLP's group means are a GEMV.
- the binary encoder layers of the denoiser (every student's decoder trunk: 8 x 6 binary linears, binary attention
  on the 3 frame tokens, folded BatchNorms, RPReLUs, residuals) run as ONE C call per denoiser step, and each BHViT
  stage of MSMHA blocks (window split, global tokens, token LayerNorm, 2-bit attention, merge, projection, MLP,
  shift conv) as ONE C call per stage (:class:`_KernelBlocks`, :class:`biloc_core.kernels.TransformerPlan`): the
  same op sequence as the per-op runtime (bit-equal outside the softmax's exp, the LayerNorm's moments and the
  sum orders of the shift conv and the MLP's group means). Their parameters are copied into flat blobs when
  :func:`fuse_runtime` runs (call it again after changing weights in place); ``trunk=False`` keeps the per-op
  runtime of those blocks for comparisons.
- a localizer with such a trunk runs its WHOLE DDIM decode (every step's pose embedding, time embedding, input
  projection, trunk, head and DDIM update, for all K hypotheses) as ONE C call (:class:`_KernelDecode`,
  :class:`biloc_core.kernels.DecoderPlan`; ``decode=False`` keeps one trunk call per step): the same function up to
  the rounding of the input projection's sum order, the LayerNorm's moments and libm's sin / cos / exp.
Dropout is skipped (the deploy runtime is eval-only).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from biloc_core import kernels as K
from biloc_core.binary.attention import (
    BinaryMLP,
    BinaryProjection,
    BinarySelfAttention,
    BinaryTransformerEncoderLayer,
)
from biloc_core.binary.layers import LayerScale, RealPatchMerging, TokenNorm
from biloc_core.binary.quantizers import (
    BinaryActivation,
    OneBitAttentionQuantizer,
    RPReLU,
    TwoBitAttentionQuantizer,
)
from biloc_core.deploy.layers import FoldedBatchNorm, KernelAV, KernelConv2d, KernelLinear, KernelQK, _u64
from biloc_core.diffusion import DiffusionSchedule, ddim_timesteps, x0_bounds
from biloc_core.geometry import POSE_DIM
from biloc_core.models.bhvit import MSGDC, MSMHA, MSGDCBlock, MSMHABlock, ShiftBranches
from biloc_core.models.denoiser import HarmonicEmbedding, PoseDenoiser, TimeEmbedding
from biloc_core.models.localizer import Localizer
from biloc_core.window_rule import WINDOW

__all__ = ["fuse_runtime"]


class _ChannelLastAffine(TokenNorm):
    """A token BatchNorm folded to ``x * s + t`` over the last axis (the fused form of TokenNorm "bn")."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fb = self.norm
        return x * fb.scale + fb.shift


class _FastRPReLU(RPReLU):
    """RPReLU as ``prelu(x - gamma) + zeta``: torch's PReLU kernel, bit-equal to ``where(y >= 0, y, slope * y)``.

    ``_views`` (set by :func:`fuse_runtime`): gamma / zeta shaped for a 4-D NCHW input when ``channel_dim`` is 1.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.channel_dim == -1 or self.channel_dim == x.dim() - 1:
            c = self.channels
            return F.prelu((x - self.gamma).reshape(-1, c), self.slope).reshape(x.shape) + self.zeta
        if self.channel_dim == 1 and x.dim() == 4:  # NCHW: PReLU's own channel axis
            g, z = self._views
            return F.prelu(x - g, self.slope) + z
        return RPReLU.forward(self, x)


class _KernelThreshold(BinaryActivation):
    """A sign binarizer feeding only sign-packing kernels: ``x - beta`` (the kernel packs bit = value < 0)."""

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        if self.channel_dim % a.dim() == a.dim() - 1:
            return a - self.beta
        shape = [1] * a.dim()
        shape[self.channel_dim % a.dim()] = self.channels
        return a - self.beta.view(shape)


class _DepthwiseShifts(ShiftBranches):
    """BHViT's shift branches as ONE circular depthwise 1 x (2R + 1) conv along azimuth (R = the largest shift).

    Every branch is linear in the tokens: a rolling mean ``LS(mean_{|o| <= r} x[w + o])`` or a channel-mix roll
    ``LS(x[w + o_c])`` (o_c = 0, 0, -r, +r by channel quarter), LS = ``x * s + m``. Their sum is a per-channel
    weighted sum of the 2R + 1 azimuth neighbours plus the sum of the LayerScale shifts: the weights are built once
    (:meth:`build`, from the current LayerScale values) and applied as a depthwise conv on a circularly padded
    channels-last grid. Same function up to float rounding (sum order).
    """

    def build(self) -> None:
        dim = self.scale_mean[0].scale.numel()
        rad = max((k - 1) // 2 for k in self.kernels)
        w = torch.zeros(dim, 2 * rad + 1)
        bias = torch.zeros(dim)
        quarters = torch.arange(dim).chunk(4)
        with torch.no_grad():
            for k, ls_mean, ls_mix in zip(self.kernels, self.scale_mean, self.scale_mix, strict=True):
                r = (k - 1) // 2
                w[:, rad - r : rad + r + 1] += (ls_mean.scale.float() / k)[:, None]
                bias += ls_mean.shift.float() + ls_mix.shift.float()
                sm = ls_mix.scale.float()
                for qi, offset in zip(range(len(quarters)), (0, 0, -r, r), strict=False):
                    idx = quarters[qi]
                    w[idx, rad + offset] += sm[idx]
        self._rad = rad
        self._weight = w.reshape(dim, 1, 1, 2 * rad + 1).contiguous()
        self._bias = bias

    def forward(self, n: torch.Tensor) -> torch.Tensor:
        b, tokens, c = n.shape
        h, w = self.hw
        r = self._rad
        g = n.reshape(b, h, w, c)
        padded = torch.cat([g[:, :, w - r :], g, g[:, :, :r]], dim=2)  # (B, H, W + 2R, C): circular in azimuth
        y = F.conv2d(padded.permute(0, 3, 1, 2), self._weight, self._bias, groups=c)  # channels-last (B, C, H, W)
        return y.permute(0, 2, 3, 1).reshape(b, tokens, c)


class _CachedTimeEmbedding(TimeEmbedding):
    """The denoiser's time embedding with its results kept per timestep tuple: a function of the integer timesteps
    only (sinusoid + a 2-layer MLP, ~0.13 ms per call on one core), and a DDIM decode visits the same few timesteps
    for every window. Values are the module's own (computed once by its forward); the cache is dropped by
    :func:`fuse_runtime` (call it again after changing the weights in place)."""

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        key = (t.dtype, tuple(t.tolist()))
        cache = self.__dict__.setdefault("_cache", {})
        out = cache.get(key)
        if out is None:
            out = TimeEmbedding.forward(self, t)
            if len(cache) < 4096:
                cache[key] = out
        return out


class _TokenPatchMerging(RealPatchMerging):
    """The real patch merging on tokens: the 2 x 2 / stride 2 conv as ONE GEMM of the (B H W / 4, 4 C) patch matrix
    (gathered straight from the token rows, no grid transposes) with the conv weight reordered once (``_wm``
    (4 C, C_out), tap-major like the patch rows), then ``norm`` and the position embedding as in training. Same
    function up to the rounding of the sum order."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, c = x.shape
        h, w = self.in_hw
        n = self.norm0(x).view(b, h // 2, 2, w // 2, 2, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, 4 * c)
        y = self.norm((n @ self._wm).view(b, (h // 2) * (w // 2), -1))
        return y + self.pos if self.pos is not None else y


def _act(
    act: RPReLU,
    y: torch.Tensor,
    res: torch.Tensor | None = None,
    into: torch.Tensor | None = None,
    norm: TokenNorm | None = None,
) -> torch.Tensor:
    """RPReLU ``act`` of ``norm(y) + res`` over the LAST axis of ``y`` (whatever the module's ``channel_dim``: the
    caller passes channel-last tensors); norm None: of ``y + res``; res None: no residual; ``into`` given:
    ``into += act(...)``. ``norm`` is a folded token BatchNorm.

    With a fused RPReLU the residual add and the activation run as one C pass (:func:`biloc_core.kernels.rprelu`,
    bit-equal to the torch op sequence), written in place into ``y`` (a fresh tensor the caller owns) or added into
    ``into``. ``res`` of width P < C is read repeated along the channels. Other activations: the torch ops.
    """
    arrays = getattr(act, "_arrays", None)
    c = y.shape[-1]
    affine = None if norm is None else getattr(norm, "_arrays", None)
    if arrays is None or y.dtype != torch.float32 or (norm is not None and affine is None):  # the ops in torch
        t = y if norm is None else norm(y)
        t = t if res is None else (t.view(*t.shape[:-1], -1, res.shape[-1]) + res.unsqueeze(-2)).view(t.shape)
        u = t - act.gamma
        t = torch.where(u >= 0, u, act.slope * u) + act.zeta
        return t if into is None else into.add_(t)
    y2 = y.reshape(-1, c)
    if not y2.is_contiguous():
        y2 = y2.contiguous()
    r2 = None if res is None else res.reshape(y2.shape[0], -1).contiguous().numpy()
    out = y2 if into is None else into.reshape(-1, c)
    K.rprelu(y2.numpy(), *arrays, res=r2, out=out.numpy(), accumulate=into is not None, affine=affine)
    return out.view(y.shape) if into is None else into


class _FusedSelfAttention(BinarySelfAttention):
    """Binary self-attention (no K/V reduction, quantized attention, kernel products) with the folded parts skipped.

    Same computation as :meth:`BinarySelfAttention.forward`: ``RPReLU(norm(linear(x)) + x)`` of Q / K / V and the
    context's ``RPReLU(norm(P V) + q + k + v)`` are one C pass each, the sign binarizers are thresholds packed by the
    kernels, eval-mode dropout is skipped, and the attention quantizer hands its integer levels straight to the
    A V kernel (the training model multiplies ``levels * scale``; the kernel multiplies the levels and scales the
    integer result once).
    """

    def forward(self, x: torch.Tensor, hw: tuple[int, int] | None = None) -> torch.Tensor:
        b, n, d = x.shape
        h, dh = self.num_heads, self.head_dim
        q = _act(self.act_q, self.query(x), x, norm=self.norm_q)
        k = _act(self.act_k, self.key(x), x, norm=self.norm_k)
        v = _act(self.act_v, self.value(x), x, norm=self.norm_v)
        qh = (q - self.bin_q.beta).view(b, n, h, dh).transpose(1, 2)
        kh = (k - self.bin_k.beta).view(b, n, h, dh).transpose(1, 2)
        vh = (v - self.bin_v.beta).view(b, n, h, dh).transpose(1, 2)
        scores = self.qk_matmul(qh, kh.transpose(-1, -2)) / math.sqrt(dh)
        levels = self.attn_quantizer.levels(torch.softmax(scores, dim=-1))
        context = self.av_matmul(levels, vh).transpose(1, 2).reshape(b, n, d)
        return _act(self.act_c, self.norm_c(context) + q + k, v)  # ((norm(c) + q) + k) + v as in training


class _FusedMLP(BinaryMLP):
    """The binary MLP with ``act(norm(fc(.)) + residual)`` as one C pass per layer (the channel repeat of x read in
    place) and the group means of ``h`` as a product with a (r,) vector of 1 / r (same values up to the rounding of
    the sum order)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead, d, r = x.shape[:-1], self.dim, self.ratio
        h = _act(self.act1, self.fc1(x), x, norm=self.norm1)  # norm1(fc1(x)) + x repeated r times
        pooled = torch.matmul(h.view(*lead, d, r), self._mean_weights)  # means of r channels: a GEMV, 3x mean()
        return self.layerscale(_act(self.act2, self.fc2(h), pooled, norm=self.norm2))


class _FusedProjection(BinaryProjection):
    """The binary output projection with ``act(norm(dense(x)) + x)`` as one C pass (eval-mode dropout skipped)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layerscale(_act(self.act, self.dense(x), x, norm=self.norm))


class _FusedMSGDCBlock(MSGDCBlock):
    """BHViT's stage-1/2 layer on channel-last tokens end to end (no grid transposes).

    ``b = sign(norm1(x) - beta)`` as one ``where`` on the (B, H, W, C) token view; per dilation d the circular
    azimuth padding is one concatenation and the elevation zero padding is the conv kernel's own (its module knows
    the border, ``known_border``); each conv runs on the channels-last buffer (the kernels' fast NHWC layout) and
    its RPReLU + the running sum is one C pass. Then ``norm`` and the rest of the block as in training.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mixer = self.mixer
        bsz, tokens, c = x.shape
        h, w = self.hw
        g = self.norm1(x).view(bsz, h, w, c)
        one = torch.ones((), dtype=g.dtype)
        b = torch.where(g >= mixer.binarize.beta, one, -one)  # sign(g - beta), sign(0) = +1
        total: torch.Tensor | None = None
        for d, conv, act in zip(mixer.dilations, mixer.convs, mixer.acts, strict=True):
            padded = torch.cat([b[:, :, w - d :], b, b[:, :, :d]], dim=2)  # (B, H, W + 2d, C), circular in W
            y = conv(padded.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)  # (B, H, W, C) channels-last buffer
            total = _act(act, y) if total is None else _act(act, y, into=total)
        assert total is not None
        x = x + mixer.norm(total.reshape(bsz, tokens, c))
        n = self.norm2(x)
        return x + self.mlp(n) + self.shifts(n)


def _vec(t: torch.Tensor) -> np.ndarray:
    """A float32 NumPy copy of a parameter / buffer (the trunk's blobs own their values)."""
    return t.detach().float().reshape(-1).contiguous().numpy().copy()


def _block_linear(lin: KernelLinear, norm: TokenNorm, act: RPReLU) -> dict[str, Any]:
    """One ``RPReLU(BN(linear(x)) + res)`` block in the form of :class:`biloc_core.kernels.TransformerPlan`."""
    fb = norm.norm
    return {
        "w": K.PackedMatrix(panels=_u64(lin.panels).copy(), n=lin.out_features, k=lin.in_features),
        "offset": None if lin.offset is None else _vec(lin.offset),
        "scale": _vec(lin.scale),
        "bias": None if lin.bias is None else _vec(lin.bias),
        "bn_s": _vec(fb.scale),
        "bn_t": _vec(fb.shift),
        "gamma": _vec(act.gamma),
        "slope": _vec(act.slope),
        "zeta": _vec(act.zeta),
    }


def _layerscale(m: nn.Module) -> tuple[np.ndarray | None, np.ndarray | None]:
    return (_vec(m.scale), _vec(m.shift)) if isinstance(m, LayerScale) else (None, None)


def _parts(block: nn.Module) -> tuple[Any, Any, Any, Any, Any]:
    """(attention core, output projection, MLP, norm1, norm2) of a decoder layer or a BHViT MSMHA block."""
    if isinstance(block, MSMHABlock):
        return block.mixer.attention, block.proj, block.mlp, block.norm1, block.norm2
    return block.attn.attention, block.attn.output, block.mlp, block.norm1, block.norm2


def _layer_spec(block: nn.Module) -> dict[str, Any]:
    """The parameters of one fused binary block, copied for the C core (``bk_tlayer``; ``bk_msmha`` for MSMHA)."""
    att, proj, mlp, norm1, norm2 = _parts(block)
    quant = att.attn_quantizer
    heads = att.num_heads
    with torch.no_grad():
        if isinstance(quant, OneBitAttentionQuantizer):  # levels round(P / alpha) in {0, 1}, output alpha * levels
            alpha, zp, planes, mult = quant.scale().reshape(1).expand(heads), torch.zeros(heads), 1, 1
        else:  # 2-bit: round(3 P / alpha_h + zp_h) in {0..3}, output alpha_h * levels
            alpha, zp, planes, mult = quant.scale().reshape(heads), quant.zero_point, 3, 3
        ls_a, ls_m = _layerscale(proj.layerscale), _layerscale(mlp.layerscale)
        spec = {
            "d": att.dim, "heads": heads, "ffn": mlp.dim * mlp.ratio, "planes": planes, "mult": mult,
            "n1_s": _vec(norm1.norm.scale), "n1_t": _vec(norm1.norm.shift),
            "n2_s": _vec(norm2.norm.scale), "n2_t": _vec(norm2.norm.shift),
            "thr_q": _vec(att.bin_q.beta), "thr_k": _vec(att.bin_k.beta), "thr_v": _vec(att.bin_v.beta),
            "level_alpha": _vec(alpha), "level_zp": _vec(zp),
            "ctx_s": _vec(att.norm_c.norm.scale), "ctx_t": _vec(att.norm_c.norm.shift),
            "ctx_gamma": _vec(att.act_c.gamma), "ctx_slope": _vec(att.act_c.slope), "ctx_zeta": _vec(att.act_c.zeta),
            "ls_attn_s": ls_a[0], "ls_attn_m": ls_a[1], "ls_mlp_s": ls_m[0], "ls_mlp_m": ls_m[1],
            "q": _block_linear(att.query, att.norm_q, att.act_q),
            "k": _block_linear(att.key, att.norm_k, att.act_k),
            "v": _block_linear(att.value, att.norm_v, att.act_v),
            "o": _block_linear(proj.dense, proj.norm, proj.act),
            "fc1": _block_linear(mlp.fc1, mlp.norm1, mlp.act1),
            "fc2": _block_linear(mlp.fc2, mlp.norm2, mlp.act2),
        }  # fmt: skip
        if isinstance(block, MSMHABlock):
            mixer, shifts = block.mixer, block.shifts
            ln = mixer.token_norm
            fused_shifts = isinstance(shifts, _DepthwiseShifts)
            spec.update(
                H=mixer.hw[0], W=mixer.hw[1], wh=mixer.window[0], ww=mixer.window[1],
                a1=_vec(mixer.a1), parm=_vec(mixer.parm), ln_g=_vec(ln.weight), ln_b=_vec(ln.bias), ln_eps=ln.eps,
                shift_taps=2 * shifts._rad + 1 if fused_shifts else 0,
                shift_w=_vec(shifts._weight) if fused_shifts else None,
                shift_b=_vec(shifts._bias) if fused_shifts else None,
            )  # fmt: skip
        return spec


def _common_fusable(block: nn.Module) -> bool:
    att, proj, mlp, norm1, norm2 = _parts(block)
    return (
        type(att) is _FusedSelfAttention
        and type(proj) is _FusedProjection
        and type(mlp) is _FusedMLP
        and all(_is_folded_bn(n) for n in (norm1, norm2, proj.norm, mlp.norm1, mlp.norm2))
        and type(att.attn_quantizer) in (OneBitAttentionQuantizer, TwoBitAttentionQuantizer)
        and all(type(a.dropout) is nn.Dropout for a in (att, proj, mlp))  # eval-mode dropout: skipped
        and all(type(m) in (LayerScale, nn.Identity) for m in (proj.layerscale, mlp.layerscale))
        and all(
            a.channel_dim in (-1, 2) for a in (att.act_q, att.act_k, att.act_v, att.act_c, proj.act, mlp.act1, mlp.act2)
        )
        and all(isinstance(lin, KernelLinear) for lin in (proj.dense, mlp.fc1, mlp.fc2))
        and all(lin.threads == 1 for lin in (att.query, att.key, att.value, proj.dense, mlp.fc1, mlp.fc2))
    )  # the C blocks run on one thread (the node's default): a multi-threaded runtime keeps the per-op kernels


def _trunk_fusable(layer: nn.Module) -> bool:
    """A binary encoder layer whose every part the C trunk computes exactly as the fused per-op runtime does."""
    return type(layer) is BinaryTransformerEncoderLayer and _common_fusable(layer)


def _msmha_fusable(block: nn.Module) -> bool:
    """A BHViT MSMHA block the C core runs (``bk_msmha``): fused attention / projection / MLP, an affine token
    LayerNorm, shift branches fused to the depthwise conv (or none)."""
    if type(block) is not MSMHABlock or type(block.mixer) is not MSMHA or not _common_fusable(block):
        return False
    ln, shifts = block.mixer.token_norm, block.shifts
    return (
        type(ln) is nn.LayerNorm
        and tuple(ln.normalized_shape) == (block.mixer.attention.dim,)
        and ln.weight is not None
        and ln.bias is not None
        and (isinstance(shifts, _DepthwiseShifts) or (type(shifts) is ShiftBranches and not shifts.kernels))
    )


def _msgdc_spec(block: MSGDCBlock) -> dict[str, Any]:
    """The parameters of one fused MSGDC block, copied for the C core (``bk_msgdc``)."""
    mixer, mlp, shifts = block.mixer, block.mlp, block.shifts
    fused_shifts = isinstance(shifts, _DepthwiseShifts)
    ls = _layerscale(mlp.layerscale)
    convs = []
    with torch.no_grad():
        for d, conv, act in zip(mixer.dilations, mixer.convs, mixer.acts, strict=True):
            packed = K.PackedConv(
                words=_u64(conv.words).copy(), cout=conv.out_channels, cin_g=conv.in_channels // conv.groups,
                kh=3, kw=3, groups=conv.groups,
            )  # fmt: skip
            convs.append({
                "dil": int(d), "w": packed, "scale": _vec(conv.scale),
                "bias": None if conv.bias is None else _vec(conv.bias),
                "gamma": _vec(act.gamma), "slope": _vec(act.slope), "zeta": _vec(act.zeta),
            })  # fmt: skip
        return {
            "d": mixer.binarize.channels, "ffn": mlp.dim * mlp.ratio, "H": block.hw[0], "W": block.hw[1],
            "groups": mixer.convs[0].groups, "n_dil": len(convs),
            "n1_s": _vec(block.norm1.norm.scale), "n1_t": _vec(block.norm1.norm.shift),
            "thr": _vec(mixer.binarize.beta),
            "mn_s": _vec(mixer.norm.norm.scale), "mn_t": _vec(mixer.norm.norm.shift),
            "n2_s": _vec(block.norm2.norm.scale), "n2_t": _vec(block.norm2.norm.shift),
            "ls_mlp_s": ls[0], "ls_mlp_m": ls[1],
            "shift_taps": 2 * shifts._rad + 1 if fused_shifts else 0,
            "shift_w": _vec(shifts._weight) if fused_shifts else None,
            "shift_b": _vec(shifts._bias) if fused_shifts else None,
            "fc1": _block_linear(mlp.fc1, mlp.norm1, mlp.act1),
            "fc2": _block_linear(mlp.fc2, mlp.norm2, mlp.act2),
            "convs": convs,
        }  # fmt: skip


def _msgdc_stage_fusable(block: nn.Module) -> bool:
    """A runtime-fused MSGDC block the C core runs (``bk_msgdc``): 3 x 3 dilated convs of one group count, folded
    norms, the fused MLP, shift branches fused to the depthwise conv (or none)."""
    if type(block) is not _FusedMSGDCBlock:
        return False
    mixer, mlp, shifts = block.mixer, block.mlp, block.shifts
    return (
        all(_is_folded_bn(n) for n in (block.norm1, block.norm2, mixer.norm, mlp.norm1, mlp.norm2))
        and 1 <= len(mixer.convs) <= K.GC_MAX_DIL
        and all(
            c.kernel_size == (3, 3) and c.dilation == (d, d) and c.groups == mixer.convs[0].groups
            for d, c in zip(mixer.dilations, mixer.convs, strict=True)
        )
        and type(mlp) is _FusedMLP
        and type(mlp.dropout) is nn.Dropout
        and type(mlp.layerscale) in (LayerScale, nn.Identity)
        and all(a.channel_dim in (-1, 2) for a in (mlp.act1, mlp.act2))
        and all(isinstance(lin, KernelLinear) for lin in (mlp.fc1, mlp.fc2))
        and all(m.threads == 1 for m in (*mixer.convs, mlp.fc1, mlp.fc2))  # one thread, as for the other blocks
        and (isinstance(shifts, _DepthwiseShifts) or (type(shifts) is ShiftBranches and not shifts.kernels))
    )


class _KernelBlocks(nn.Module):
    """Binary blocks run as ONE C call: a denoiser's encoder layers (``kind="layers"``: (B, L, d) tokens of B
    sequences) or a BHViT stage of MSMHA blocks (``kind="msmha"``: (B, H W, d) tokens of B images) -> float32.

    Holds no parameters or buffers (the state dict stays the model's): the blocks' values are copied into a
    :class:`~biloc_core.kernels.TransformerPlan` when it is built. The block modules stay where they are
    (unregistered references here, for the binarisation taps); they are not called. ``record_taps = True`` makes
    each call append ``(kernel linear module, its float input (rows, K))`` for every binary linear of every block to
    ``taps`` (what :func:`~biloc_core.deploy.decision_flips` compares with the training model's decisions).
    """

    binary = True
    kernel = True

    def __init__(self, blocks: list[nn.Module], kind: str = "layers"):
        super().__init__()
        self.__dict__["_blocks"] = list(blocks)  # plain references: not submodules
        self.kind = kind
        self.plan: K.TransformerPlan | K.MSGDCPlan = (
            K.MSGDCPlan([_msgdc_spec(m) for m in blocks])
            if kind == "msgdc"
            else K.TransformerPlan([_layer_spec(m) for m in blocks], kind=kind)
        )
        self.record_taps = False
        self.taps: list[tuple[nn.Module, torch.Tensor]] = []

    def binary_macs(self, x: torch.Tensor) -> int:
        """Binary MACs of one call on x: linears, Q K^T, and A V over its planes."""
        return self.plan.binary_macs(int(x.shape[0]), int(x.shape[1]))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        b, n, _ = h.shape
        x = h.detach().to(torch.float32, copy=True).contiguous()
        sizes = self.plan.tap_sizes(b, n) if self.record_taps else []
        taps = np.empty(sum(map(sum, sizes)), np.float32) if self.record_taps else None
        self.plan.run(x.numpy(), taps)
        if taps is not None and self.kind == "msgdc":
            self._msgdc_taps(torch.from_numpy(taps), sizes, b)
        elif taps is not None:
            self.taps += self.layer_taps(torch.from_numpy(taps), sizes)
        return x

    def layer_taps(
        self, t: torch.Tensor, sizes: list[tuple[int, int, int, int]]
    ) -> list[tuple[nn.Module, torch.Tensor]]:
        """The (kernel linear, its float input rows) pairs of one call's taps ``t`` (``kind`` "layers" / "msmha")."""
        out, at = [], 0
        for block, parts in zip(self.__dict__["_blocks"], sizes, strict=True):
            att, proj, mlp, _, _ = _parts(block)
            chunks = []
            for size, width in zip(parts, (att.dim, att.dim, att.dim, mlp.fc1.out_features), strict=True):
                chunks.append(t[at : at + size].view(-1, width))
                at += size
            seq, m, n2, hid = chunks
            out += [(att.query, seq), (att.key, seq), (att.value, seq), (proj.dense, m)]
            out += [(mlp.fc1, n2), (mlp.fc2, hid)]
        return out

    def _msgdc_taps(self, t: torch.Tensor, sizes: list[tuple[int, int, int]], b: int) -> None:
        """Each conv's input as the per-op runtime builds it (the +-1 signs of norm1(x) - thr, padded circularly in
        W by the dilation, NCHW; the conv's known border adds the zero rows), and the MLP's two inputs."""
        at = 0
        for block, (n_size, n2_size, h_size) in zip(self.__dict__["_blocks"], sizes, strict=True):
            h, w = block.hw
            mixer, mlp = block.mixer, block.mlp
            n = t[at : at + n_size].view(b, h, w, -1)
            n2 = t[at + n_size : at + n_size + n2_size].view(-1, n.shape[-1])
            hid = t[at + n_size + n2_size : at + n_size + n2_size + h_size].view(n2.shape[0], -1)
            at += n_size + n2_size + h_size
            one = torch.ones((), dtype=n.dtype)
            signs = torch.where(n >= mixer.binarize.beta, one, -one)
            for d, conv in zip(mixer.dilations, mixer.convs, strict=True):
                padded = torch.cat([signs[:, :, w - d :], signs, signs[:, :, :d]], dim=2).permute(0, 3, 1, 2)
                self.taps.append((conv, padded))
            self.taps += [(mlp.fc1, n2), (mlp.fc2, hid)]


class _TrunkLayers(nn.ModuleList):
    """A list of blocks whose iteration yields the one C call instead of the blocks (the owner's
    ``for layer in self.layers: h = layer(h)`` then makes one call); indexing, ``len`` and the state dict are the
    list's own."""

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter((self.__dict__["_trunk"],))


def _swap_in(blocks: nn.ModuleList, owner: nn.Module, name: str, kind: str) -> None:
    mod = _KernelBlocks(list(blocks._modules.values()), kind)
    _swap(blocks, nn.ModuleList)
    blocks.__dict__["_trunk"] = mod
    setattr(owner, name, mod)  # a submodule (cost and tap hooks see it); no parameters, no buffers


def _fuse_trunks(model: nn.Module) -> None:
    """The denoisers' binary encoder layers and BHViT's MSMHA stages as one C call each."""
    for m in list(model.modules()):
        layers = getattr(m, "layers", None)
        if isinstance(layers, nn.ModuleList) and len(layers) > 0:
            blocks = list(layers._modules.values())
            if all(_trunk_fusable(la) for la in blocks) and len({la.attn.attention.dim for la in blocks}) == 1:
                _swap_in(layers, m, "kernel_trunk", "layers")
        stages = getattr(m, "stages", None)
        if isinstance(stages, nn.ModuleList):
            for s, stage in enumerate(stages):
                blocks = list(stage._modules.values()) if isinstance(stage, nn.ModuleList) else []
                if blocks and all(_msmha_fusable(b) for b in blocks):
                    _swap_in(stage, m, f"kernel_stage{s}", "msmha")
                elif blocks and all(_msgdc_stage_fusable(b) for b in blocks):
                    _swap_in(stage, m, f"kernel_stage{s}", "msgdc")


class _KernelDecode(nn.Module):
    """A localizer's whole DDIM decode as ONE C call (:class:`biloc_core.kernels.DecoderPlan`): for every step the
    harmonic pose embedding, the (cached) time embedding, the input projection of [pose, time, feature, flag], the
    binary trunk, the real head (the noise, or the pose with the localizer's ``prediction`` "x0") and the DDIM
    update (the last step returns its x0, as
    :meth:`~biloc_core.diffusion.DiffusionSchedule.ddim_sample`). ``forward(z (M, N, D), x_T (M, N, 6), steps)``
    -> x0 (M, N, 6) float32.

    Holds no parameters or buffers: the denoiser's real weights are copied into the plan's blob when it is built
    (:func:`fuse_runtime`), the trunk's are its :class:`_KernelBlocks`' plan. The time embeddings and the schedule
    coefficients of a step count are computed once by the modules themselves and kept. ``record_taps`` as for
    :class:`_KernelBlocks` (the trunk's binary-linear inputs, step after step: the training call order).
    """

    binary = True
    kernel = True

    def __init__(self, localizer: nn.Module) -> None:
        super().__init__()
        den = localizer.denoiser
        trunk = den.kernel_trunk
        self.__dict__["_refs"] = (den, localizer.schedule, trunk)  # plain references: not submodules
        lin1, ln, _, lin2 = den.head
        with torch.no_grad():
            real = {
                "freqs": den.pose_embed.freqs, "time_dim": den.time_embed.out_dim, "feat": den.feature_dim,
                "pivot_flag": bool(den.pivot_flag), "predict_x0": int(localizer.prediction == "x0"),
                "w_in": den.input_proj.weight, "b_in": den.input_proj.bias,
                "w_h1": lin1.weight, "b_h1": lin1.bias, "ln_g": ln.weight, "ln_b": ln.bias, "ln_eps": ln.eps,
                "w_h2": lin2.weight, "b_h2": lin2.bias,
            }  # fmt: skip
            real = {k: v.detach().float().numpy() if isinstance(v, torch.Tensor) else v for k, v in real.items()}
        self.plan = K.DecoderPlan(trunk.plan, real)
        self.record_taps = False
        self.taps: list[tuple[nn.Module, torch.Tensor]] = []
        self._steps: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def binary_macs(self, z: torch.Tensor, _x: torch.Tensor | None = None, steps: int = 1, _clip: float = 0.0) -> int:
        """Binary MACs of one decode of z (M, N, D) over ``steps`` steps (the trunk's, every step); the arguments
        are :meth:`forward`'s."""
        return self.plan.binary_macs(int(z.shape[0]), int(z.shape[1]), int(steps))

    def _schedule(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(temb (S, time_dim), coef (S, 4)) of a decode of ``steps`` DDIM steps, from the modules' own values."""
        got = self._steps.get(steps)
        if got is None:
            den, sched, _ = self.__dict__["_refs"]
            times = ddim_timesteps(sched.timesteps, steps)
            with torch.no_grad():
                temb = torch.cat([den.time_embed(torch.full((1,), t, dtype=torch.long)) for t in times])
                tt = torch.tensor(times, dtype=torch.long)
                tn = torch.tensor(times[1:] + times[-1:], dtype=torch.long)
                coef = torch.stack(
                    [
                        sched.sqrt_one_minus_alpha_bar[tt],
                        sched.sqrt_alpha_bar[tt],
                        sched.sqrt_alpha_bar[tn],
                        sched.sqrt_one_minus_alpha_bar[tn],
                    ],
                    dim=1,
                )
            got = (temb.float().contiguous().numpy().copy(), coef.float().contiguous().numpy().copy())
            self._steps[steps] = got
        return got

    def forward(self, z: torch.Tensor, x_t: torch.Tensor, steps: int, clip: float = 0.0) -> torch.Tensor:
        temb, coef = self._schedule(int(steps))
        bounds = x0_bounds(clip)
        zz = z.detach().to(torch.float32).contiguous()
        x = x_t.detach().to(torch.float32, copy=True).contiguous()
        m, n = x.shape[:2]
        sizes = self.plan.tap_sizes(m, n) if self.record_taps else []
        step_floats = sum(map(sum, sizes))
        taps = np.empty(int(steps) * step_floats, np.float32) if self.record_taps else None
        self.plan.run(zz.numpy(), x.numpy(), temb, coef, taps, clip=None if bounds is None else bounds.numpy())
        if taps is not None:
            trunk = self.__dict__["_refs"][2]
            t = torch.from_numpy(taps)
            for s in range(int(steps)):
                self.taps += trunk.layer_taps(t[s * step_floats : (s + 1) * step_floats], sizes)
        return x


class _FusedLocalizer(Localizer):
    """A deploy localizer whose :meth:`decode_window` is ONE C call (:class:`_KernelDecode`, ``kernel_decode``) on
    float32 CPU features outside autograd; anything else takes :meth:`Localizer.decode_window`. Same validation, the
    same x_T draw (``generator``) or ``x_init``, the same result up to float rounding."""

    def decode_window(
        self,
        features: torch.Tensor,
        steps: int | None = None,
        k: int | None = None,
        generator: torch.Generator | None = None,
        x_init: torch.Tensor | None = None,
    ) -> torch.Tensor:
        dec = self._modules.get("kernel_decode")
        if (
            not isinstance(dec, _KernelDecode)
            or features.dtype != torch.float32
            or features.device.type != "cpu"
            or (features.requires_grad and torch.is_grad_enabled())
        ):
            return Localizer.decode_window(self, features, steps, k, generator, x_init)
        steps = self.ddim_steps if steps is None else int(steps)
        z, x = self.window_start(features, k, generator, x_init)
        ddim_timesteps(self.schedule.timesteps, steps)  # validates steps
        return dec(z, x, steps, self.x0_clip).reshape(features.shape[0], -1, WINDOW, POSE_DIM)


def _decode_fusable(loc: nn.Module) -> bool:
    """A localizer whose whole decode the C core runs: a binary trunk in one C call, the denoiser's standard
    embeddings / input projection / head with its feature standardisation folded (identity), the standard
    schedule."""
    if type(loc) not in (Localizer, _FusedLocalizer) or type(loc.schedule) is not DiffusionSchedule:
        return False
    den = loc.denoiser
    if type(den) is not PoseDenoiser or not isinstance(getattr(den, "kernel_trunk", None), _KernelBlocks):
        return False
    head = den.head
    return (
        den.kernel_trunk.kind == "layers"
        and type(den.pose_embed) is HarmonicEmbedding
        and type(den.time_embed) is _CachedTimeEmbedding
        and type(den.input_proj) is nn.Linear
        and den.input_proj.bias is not None
        and bool((den.feature_mean == 0).all())
        and bool((den.feature_inv_std == 1).all())
        and type(head) is nn.Sequential
        and [type(m) for m in head] == [nn.Linear, nn.LayerNorm, nn.ReLU, nn.Linear]
        and all(m.bias is not None for m in (head[0], head[3]))
        and head[1].weight is not None
        and head[1].bias is not None
        and tuple(head[1].normalized_shape) == (head[0].out_features,)
        and head[3].out_features == POSE_DIM
    )


def _is_folded_bn(norm: nn.Module) -> bool:
    return isinstance(norm, TokenNorm) and norm.kind == "bn" and isinstance(norm.norm, FoldedBatchNorm)


def _msgdc_fusable(block: MSGDCBlock) -> bool:
    mixer = block.mixer
    return (
        type(mixer) is MSGDC
        and isinstance(mixer.binarize, BinaryActivation)
        and mixer.binarize.channel_dim == 1
        and max(mixer.dilations) <= block.hw[1]
        and all(
            isinstance(conv, KernelConv2d)
            and conv.offset is None
            and conv.padding == (0, 0)
            and conv.stride == (1, 1)
            and conv.known_border is None
            for conv in mixer.convs
        )
        and all(type(a) in (RPReLU, _FastRPReLU) and a.channel_dim == 1 for a in mixer.acts)
    )


def _merging_fusable(m: RealPatchMerging) -> bool:
    c = m.conv
    return (
        type(c) is nn.Conv2d
        and c.kernel_size == (2, 2)
        and c.stride == (2, 2)
        and c.padding == (0, 0)
        and c.dilation == (1, 1)
        and c.groups == 1
        and c.bias is None
    )


def _acts_ok(*acts: nn.Module) -> bool:
    return all(type(a) in (RPReLU, _FastRPReLU) for a in acts)


#: The class swaps of :func:`fuse_runtime`, original -> fused (the table of the module docstring).
FUSED_CLASSES: dict[type[nn.Module], type[nn.Module]] = {
    BinarySelfAttention: _FusedSelfAttention,
    BinaryActivation: _KernelThreshold,
    BinaryProjection: _FusedProjection,
    BinaryMLP: _FusedMLP,
    MSGDCBlock: _FusedMSGDCBlock,
    ShiftBranches: _DepthwiseShifts,
    TimeEmbedding: _CachedTimeEmbedding,
    RealPatchMerging: _TokenPatchMerging,
    TokenNorm: _ChannelLastAffine,
    RPReLU: _FastRPReLU,
    nn.ModuleList: _TrunkLayers,
    Localizer: _FusedLocalizer,
}


def _swap(m: nn.Module, original: type[nn.Module]) -> None:
    """The one class swap: ``m`` (an ``original``) becomes its fused class of :data:`FUSED_CLASSES`."""
    if not isinstance(m, original):
        raise TypeError(f"fusion: expected a {original.__name__}, found {type(m).__name__}")
    m.__class__ = FUSED_CLASSES[original]


def fuse_runtime(model: nn.Module, trunk: bool = True, decode: bool = True) -> nn.Module:
    """Applies the runtime fusions of the module docstring to ``model`` in place and returns it. Idempotent.

    ``trunk``: run each denoiser's binary encoder layers and each MSMHA stage as one C call
    (:class:`_KernelBlocks`); False keeps the per-op runtime of those blocks (for comparisons). ``decode`` (with
    ``trunk``): run a localizer's whole DDIM decode as one C call (:class:`_KernelDecode`); False keeps one trunk
    call per denoiser step (for comparisons)."""
    for m in list(model.modules()):
        if (
            type(m) is BinarySelfAttention
            and m.kv_reduction == (1, 1)
            and all(_is_folded_bn(getattr(m, nm)) for nm in ("norm_q", "norm_k", "norm_v", "norm_c"))
            and all(isinstance(getattr(m, nm), BinaryActivation) for nm in ("bin_q", "bin_k", "bin_v"))
            and all(isinstance(getattr(m, nm), KernelLinear) for nm in ("query", "key", "value"))
            and isinstance(m.qk_matmul, KernelQK)
            and isinstance(m.av_matmul, KernelAV)
            and m.attn_quantizer is not None
            and _acts_ok(m.act_q, m.act_k, m.act_v, m.act_c)
        ):
            for nm in ("bin_q", "bin_k", "bin_v"):
                _swap(getattr(m, nm), BinaryActivation)
            m.av_matmul.levels_input = True
            _swap(m, BinarySelfAttention)
        elif type(m) is BinaryProjection and _is_folded_bn(m.norm) and _acts_ok(m.act):
            _swap(m, BinaryProjection)
        elif type(m) is BinaryMLP and _is_folded_bn(m.norm1) and _is_folded_bn(m.norm2) and _acts_ok(m.act1, m.act2):
            m._mean_weights = torch.full((m.ratio,), 1.0 / m.ratio)
            _swap(m, BinaryMLP)
        elif type(m) is MSGDCBlock and _msgdc_fusable(m):
            for d, conv in zip(m.mixer.dilations, m.mixer.convs, strict=True):
                conv.known_border = (int(d), 0)
            _swap(m, MSGDCBlock)
    for m in list(model.modules()):
        if type(m) is ShiftBranches and m.kernels and max((k - 1) // 2 for k in m.kernels) <= m.hw[1]:
            _swap(m, ShiftBranches)
            m.build()
        elif type(m) in (TimeEmbedding, _CachedTimeEmbedding):
            _swap(m, TimeEmbedding)
            m.__dict__["_cache"] = {}
        elif type(m) in (RealPatchMerging, _TokenPatchMerging) and _merging_fusable(m):
            _swap(m, RealPatchMerging)
            with torch.no_grad():  # (C_out, C, 2, 2) -> rows (i, j, c): the patch matrix's column order
                m._wm = m.conv.weight.detach().float().permute(2, 3, 1, 0).reshape(-1, m.conv.out_channels).clone()
        elif type(m) is TokenNorm and _is_folded_bn(m):
            _swap(m, TokenNorm)
            m._arrays = (m.norm.scale.numpy(), m.norm.shift.numpy())  # NumPy views (shared memory) for the C pass
        elif type(m) is RPReLU:
            _swap(m, RPReLU)
            m._views = (m.gamma.view(1, -1, 1, 1), m.zeta.view(1, -1, 1, 1))
            # float32 NumPy views of the parameters (shared memory: a later in-place load is seen) for the C pass
            m._arrays = tuple(p.detach().numpy() for p in (m.gamma, m.slope, m.zeta))
    if trunk:
        _fuse_trunks(model)
    for m in list(model.modules()):
        if trunk and decode and _decode_fusable(m):
            _swap(m, Localizer)
            m.kernel_decode = _KernelDecode(m)  # a submodule (cost and tap hooks see it); no parameters
        elif type(m) is _FusedLocalizer:  # decode=False (or no fusable trunk any more): the per-step runtime
            del m.kernel_decode
            m.__class__ = Localizer
    return model
