"""Kernel-backed stand-ins for the binary layers: the same function, computed by the packed C kernels.

Each module keeps only what inference needs, as buffers (so a state dict / safetensors file holds them): the packed
sign bits of the binary weight (``uint64`` words stored as ``int64``, panel layout of :mod:`biloc_core.kernels`),
the per-output-channel weight scale ``rho`` (BiLoc Eq. 2), the real bias and the input binarizer's threshold
``beta`` (Eq. 1: ``sign((x - beta) / alpha) = sign(x - beta)`` because alpha > 0). The real-valued parts of the
network (norms, RPReLU, softmax, shortcuts, stem, head) stay the torch modules they were; the runtime fusion of
:mod:`biloc_core.deploy.fused` then swaps some of them for leaner forms (same buffers, same function).

Exactness: the binary dot products are exact integers in both the training model (a float matmul of +-1 and +-rho)
and here, so outputs differ only by float rounding of the scale (``fl(acc * rho)`` vs a float sum of +-rho terms).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from biloc_core import kernels as K
from biloc_core.binary.layers import BinaryConv2d, BinaryLinear, BinaryMatmul
from biloc_core.binary.quantizers import BinaryActivation, weight_scale
from biloc_core.errors import ConfigError


def _u64(t: torch.Tensor) -> np.ndarray:
    """An int64 tensor's storage seen as uint64 words (no copy)."""
    return t.detach().cpu().numpy().view(np.uint64)


def _i64(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.uint64).view(np.int64).copy())


def _f32(t: torch.Tensor | None) -> np.ndarray | None:
    return None if t is None else np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)


def _input_offset(binarizer: nn.Module) -> torch.Tensor | None:
    """beta of an Eq. 1 / RSign binarizer (bit = x - beta < 0); None for an identity (input already +-1)."""
    if isinstance(binarizer, BinaryActivation):
        return binarizer.beta.detach().clone().float()
    if isinstance(binarizer, nn.Identity):
        return None
    raise ConfigError(f"deploy: unsupported input binarizer {type(binarizer).__name__}")


