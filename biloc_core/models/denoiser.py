"""The PoseDiffusion / DiffLoc denoiser over the three frame tokens of a window; it predicts the noise.

Per frame (DiffLoc ``models/denoiser.py``, PoseDiffusion ``util/embedding.py``):

    [HarmonicEmbedding(x_t) (6 * 2 * F + 6 = 126 for F = 10), TimeEmbedding(t) (sinusoid 256 -> Linear 128 -> SiLU
     -> Linear 128), frame feature z (D), pivot flag (1: 1 on frame 0 of the window, as DiffLoc sets it)]
    -> Linear(126 + 128 + D + 1 -> d_model)   (639 -> 512 for D = 384)
    -> 8 encoder layers (d_model 512, 4 heads, FFN 1024, dropout 0.1, norm_first, ReLU)
    -> head Linear(512 -> 128), LayerNorm, ReLU, Linear(128 -> 6)

``binary=False`` (the teacher): real layers with the same structure and parameter count as
``torch.nn.TransformerEncoderLayer(norm_first=True)``. ``binary=True`` (the students): every encoder layer is the
fully binary layer of ``biloc_core.binary`` (binary linear layers and binary attention), while the input projection
of the [pose, time, feature, flag] vector and the output head stay real, as BNNs keep their first and last layers
(the sign of a harmonic embedding would erase the pose). The time embedding MLP is real as well.

Feature standardisation: the feature enters as (z - feature_mean) * feature_inv_std, two (D,) constant buffers
(identity by default; not parameters). Training sets them from the training frames' feature statistics
(``train.feature_standardisation``): a fresh encoder's frame tokens differ little between frames (per-channel std
~0.05 against a mean magnitude ~0.3), so without it the decoder learns the pose prior from x_t and ignores the
feature, and the encoder gets no place signal (docs/training.md). :meth:`PoseDenoiser.fold_feature_standardisation`
folds them into ``input_proj`` (the deploy runtime does, so its kernels see the plain architecture).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.binary.attention import BinaryTransformerEncoderLayer
from biloc_core.binary.options import OPTION_NAMES, split_options
from biloc_core.errors import ConfigError
from biloc_core.geometry import POSE_DIM
from biloc_core.models.ops import Matmul


class HarmonicEmbedding(nn.Module):
    """x (..., C) -> (..., C * 2F + C): [sin(x f_k), cos(x f_k)] for f_k = 2^k, k < F, then x (pytorch3d's layout)."""

    def __init__(self, n_freqs: int = 10) -> None:
        super().__init__()
        self.n_freqs = n_freqs
        self.register_buffer("freqs", 2.0 ** torch.arange(n_freqs, dtype=torch.float32), persistent=False)

    def out_dim(self, in_dim: int) -> int:
        return in_dim * (2 * self.n_freqs + 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = (x[..., None] * self.freqs).flatten(-2)  # (..., C * F), channel-major
        return torch.cat([e.sin(), e.cos(), x], dim=-1)


class TimeEmbedding(nn.Module):
    """Integer timesteps (M,) -> (M, out): [cos(t w_i), sin(t w_i)], w_i = 10000^(-i / half), then a 2-layer MLP."""

    def __init__(self, dim: int = 256, out_dim: int = 128, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim % 2:
            raise ConfigError(f"time embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)
        self.fc1 = nn.Linear(dim, out_dim)
        self.fc2 = nn.Linear(out_dim, out_dim)
        self.out_dim = out_dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = t.float()[:, None] * self.freqs[None]
        return self.fc2(F.silu(self.fc1(torch.cat([args.cos(), args.sin()], dim=-1))))


class RealEncoderLayer(nn.Module):
    """Pre-norm transformer encoder layer, ReLU FFN (torch's TransformerEncoderLayer with norm_first=True).

    x = x + drop(MHA(LN1 x)); x = x + drop(W2 drop(relu(W1 LN2 x))). (B, N, d) -> (B, N, d).
    Attention products are :class:`Matmul` modules so cost counting sees them.
    """

    def __init__(self, d_model: int, heads: int, ffn_dim: int, dropout: float = 0.1) -> None:
        super().__init__()
        if d_model % heads:
            raise ConfigError(f"d_model {d_model} is not divisible by {heads} heads")
        self.heads = heads
        self.norm1 = nn.LayerNorm(d_model)
        self.in_proj = nn.Linear(d_model, 3 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.qk = Matmul()
        self.av = Matmul()
        self.norm2 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, ffn_dim)
        self.linear2 = nn.Linear(ffn_dim, d_model)
        self.dropout = nn.Dropout(dropout)

    def _attention(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        h = self.heads
        q, k, v = self.in_proj(x).reshape(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)
        attn = self.qk(q * (d // h) ** -0.5, k.transpose(-2, -1)).softmax(dim=-1)
        attn = self.dropout(attn)
        return self.out_proj(self.av(attn, v).transpose(1, 2).reshape(b, n, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.dropout(self._attention(self.norm1(x)))
        return x + self.dropout(self.linear2(self.dropout(F.relu(self.linear1(self.norm2(x))))))


#: The keys of a binary decoder's ``binary_options`` besides the binary options themselves
#: (:data:`~biloc_core.binary.options.OPTION_NAMES`: BatchNorm on tokens, foldable into the packed kernels' output
#: transform, BinaryViT's 1-bit attention matrix, the unscaled STE of the BNN codebases, Eq. 1 activation
#: binarizers by default): the LayerScale init of both branches (None, the default: no LayerScale).
DECODER_LAYER_KEYS: tuple[str, ...] = ("layerscale_init",)


def make_binary_layer(d_model: int, heads: int, ffn_dim: int, dropout: float, **options: object) -> nn.Module:
    """A fully binary encoder layer (binary linear layers and binary attention; norms, softmax, shortcuts real).

    ``options``: the decoder's flat ``binary_options`` (:class:`~biloc_core.binary.options.BinaryOptions` fields
    over its defaults, and :data:`DECODER_LAYER_KEYS`)."""
    binary, rest = split_options(options)
    unknown = set(rest) - set(DECODER_LAYER_KEYS)
    if unknown:
        known = sorted((*OPTION_NAMES, *DECODER_LAYER_KEYS))
        raise ConfigError(f"unknown binary decoder options {sorted(unknown)}; known: {known}")
    return BinaryTransformerEncoderLayer(
        d_model, heads, ffn_dim, binary, layerscale_init=rest.get("layerscale_init"), dropout=dropout
    )


class PoseDenoiser(nn.Module):
    """eps_hat = f(x_t (M, N, 6), t (M,), z (M, N, D)) -> (M, N, 6); N = 3 frames of a window, frame 0 the pivot."""

    def __init__(
        self,
        feature_dim: int,
        d_model: int = 512,
        layers: int = 8,
        heads: int = 4,
        ffn_dim: int = 1024,
        dropout: float = 0.1,
        head_hidden: int = 128,
        time_dim: int = 256,
        time_out: int = 128,
        harmonic_freqs: int = 10,
        pivot_flag: bool = True,
        binary: bool = False,
        binary_options: dict[str, object] | None = None,
    ) -> None:
        super().__init__()
        self.pose_embed = HarmonicEmbedding(harmonic_freqs)
        self.time_embed = TimeEmbedding(time_dim, time_out)
        self.pivot_flag = pivot_flag
        self.feature_dim = feature_dim
        first = self.pose_embed.out_dim(POSE_DIM) + time_out + feature_dim + int(pivot_flag)
        self.input_proj = nn.Linear(first, d_model)
        if binary:
            opts = dict(binary_options or {})
            self.layers = nn.ModuleList(
                make_binary_layer(d_model, heads, ffn_dim, dropout, **opts) for _ in range(layers)
            )
        else:
            if binary_options:
                raise ConfigError("binary_options are only meaningful for a binary decoder (binary=True)")
            self.layers = nn.ModuleList(RealEncoderLayer(d_model, heads, ffn_dim, dropout) for _ in range(layers))
        self.head = nn.Sequential(
            nn.Linear(d_model, head_hidden), nn.LayerNorm(head_hidden), nn.ReLU(), nn.Linear(head_hidden, POSE_DIM)
        )
        self.register_buffer("feature_mean", torch.zeros(feature_dim))
        self.register_buffer("feature_inv_std", torch.ones(feature_dim))

    def _feature_columns(self) -> slice:
        start = self.pose_embed.out_dim(POSE_DIM) + self.time_embed.out_dim
        return slice(start, start + self.feature_dim)

    def _check_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        if mean.shape != (self.feature_dim,) or std.shape != (self.feature_dim,):
            raise ConfigError(
                f"expected feature mean and std of shape ({self.feature_dim},), got {tuple(mean.shape)}, "
                f"{tuple(std.shape)}"
            )
        if not bool(torch.isfinite(mean).all()) or not bool((std > 0).all()) or not bool(torch.isfinite(std).all()):
            raise ConfigError("feature mean must be finite and feature std positive and finite in every channel")

    @torch.no_grad()
    def set_feature_standardisation(self, mean: torch.Tensor, std: torch.Tensor, preserve: bool = True) -> None:
        """Make the decoder see (z - mean) / std (mean, std (D,): e.g. the training frames' feature statistics).

        ``preserve=True`` keeps the function of raw z unchanged (a re-parameterisation: with W the feature columns of
        ``input_proj`` and (m, r) the old mean and inverse std, W becomes W r / r' and its bias b + W r (m' - m)),
        so statistics can be refreshed while the encoder trains; ``preserve=False`` only sets the constants (for a
        fresh decoder, whose initialisation then meets standardised features).
        """
        self._check_stats(mean, std)
        mean = mean.to(self.feature_mean)
        inv = 1.0 / std.to(self.feature_inv_std)
        if preserve:
            cols = self._feature_columns()
            w = self.input_proj.weight[:, cols] * self.feature_inv_std  # effective weight on raw z
            self.input_proj.bias += w @ (mean - self.feature_mean)
            self.input_proj.weight[:, cols] = w / inv
        self.feature_mean.copy_(mean)
        self.feature_inv_std.copy_(inv)

    @torch.no_grad()
    def fold_feature_standardisation(self) -> None:
        """Fold the standardisation constants into ``input_proj`` and reset them to identity (the same function of
        raw z up to rounding): W_z becomes W_z r and the bias b - W_z r m. No parameter, buffer or operation is
        added, so the deploy runtime sees the plain architecture."""
        cols = self._feature_columns()
        w = self.input_proj.weight[:, cols] * self.feature_inv_std
        self.input_proj.weight[:, cols] = w
        self.input_proj.bias -= w @ self.feature_mean
        self.feature_mean.zero_()
        self.feature_inv_std.fill_(1.0)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):  # type: ignore[no-untyped-def]
        # checkpoints written before the standardisation buffers existed: identity constants
        for name, value in (("feature_mean", 0.0), ("feature_inv_std", 1.0)):
            state_dict.setdefault(prefix + name, torch.full((self.feature_dim,), value))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def forward(self, x: torch.Tensor, t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[-1] != POSE_DIM:
            raise ConfigError(f"expected poses (M, N, {POSE_DIM}), got {tuple(x.shape)}")
        if z.shape[:2] != x.shape[:2] or z.shape[-1] != self.feature_dim:
            raise ConfigError(
                f"expected features (M, N, {self.feature_dim}) matching poses {tuple(x.shape)}, got {tuple(z.shape)}"
            )
        m, n, _ = x.shape
        z = (z - self.feature_mean.to(z.dtype)) * self.feature_inv_std.to(z.dtype)
        parts = [self.pose_embed(x), self.time_embed(t)[:, None, :].expand(m, n, -1), z]
        if self.pivot_flag:
            flag = torch.zeros(m, n, 1, dtype=z.dtype, device=z.device)
            flag[:, 0] = 1.0
            parts.append(flag)
        h = self.input_proj(torch.cat(parts, dim=-1))
        for layer in self.layers:
            h = layer(h)
        return self.head(h)
