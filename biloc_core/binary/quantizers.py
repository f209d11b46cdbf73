"""Quantizers of the binary networks compared in BiLoc: activation and weight binarizers, RPReLU, and the
attention-matrix quantizers of BinaryViT (1 bit) and BHViT (2 bits as three binary planes).

Every quantizer states its forward formula, its pseudo-gradient (what backward returns) and its source.
Conventions: ``sign(0) = +1`` everywhere (``torch.sign(0)`` is 0, which a 1-bit value cannot hold); a binary
activation is a tensor of {-1, +1} values in the input's dtype.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.errors import ConfigError

try:  # one-pass C loops of the attention quantizers (built by setup.py); the torch forms below are the fallback
    from biloc_core.binary import _attnquant
except ImportError:  # pragma: no cover - a source tree without the built extension
    _attnquant = None

#: Weight binarizer modes accepted by :func:`binarize_weight` and the binary layers; "real" keeps the weight in full
#: precision (a layer with real weights and real inputs is an ordinary real layer: the full-precision twin of a
#: binary architecture, e.g. the ``bhvit-fp`` teacher).
WEIGHT_MODES: tuple[str, ...] = ("eq2", "ste", "centred", "real")

#: Input binarizers accepted by the binary layers: Eq. 1 with learnable alpha and beta, ReActNet's RSign
#: (learnable beta, alpha fixed to 1), "none" (the caller passes values that are already in {-1, +1}) and "real"
#: (the input stays real: no binarizer, for full-precision twins).
INPUT_BINARIZERS: tuple[str, ...] = ("eq1", "rsign", "none", "real")

#: The name of the full-precision choice in WEIGHT_MODES and INPUT_BINARIZERS.
REAL = "real"

#: Attention-matrix quantizers: none (real softmax probabilities), BinaryViT's 1 bit, BHViT's 2 bits.
ATTENTION_QUANTIZERS: tuple[str, ...] = ("none", "1bit", "2bit")

_ALPHA_EPS = 1e-4


def sign_pm1(x: torch.Tensor) -> torch.Tensor:
    """sign(x) with sign(0) = +1: a tensor of {-1, +1} in ``x``'s dtype, same shape. Not differentiable."""
    return (x >= 0).to(x.dtype).mul_(2).sub_(1)


def approx_sign_grad(u: torch.Tensor) -> torch.Tensor:
    """dsign/du of the ApproxSign pseudo-gradient: 2 + 2u on [-1, 0), 2 - 2u on [0, 1), 0 elsewhere.

    Source: ReActNet (liuzechun/ReActNet, ``reactnet.py``, written there as the derivative of the piecewise
    polynomial u^2 + 2u / -u^2 + 2u) = Bi-Real Net's ApproxSign; BiLoc Eq. 1.
    Computed as ``max(0, 2 - 2|u|)``, which equals the piecewise form everywhere (both pieces reach 0 at u = -1 and
    u = 1) in three elementwise passes instead of seven.
    """
    return u.abs().mul_(-2).add_(2).clamp_(min=0)