class KernelLinear(nn.Module):
    """A :class:`~biloc_core.binary.layers.BinaryLinear` run by the kernels: (..., K) float -> (..., N) float32.

    ``y = fl(fl((sign(x - beta) . sign(W_b)) * rho) + b)`` per output channel. Without an input binarizer (the
    training layer's ``input_binarizer="none"``) the input must already be +-1, as that layer requires: a 0 would
    be packed as +1.
    """

    binary = True
    kernel = True

    def __init__(self, in_features: int, out_features: int, has_bias: bool, has_offset: bool, threads: int = 1):
        super().__init__()
        self.in_features, self.out_features, self.threads = int(in_features), int(out_features), int(threads)
        n_words = (out_features + 7) // 8 * K.words(in_features) * 8
        self.register_buffer("panels", torch.zeros(n_words, dtype=torch.int64))
        self.register_buffer("scale", torch.zeros(out_features))
        self.register_buffer("bias", torch.zeros(out_features) if has_bias else None)
        self.register_buffer("offset", torch.zeros(in_features) if has_offset else None)
        self._plan: K.LinearPlan | None = None

    @classmethod
    def from_module(cls, m: BinaryLinear, threads: int = 1) -> KernelLinear:
        offset = _input_offset(m.binarize_input)
        out = cls(m.in_features, m.out_features, m.bias is not None, offset is not None, threads)
        with torch.no_grad():
            packed = K.pack_weights(m.binary_weight().detach().cpu().float().numpy())
            out.panels.copy_(_i64(packed.panels))
            out.scale.copy_(weight_scale(m.weight).reshape(-1))
            if m.bias is not None:
                out.bias.copy_(m.bias.detach())
            if offset is not None:
                out.offset.copy_(offset)
        return out

    def _load_from_state_dict(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        self._plan = None  # new buffers: rebuild the plan at the next call
        super()._load_from_state_dict(*args, **kwargs)

    def plan(self) -> K.LinearPlan:
        if self._plan is None:
            w = K.PackedMatrix(panels=_u64(self.panels), n=self.out_features, k=self.in_features)
            self._plan = K.LinearPlan(
                w, scale=_f32(self.scale), bias=_f32(self.bias), offset=_f32(self.offset), threads=self.threads
            )
        return self._plan

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype != torch.float32:
            x = x.float()
        x2 = x.reshape(-1, self.in_features)
        if not x2.is_contiguous():
            x2 = x2.contiguous()
        plan = self._plan if self._plan is not None else self.plan()
        y = torch.from_numpy(plan.run_f32(x2.detach().numpy()))
        return y.view(*x.shape[:-1], self.out_features)

    @staticmethod
    def macs(x_shape: torch.Size, n: int) -> int:
        return int(np.prod(x_shape[:-1])) * int(x_shape[-1]) * int(n)


class KernelConv2d(nn.Module):
    """A :class:`~biloc_core.binary.layers.BinaryConv2d` run by the kernels: (B, C, H, W) -> (B, Cout, OH, OW).

    Zero padding (padded taps contribute 0, as the training model's conv of the binarized input). An input that is a
    channels-last buffer seen as NCHW is read in place (the kernels' NHWC layout); the result is a channels-last
    buffer returned as an NCHW view.
    """

    binary = True
    kernel = True

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: tuple[int, int],
        stride: tuple[int, int],
        padding: tuple[int, int],
        dilation: tuple[int, int],
        groups: int,
        has_bias: bool,
        has_offset: bool,
        threads: int = 1,
    ):
        super().__init__()
        self.in_channels, self.out_channels, self.groups = int(in_channels), int(out_channels), int(groups)
        self.kernel_size, self.stride = tuple(kernel_size), tuple(stride)
        self.padding, self.dilation = tuple(padding), tuple(dilation)
        self.threads = int(threads)
        cin_g, kh, kw = in_channels // groups, kernel_size[0], kernel_size[1]
        n_words = groups * ((out_channels // groups + 7) // 8) * K.words(kh * kw * cin_g) * 8
        self.register_buffer("words", torch.zeros(n_words, dtype=torch.int64))
        self.register_buffer("scale", torch.zeros(out_channels))
        self.register_buffer("bias", torch.zeros(out_channels) if has_bias else None)
        self.register_buffer("offset", torch.zeros(in_channels) if has_offset else None)
        #: (rows, cols) of the zero border that the training model pads around this conv's already-binary input and
        #: that the deploy caller leaves out (runtime only, set by :func:`~biloc_core.deploy.fused.fuse_runtime`):
        #: the kernels add it as zero padding; the input is not scanned for zeros
        self.known_border: tuple[int, int] | None = None

    @staticmethod
    def _explicit_padding(m: nn.Conv2d) -> tuple[int, int]:
        if m.padding_mode != "zeros":
            raise ConfigError(f"deploy: conv padding_mode must be 'zeros', found {m.padding_mode!r}")
        if isinstance(m.padding, str):
            pads = m._reversed_padding_repeated_twice  # (w_left, w_right, h_top, h_bottom)
            if pads[0] != pads[1] or pads[2] != pads[3]:
                raise ConfigError(f"deploy: asymmetric 'same' padding {pads} is not supported")
            return int(pads[2]), int(pads[0])
        return int(m.padding[0]), int(m.padding[1])

    @classmethod
    def from_module(cls, m: BinaryConv2d, threads: int = 1) -> KernelConv2d:
        offset = _input_offset(m.binarize_input)
        out = cls(
            m.in_channels, m.out_channels, m.kernel_size, m.stride, cls._explicit_padding(m), m.dilation, m.groups,
            m.bias is not None, offset is not None, threads,
        )  # fmt: skip
        with torch.no_grad():
            packed = K.pack_conv_weights(m.binary_weight().detach().cpu().float().numpy(), m.groups)
            out.words.copy_(_i64(packed.words))
            out.scale.copy_(weight_scale(m.weight).reshape(-1))
            if m.bias is not None:
                out.bias.copy_(m.bias.detach())
            if offset is not None:
                out.offset.copy_(offset)
        return out

    @staticmethod
    def _strip_zero_border(x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        """An input that is ALREADY binary (+-1) but was zero-padded outside the conv (BHViT's MSGDC pads before
        its dilated convs): crop the zero frame and return it as the conv's own zero padding (rows, cols).

        A zero there is a padded tap, which contributes 0; the kernels' zero padding does exactly that, whereas a
        packed 0 would read as +1. Any other zero (a ternary input) is refused.
        """
        z = (x == 0).flatten(0, 1).all(dim=0)  # (H, W): pixels zero in every image and channel
        if not bool(z.any()):
            return x, (0, 0)

        def lead(v: torch.Tensor) -> int:
            return int(torch.cumprod(v.to(torch.int32), 0).sum())

        rows, cols = z.all(dim=1), z.all(dim=0)
        top, bottom, left, right = lead(rows), lead(rows.flip(0)), lead(cols), lead(cols.flip(0))
        h, w = z.shape
        inner = x[..., top : h - bottom, left : w - right]
        if top != bottom or left != right or inner.numel() == 0 or bool((inner == 0).any()):
            raise ConfigError(
                "deploy: a binary conv input with zeros other than a symmetric zero border "
                f"(border rows {top}/{bottom}, cols {left}/{right}) cannot be packed as +-1 bits"
            )
        return inner, (top, left)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        kh, kw = self.kernel_size
        pad = self.padding
        if self.offset is None and self.known_border is not None:  # the caller left the zero border to us
            pad = (pad[0] + self.known_border[0], pad[1] + self.known_border[1])
        elif self.offset is None:  # input already +-1: an outside zero padding becomes the kernels' padding
            x, extra = self._strip_zero_border(x)
            pad = (pad[0] + extra[0], pad[1] + extra[1])
        packed = K.PackedConv(
            words=_u64(self.words), cout=self.out_channels, cin_g=self.in_channels // self.groups, kh=kh, kw=kw,
            groups=self.groups,
        )  # fmt: skip
        x = x.detach().float()
        nhwc = x.permute(0, 2, 3, 1)
        if nhwc.is_contiguous():  # a channels-last buffer: the kernels' fast layout, read in place
            arr, layout = nhwc.numpy(), "nhwc"
        else:
            arr, layout = x.contiguous().numpy(), "nchw"
        y = K.binary_conv2d(
            arr, packed, stride=self.stride, padding=pad, dilation=self.dilation, layout=layout,
            offset=_f32(self.offset), scale=_f32(self.scale), bias=_f32(self.bias), threads=self.threads,
        )  # fmt: skip
        return torch.from_numpy(y).permute(0, 3, 1, 2)


class KernelQK(nn.Module):
    """Binary Q K^T (the ``qk_matmul`` of binary attention): a (..., N, d) and b (..., d, M) of +-1 -> (..., N, M)."""

    binary = True
    kernel = True
    planes = 1

    def __init__(self, threads: int = 1):
        super().__init__()
        self.threads = int(threads)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        n, d, m = a.shape[-2], a.shape[-1], b.shape[-1]
        bt = b.detach().float().transpose(-1, -2)
        if a.shape[:-2] == b.shape[:-2]:  # the common case: no broadcasting
            batch = a.shape[:-2]
            q = a.detach().float().reshape(-1, n, d).contiguous().numpy()
            k = bt.reshape(-1, m, d).contiguous().numpy()
        else:
            batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
            q = a.detach().float().expand(*batch, n, d).reshape(-1, n, d).contiguous().numpy()
            k = bt.expand(*batch, m, d).reshape(-1, m, d).contiguous().numpy()
        out = K.qk(q, k, threads=self.threads)
        return torch.from_numpy(out).float().view(*batch, n, m)


class KernelAV(nn.Module):
    """Quantised attention times binary values (the ``av_matmul``): a = levels * scale, b (..., M, d) of +-1.

    The levels are recovered exactly as ``round(a / scale)`` with the attention quantizer's own scale (a bound
    method, not a registered submodule: the quantizer stays where the model has it), multiplied by sign(b) in the
    AND-popcount kernel and scaled back: ``scale * (levels @ sign(b))``.
    """

    binary = True
    kernel = True

    def __init__(self, planes: int, scale_fn: Callable[[], torch.Tensor], threads: int = 1):
        super().__init__()
        self.planes, self.threads = int(planes), int(threads)
        self.scale_fn = scale_fn
        #: runtime only (set by :func:`~biloc_core.deploy.fused.fuse_runtime`): ``a`` holds the integer levels
        #: themselves (the quantizer's ``levels``), not ``levels * scale``
        self.levels_input = False

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        scale = self.scale_fn().detach().float()
        if self.levels_input:
            levels = a.detach().float()
        else:
            levels = torch.round(a.detach().float() / scale).clamp_(0, self.planes)
        n, m, d = levels.shape[-2], levels.shape[-1], b.shape[-1]
        if levels.shape[:-2] == b.shape[:-2]:
            batch = levels.shape[:-2]
            lv = levels.reshape(-1, n, m).contiguous().numpy()
            v = b.detach().float().reshape(-1, m, d).contiguous().numpy()
        else:
            batch = torch.broadcast_shapes(levels.shape[:-2], b.shape[:-2])
            lv = levels.expand(*batch, n, m).reshape(-1, n, m).contiguous().numpy()
            v = b.detach().float().expand(*batch, m, d).reshape(-1, m, d).contiguous().numpy()
        out = torch.from_numpy(K.attn_v(lv, v, self.planes, threads=self.threads)).float().view(*batch, n, d)
        return out * scale


class FoldedBatchNorm(nn.Module):
    """An eval-mode BatchNorm folded into one per-channel affine: ``y = x * scale + shift`` on dim 1.

    ``scale = gamma / sqrt(running_var + eps)``, ``shift = beta - running_mean * scale``: the same function as
    ``F.batch_norm`` in eval mode up to float rounding, with two vectors stored instead of four plus a counter.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.register_buffer("scale", torch.ones(channels))
        self.register_buffer("shift", torch.zeros(channels))

    @classmethod
    def from_module(cls, bn: nn.modules.batchnorm._BatchNorm) -> FoldedBatchNorm:
        if bn.running_mean is None or bn.running_var is None:
            raise ConfigError("deploy: a BatchNorm without running statistics cannot be folded")
        out = cls(bn.num_features)
        with torch.no_grad():
            scale = torch.rsqrt(bn.running_var.float() + bn.eps)
            if bn.weight is not None:
                scale = scale * bn.weight.float()
            shift = -bn.running_mean.float() * scale
            if bn.bias is not None:
                shift = shift + bn.bias.float()
            out.scale.copy_(scale)
            out.shift.copy_(shift)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = [1] * x.dim()
        shape[1] = -1
        return x * self.scale.view(shape) + self.shift.view(shape)


def fold_batchnorms(model: nn.Module, *, empty: bool = False) -> nn.Module:
    """Replaces every BatchNorm of ``model`` in place by its :class:`FoldedBatchNorm` (eval-mode statistics)."""
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.modules.batchnorm._BatchNorm):
                setattr(
                    parent, name, FoldedBatchNorm(child.num_features) if empty else FoldedBatchNorm.from_module(child)
                )
    return model


def _av_quantizer(parent: nn.Module) -> nn.Module:
    q = getattr(parent, "attn_quantizer", None)
    if q is None or not hasattr(q, "scale"):
        raise ConfigError(f"deploy: a binary av_matmul needs its attention quantizer, found {type(q).__name__}")
    return q


def convert_binary_layers(model: nn.Module, threads: int = 1, *, empty: bool = False) -> nn.Module:
    """Replaces every binary layer of ``model`` in place by its kernel-backed module and returns the model.

    ``empty=True`` builds the kernel modules with zero buffers of the right shapes (to load a deploy file into);
    otherwise they are packed from the trained weights. Raises ConfigError for a binary module it cannot run.
    """
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            new: nn.Module | None = None
            if isinstance(child, (BinaryLinear, BinaryConv2d)) and not child.binary:
                continue  # a full-precision twin's layer (weight_mode / input "real") runs as the torch layer it is
            if isinstance(child, BinaryLinear):
                offset = _input_offset(child.binarize_input)
                new = (
                    KernelLinear(
                        child.in_features, child.out_features, child.bias is not None, offset is not None, threads
                    )
                    if empty
                    else KernelLinear.from_module(child, threads)
                )
            elif isinstance(child, BinaryConv2d):
                offset = _input_offset(child.binarize_input)
                new = (
                    KernelConv2d(
                        child.in_channels,
                        child.out_channels,
                        child.kernel_size,
                        child.stride,
                        KernelConv2d._explicit_padding(child),
                        child.dilation,
                        child.groups,
                        child.bias is not None,
                        offset is not None,
                        threads,
                    )  # fmt: skip
                    if empty
                    else KernelConv2d.from_module(child, threads)
                )
            elif isinstance(child, BinaryMatmul):
                if name == "qk_matmul":
                    new = KernelQK(threads)
                elif name == "av_matmul":
                    new = KernelAV(child.planes, _av_quantizer(parent).scale, threads)
                else:
                    raise ConfigError(f"deploy: no kernel for the binary product {name!r} of {type(parent).__name__}")
            elif getattr(child, "binary", False) and not getattr(child, "kernel", False):
                raise ConfigError(f"deploy: no kernel for binary module {name!r} ({type(child).__name__})")
            if new is not None:
                setattr(parent, name, new)
    return model
