"""Runtime fusion of the deploy model: fewer, larger ops around the C kernels, the same function.

:func:`fuse_runtime` rewrites a deploy runtime in memory (after :func:`~biloc_core.deploy.layers.convert_binary_layers`
and :func:`~biloc_core.deploy.layers.fold_batchnorms`, once the weights are in place). It changes no parameter or
buffer, so the state dict and the file format stay what they were, and every kernel module is still called as a
module (cost hooks and decision hooks see every binary layer). Module classes are swapped for subclasses with a
leaner ``forward``; what they do:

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
- BHViT's MSGDC block runs on channel-last tokens end to end: the shared sign binarizer is one ``where``, the
  circular azimuth padding one concatenation, the elevation zero padding the conv kernel's own (``known_border``),
  the convs read the channels-last buffer in place (the kernels' NHWC layout); the MLP's group means are a GEMV.
Dropout is skipped (the deploy runtime is eval-only).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core import kernels as K
from biloc_core.binary.attention import BinaryMLP, BinaryProjection, BinarySelfAttention
from biloc_core.binary.layers import TokenNorm
from biloc_core.binary.quantizers import BinaryActivation, RPReLU
from biloc_core.deploy.layers import FoldedBatchNorm, KernelAV, KernelConv2d, KernelLinear, KernelQK
from biloc_core.models.bhvit import MSGDC, MSGDCBlock, ShiftBranches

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


def _acts_ok(*acts: nn.Module) -> bool:
    return all(type(a) in (RPReLU, _FastRPReLU) for a in acts)


def fuse_runtime(model: nn.Module) -> nn.Module:
    """Applies the runtime fusions of the module docstring to ``model`` in place and returns it. Idempotent."""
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
                getattr(m, nm).__class__ = _KernelThreshold
            m.av_matmul.levels_input = True
            m.__class__ = _FusedSelfAttention
        elif type(m) is BinaryProjection and _is_folded_bn(m.norm) and _acts_ok(m.act):
            m.__class__ = _FusedProjection
        elif type(m) is BinaryMLP and _is_folded_bn(m.norm1) and _is_folded_bn(m.norm2) and _acts_ok(m.act1, m.act2):
            m._mean_weights = torch.full((m.ratio,), 1.0 / m.ratio)
            m.__class__ = _FusedMLP
        elif type(m) is MSGDCBlock and _msgdc_fusable(m):
            for d, conv in zip(m.mixer.dilations, m.mixer.convs, strict=True):
                conv.known_border = (int(d), 0)
            m.__class__ = _FusedMSGDCBlock
    for m in list(model.modules()):
        if type(m) is ShiftBranches and m.kernels and max((k - 1) // 2 for k in m.kernels) <= m.hw[1]:
            m.__class__ = _DepthwiseShifts
            m.build()
        elif type(m) is TokenNorm and _is_folded_bn(m):
            m.__class__ = _ChannelLastAffine
            m._arrays = (m.norm.scale.numpy(), m.norm.shift.numpy())  # NumPy views (shared memory) for the C pass
        elif type(m) is RPReLU:
            m.__class__ = _FastRPReLU
            m._views = (m.gamma.view(1, -1, 1, 1), m.zeta.view(1, -1, 1, 1))
            # float32 NumPy views of the parameters (shared memory: a later in-place load is seen) for the C pass
            m._arrays = tuple(p.detach().numpy() for p in (m.gamma, m.slope, m.zeta))
    return model