class ApproxSign(torch.autograd.Function):
    """Forward ``sign(u)`` with sign(0) = +1; backward ``grad * approx_sign_grad(u)`` (ApproxSign)."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, u: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(u)
        return sign_pm1(u)

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor) -> torch.Tensor:
        (u,) = ctx.saved_tensors
        return grad_out * approx_sign_grad(u)


def binarize_activation(a: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """BiLoc Eq. 1: ``A_b = sign(u)``, ``u = (A - beta) / alpha``, ApproxSign backward chained through u.

    Args:
        a: activations, any shape.
        alpha: positive scale broadcastable to ``a``.
        beta: threshold broadcastable to ``a``.

    Returns:
        {-1, +1} tensor of ``a``'s shape.

    Pseudo-gradient: ``dL/dA = dL/dA_b * g(u) / alpha`` with ``g`` = :func:`approx_sign_grad`,
    ``dL/dbeta = -sum dL/dA_b * g(u) / alpha`` and ``dL/dalpha = -sum dL/dA_b * g(u) * u / alpha``.
    Eq. 1 as printed in the paper omits the 1/alpha factor of dL/dA; the chain rule through u puts it back, and it
    is what lets alpha learn (alpha never changes the forward value, only the width of the gradient window
    [beta - alpha, beta + alpha)).
    """
    return ApproxSign.apply((a - beta) / alpha)


def _channel_shape(ndim: int, channels: int, channel_dim: int) -> list[int]:
    dim = channel_dim % ndim
    shape = [1] * ndim
    shape[dim] = channels
    return shape


class BinaryActivation(nn.Module):
    """Activation binarizer of BiLoc Eq. 1 with per-channel learnable alpha (> 0) and beta.

    Forward: ``sign((A - beta) / alpha)`` with sign(0) = +1 (equal to ``sign(A - beta)`` because alpha > 0).
    Pseudo-gradient: ApproxSign chained through u (see :func:`binarize_activation`), so A, alpha and beta all
    receive gradients.
    Positivity of alpha: the parameter ``alpha_raw`` is free and ``alpha = |alpha_raw| + 1e-4`` (the abs keeps the
    gradient's magnitude, the epsilon keeps the division finite); ``alpha_raw`` starts at ``alpha_init``.
    With ``learn_scale=False`` alpha is fixed to 1 and the module is ReActNet's RSign (learnable threshold, then
    sign with ApproxSign backward).

    Sources: BiLoc Eq. 1; ReActNet RSign (liuzechun/ReActNet, ``LearnableBias`` + ``BinaryActivation``).

    Args:
        channels: number of channels (size of dim ``channel_dim``).
        channel_dim: the channel axis of the inputs (-1 for tokens (B, N, C), 1 for images (B, C, H, W)).
        learn_scale: learn alpha (Eq. 1) or fix it to 1 (RSign).
        alpha_init: initial alpha.
    """

    def __init__(self, channels: int, channel_dim: int = -1, learn_scale: bool = True, alpha_init: float = 1.0):
        super().__init__()
        if channels < 1:
            raise ConfigError(f"BinaryActivation needs channels >= 1, found {channels}")
        if alpha_init <= 0:
            raise ConfigError(f"BinaryActivation needs alpha_init > 0, found {alpha_init}")
        self.channels = channels
        self.channel_dim = channel_dim
        self.learn_scale = learn_scale
        self.beta = nn.Parameter(torch.zeros(channels))
        if learn_scale:
            self.alpha_raw = nn.Parameter(torch.full((channels,), float(alpha_init)))
        else:
            self.register_parameter("alpha_raw", None)

    def alpha(self) -> torch.Tensor:
        """The positive scale, shape (channels,)."""
        if self.alpha_raw is None:
            return torch.ones_like(self.beta)
        return self.alpha_raw.abs() + _ALPHA_EPS

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        """a: any shape with ``channels`` entries along ``channel_dim`` -> {-1, +1} of the same shape."""
        if a.shape[self.channel_dim] != self.channels:
            raise ConfigError(
                f"BinaryActivation expects {self.channels} channels on dim {self.channel_dim}, "
                f"found input shape {tuple(a.shape)}"
            )
        shape = _channel_shape(a.dim(), self.channels, self.channel_dim)
        beta = self.beta.view(shape)
        if self.alpha_raw is None:
            return ApproxSign.apply(a - beta)
        return binarize_activation(a, self.alpha().view(shape), beta)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, channel_dim={self.channel_dim}, learn_scale={self.learn_scale}"


class RSign(BinaryActivation):
    """ReActNet's RSign: ``sign(x - beta)`` with per-channel learnable beta and ApproxSign backward.

    Forward: sign(x - beta), sign(0) = +1. Pseudo-gradient: dL/dx = dL/dy * g(x - beta), dL/dbeta = -sum of it.
    Source: ReActNet (liuzechun/ReActNet). Equal to :class:`BinaryActivation` with alpha fixed to 1.
    """

    def __init__(self, channels: int, channel_dim: int = -1):
        super().__init__(channels, channel_dim=channel_dim, learn_scale=False)


def make_input_binarizer(kind: str, channels: int, channel_dim: int) -> nn.Module:
    """The input binarizer named ``kind`` (one of :data:`INPUT_BINARIZERS`) for ``channels`` on ``channel_dim``.

    "eq1" -> :class:`BinaryActivation`, "rsign" -> :class:`RSign`, "none" -> ``nn.Identity`` (input already binary),
    "real" -> ``nn.Identity`` (the input stays real-valued).
    """
    if kind == "eq1":
        return BinaryActivation(channels, channel_dim=channel_dim)
    if kind == "rsign":
        return RSign(channels, channel_dim=channel_dim)
    if kind in ("none", REAL):
        return nn.Identity()
    raise ConfigError(f"input binarizer must be one of {INPUT_BINARIZERS}, found {kind!r}")


class LearnableBias(nn.Module):
    """``x + b`` with a per-channel learnable b (init 0). Source: ReActNet ``LearnableBias``.

    Args:
        channels: number of channels; channel_dim: their axis (-1 for tokens, 1 for images).
    """

    def __init__(self, channels: int, channel_dim: int = -1):
        super().__init__()
        self.channels = channels
        self.channel_dim = channel_dim
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.bias.view(_channel_shape(x.dim(), self.channels, self.channel_dim))


class RPReLU(nn.Module):
    """ReActNet's RPReLU: ``PReLU(x - gamma) + zeta`` with per-channel gamma, zeta (init 0) and PReLU slope (0.25).

    Forward: y = max(0, x - gamma) + slope * min(0, x - gamma) + zeta. Real-valued; exact gradients.
    Source: ReActNet; BinaryViT / BHViT ``RPReLU``.

    Args:
        channels: number of channels; channel_dim: their axis (-1 for tokens (B, N, C), 1 for (B, C, H, W)).
    """

    def __init__(self, channels: int, channel_dim: int = -1):
        super().__init__()
        self.channels = channels
        self.channel_dim = channel_dim
        self.gamma = nn.Parameter(torch.zeros(channels))
        self.zeta = nn.Parameter(torch.zeros(channels))
        self.slope = nn.Parameter(torch.full((channels,), 0.25))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = _channel_shape(x.dim(), self.channels, self.channel_dim)
        y = x - self.gamma.view(shape)
        # torch's fused PReLU (one pass forward and backward; bit-equal to the where() form, 2.4x faster on
        # (12k, 48) tokens) wants the channels on dim 1
        dim = self.channel_dim % x.dim()
        if dim == 1:
            y = F.prelu(y, self.slope)
        elif dim == x.dim() - 1:
            y = F.prelu(y.reshape(-1, self.channels), self.slope).reshape(y.shape)
        else:
            y = F.prelu(y.movedim(dim, 1), self.slope).movedim(1, dim)
        return y + self.zeta.view(shape)


class _SignWithScale(torch.autograd.Function):
    """Forward ``rho * sign(w)``; backward ``grad * [|w| <= 1] * (rho if scale_grad else 1)``; rho gets none."""

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx, w: torch.Tensor, rho: torch.Tensor, scale_grad: bool
    ) -> torch.Tensor:
        ctx.save_for_backward(w, rho)
        ctx.scale_grad = scale_grad
        return rho * sign_pm1(w)

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor):
        w, rho = ctx.saved_tensors
        grad = grad_out * (w.abs() <= 1).to(grad_out.dtype)
        if ctx.scale_grad:
            grad = grad * rho
        return grad, None, None


def weight_scale(w: torch.Tensor) -> torch.Tensor:
    """Per-output-channel ``rho = mean|W|`` over all dims but the first, shape (C_out, 1, ...) for broadcasting."""
    return w.detach().abs().mean(dim=tuple(range(1, w.dim())), keepdim=True)


def binarize_weight(w: torch.Tensor, mode: str = "ste") -> torch.Tensor:
    """Binarize a weight (C_out, ...) per output channel; ``mode`` in :data:`WEIGHT_MODES`.

    - "eq2" (BiLoc Eq. 2): forward ``W_b = rho * sign(W)``, ``rho = mean|W|`` per output channel;
      backward ``dL/dW = rho * dL/dW_b * mu``, ``mu = [|W| <= 1]``, rho treated as a constant.
    - "ste" (the ReActNet / BinaryViT / BHViT code): same forward; backward ``dL/dW = dL/dW_b * [|W| <= 1]``
      (scale detached, gradient through clamp(W, -1, 1), not multiplied by rho).
    - "centred" (BinaryViT / BHViT ``QuantizeLinear`` / ``QuantizeConv2d``): ``W' = W - rowmean(W)``; forward
      ``rho * sign(W')`` with ``rho = mean|W|`` taken BEFORE centring; backward ``g' = dL/dW_b * [|W'| <= 1]``
      through the centring: ``dL/dW = g' - rowmean(g')``.
    - "real": no binarization; ``w`` itself is returned (full-precision twin).

    Returns the binarized weight of ``w``'s shape (values ±rho per output channel).
    """
    if mode not in WEIGHT_MODES:
        raise ConfigError(f"weight mode must be one of {WEIGHT_MODES}, found {mode!r}")
    if mode == REAL:
        return w
    rho = weight_scale(w)
    if mode == "centred":
        w = w - w.mean(dim=tuple(range(1, w.dim())), keepdim=True)
    return _SignWithScale.apply(w, rho, mode == "eq2")


def _native_ok(*tensors: torch.Tensor) -> bool:
    """Whether the one-pass C quantizers (``biloc_core.binary._attnquant``) can take these tensors."""
    return _attnquant is not None and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


def _buffer(t: torch.Tensor) -> np.ndarray:
    """A C-contiguous NumPy view of a CPU tensor (a copy only where ``t`` is not contiguous)."""
    return t.detach().contiguous().numpy()


def bit_quant_forward_reference(a: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Torch form of :class:`BitAttentionQuantizer`'s forward (the C path's reference)."""
    return torch.round(a / alpha).clamp(0.0, 1.0) * alpha


def bit_quant_backward_reference(
    a: torch.Tensor, alpha: torch.Tensor, grad_out: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Torch form of :class:`BitAttentionQuantizer`'s backward: (dL/da, dL/dalpha)."""
    q = a / alpha
    big = (q > 1).to(grad_out.dtype)
    middle = ((q >= 0) & (q <= 1)).to(grad_out.dtype)
    grad_alpha = ((middle * (torch.round(q) - q) + big) * grad_out).sum().reshape(alpha.shape)
    return middle * grad_out, grad_alpha


class BitAttentionQuantizer(torch.autograd.Function):
    """BinaryViT's 1-bit attention quantizer (BiT): forward ``round(A / alpha).clamp(0, 1) * alpha``.

    Pseudo-gradient with q = A / alpha: ``dL/dA = dL/dy * [0 <= q <= 1]``;
    ``dL/dalpha = sum dL/dy * ([0 <= q <= 1] * (round(q) - q) + [q > 1])``.
    float32 CPU tensors go through one-pass C loops (``_attnquant.c``: forward bit-equal to the torch form,
    dL/dalpha summed in double); others through :func:`bit_quant_forward_reference` / ``..._backward_reference``.
    Source: Phuoc-Hoan-Le/BinaryViT ``transformer/utils_quant.py`` ``BiTBinaryQuantizer``.
    """

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, a: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(a, alpha)
        if not _native_ok(a, alpha):
            return bit_quant_forward_reference(a, alpha)
        out = torch.empty(a.shape, dtype=a.dtype)
        _attnquant.bit_forward(_buffer(a), float(alpha), out.numpy())
        return out

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor):
        a, alpha = ctx.saved_tensors
        if not _native_ok(a, alpha, grad_out):
            return bit_quant_backward_reference(a, alpha, grad_out)
        grad_a = torch.empty(a.shape, dtype=a.dtype)
        acc = _attnquant.bit_backward(_buffer(a), float(alpha), _buffer(grad_out), grad_a.numpy())
        return grad_a, torch.tensor(acc, dtype=alpha.dtype).reshape(alpha.shape)


class OneBitAttentionQuantizer(nn.Module):
    """BinaryViT's 1-bit attention-matrix quantizer as a module with a learnable scalar alpha (init 0.005).

    Forward: ``A_q = round(A / alpha).clamp(0, 1) * alpha`` = alpha * [A >= alpha / 2] (one binary {0, 1} plane).
    Pseudo-gradient: see :class:`BitAttentionQuantizer`. Source: Phuoc-Hoan-Le/BinaryViT.
    Input: attention probabilities (B, heads, N, M); output the same shape.
    """

    planes_count = 1

    def __init__(self, alpha_init: float = 0.005):
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))

    def _alpha(self) -> torch.Tensor:
        return self.alpha.abs().clamp_min(1e-8)

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        return BitAttentionQuantizer.apply(a, self._alpha())

    @torch.no_grad()
    def levels(self, a: torch.Tensor) -> torch.Tensor:
        """Integer levels q in {0, 1}, shape of ``a`` (float dtype)."""
        return torch.round(a / self._alpha()).clamp(0.0, 1.0)

    @torch.no_grad()
    def planes(self, a: torch.Tensor) -> torch.Tensor:
        """The binary {0, 1} plane [q >= 1], shape (1, *a.shape); ``alpha * planes.sum(0)`` is the output."""
        return (self.levels(a) >= 1).to(a.dtype).unsqueeze(0)

    @torch.no_grad()
    def scale(self) -> torch.Tensor:
        """Output scale per level: scalar alpha."""
        return self._alpha()


def _grad_scale(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Forward x; backward grad * scale (LSQ's gradient scaling)."""
    y = x * scale
    return (x - y).detach() + y


def _round_pass(x: torch.Tensor) -> torch.Tensor:
    """Forward round(x); backward identity (straight-through)."""
    return (torch.round(x) - x).detach() + x


def two_bit_quant_reference(a: torch.Tensor, alpha: torch.Tensor, zp: torch.Tensor) -> torch.Tensor:
    """Torch (autograd) form of the 2-bit quantizer: ``clamp(round_ste(3 a / alpha_h + zp_h), 0, 3) * alpha_h``.

    a: (B, heads, N, M); alpha, zp: (heads,). The reference of :class:`_TwoBitQuant` and its fallback.
    """
    alpha, zp = alpha.view(1, -1, 1, 1), zp.view(1, -1, 1, 1)
    q = _round_pass(3 * a / alpha + zp).clamp(0, TwoBitAttentionQuantizer.levels_max)
    return q * alpha


class _TwoBitQuant(torch.autograd.Function):
    """:func:`two_bit_quant_reference` as one-pass C loops (float32 CPU; forward bit-equal, gradients to rounding).

    Backward with x = 3 a, r = round(x / alpha_h + zp_h), in = [0 <= r <= 3], c = clamp(r, 0, 3):
    ``dL/da = 3 g in``, ``dL/dalpha_h = sum g (c - in x / alpha_h)``, ``dL/dzp_h = sum g alpha_h in``.
    """

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx, a: torch.Tensor, alpha: torch.Tensor, zp: torch.Tensor
    ) -> torch.Tensor:
        ctx.save_for_backward(a, alpha, zp)
        heads, inner = a.shape[1], a.shape[2] * a.shape[3]
        out = torch.empty(a.shape, dtype=a.dtype)
        _attnquant.two_forward(_buffer(a), heads, inner, _buffer(alpha), _buffer(zp), out.numpy())
        return out

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad_out: torch.Tensor):
        a, alpha, zp = ctx.saved_tensors
        heads, inner = a.shape[1], a.shape[2] * a.shape[3]
        grad_a = torch.empty(a.shape, dtype=a.dtype)
        grad_alpha = np.zeros(heads, dtype=np.float64)
        grad_zp = np.zeros(heads, dtype=np.float64)
        _attnquant.two_backward(
            _buffer(a),
            heads,
            inner,
            _buffer(alpha),
            _buffer(zp),
            _buffer(grad_out),
            grad_a.numpy(),
            grad_alpha,
            grad_zp,
        )
        return grad_a, torch.from_numpy(grad_alpha).to(alpha.dtype), torch.from_numpy(grad_zp).to(zp.dtype)


class TwoBitAttentionQuantizer(nn.Module):
    """BHViT's 2-bit attention-matrix quantizer: a sum of three binary {0, 1} matrices.

    Forward (x = 3A, A the softmax probabilities (B, heads, N, M)):
        ``q = clamp(round(x / alpha_h + zp_h), 0, 3)``, output ``q * alpha_h``, per head h;
        ``q = [q >= 1] + [q >= 2] + [q >= 3]`` (three binary matrices, see :meth:`planes`).
    Pseudo-gradient (LSQ-style): round is straight-through and the clamp acts on the rounded value, so with
    ``v = x / alpha + zp`` the gradient passes where ``0 <= round(v) <= 3``: there ``dy/dx = 1``,
    ``dy/dalpha = q - x / alpha``, ``dy/dzp = alpha``; elsewhere ``dy/dx = dy/dzp = 0``, ``dy/dalpha = q``.
    alpha and zp receive their gradients multiplied by ``g = heads / sqrt(numel(x) * 3)``.
    Initialisation on the first training batch: ``alpha_h = 2 mean|x_h| / sqrt(3)`` (mean over batch and both
    matrix dims), ``zp_h = 0.9 zp_h + 0.1 min(x_h)`` (zp starts at 0, so 0.1 min(x_h)).
    Positivity: alpha is clamped to >= 1e-5 in the forward pass (the BHViT code asserts it instead).
    Source: IMRL/BHViT ``transformer/utils_quant.py`` ``BinaryActivation_Attention(num_head, 3)`` applied to
    ``attention_probs * 3``.

    Args:
        num_heads: number of heads (size of dim 1 of the input).
    """

    planes_count = 3
    levels_max = 3

    def __init__(self, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.alpha = nn.Parameter(torch.ones(num_heads))
        self.zero_point = nn.Parameter(torch.zeros(num_heads))
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool))

    def _check(self, a: torch.Tensor) -> None:
        if a.dim() != 4 or a.shape[1] != self.num_heads:
            raise ConfigError(
                f"TwoBitAttentionQuantizer expects (B, {self.num_heads}, N, M) probabilities, "
                f"found shape {tuple(a.shape)}"
            )

    @torch.no_grad()
    def _maybe_init(self, x: torch.Tensor) -> None:
        if self.training and not bool(self.initialized):
            q_p = float(self.levels_max)
            self.alpha.copy_(2 * x.abs().mean(dim=(0, 2, 3)) / math.sqrt(q_p))
            self.zero_point.copy_(0.9 * self.zero_point + 0.1 * x.amin(dim=(0, 2, 3)))
            self.initialized.fill_(True)

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        """a: (B, heads, N, M) probabilities -> quantized (B, heads, N, M) values ``q * alpha``."""
        self._check(a)
        if self.training and not bool(self.initialized):
            self._maybe_init(3 * a)
        g = self.num_heads / math.sqrt(a.numel() * self.levels_max)
        alpha = _grad_scale(self.alpha, g).clamp_min(1e-5)
        zp = _grad_scale(self.zero_point, g)
        if _native_ok(a, alpha, zp):
            return _TwoBitQuant.apply(a, alpha, zp)
        return two_bit_quant_reference(a, alpha, zp)

    @torch.no_grad()
    def levels(self, a: torch.Tensor) -> torch.Tensor:
        """Integer levels q in {0, 1, 2, 3} (float dtype), shape of ``a``."""
        self._check(a)
        alpha = self.alpha.clamp_min(1e-5).view(1, -1, 1, 1)
        return torch.round(3 * a / alpha + self.zero_point.view(1, -1, 1, 1)).clamp(0, self.levels_max)

    @torch.no_grad()
    def planes(self, a: torch.Tensor) -> torch.Tensor:
        """Three binary {0, 1} planes ``[q >= 1], [q >= 2], [q >= 3]``, shape (3, *a.shape); they sum to q."""
        q = self.levels(a)
        return torch.stack([(q >= k).to(a.dtype) for k in range(1, self.levels_max + 1)])

    @torch.no_grad()
    def scale(self) -> torch.Tensor:
        """Output scale per level, shape (1, heads, 1, 1)."""
        return self.alpha.clamp_min(1e-5).view(1, -1, 1, 1)


def make_attention_quantizer(kind: str, num_heads: int) -> nn.Module | None:
    """The attention-matrix quantizer named ``kind`` (:data:`ATTENTION_QUANTIZERS`); None for "none"."""
    if kind == "none":
        return None
    if kind == "1bit":
        return OneBitAttentionQuantizer()
    if kind == "2bit":
        return TwoBitAttentionQuantizer(num_heads)
    raise ConfigError(f"attention quantizer must be one of {ATTENTION_QUANTIZERS}, found {kind!r}")
