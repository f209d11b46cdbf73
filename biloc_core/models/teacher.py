"""The real-valued DiffLoc encoder (the teacher): ConvStem + ViT-S-sized transformer + per-token weighted mean.

Input: a range image (B, 5, 32, 512) (channels [range, x, y, z, intensity], normalised). Output: one feature per
frame (B, D). Architecture as in DiffLoc (liw95/DiffLoc ``models/image_feature_extractor.py`` and ``stems.py``, itself
RangeViT's):

- ConvStem (SalsaNext blocks at full resolution): 3 x ResContextBlock(5 -> 32 -> 32 -> 32) and a ResBlock
  (32 -> 256, no pooling), then AvgPool(kernel (5, 17), stride (4, 16), padding (2, 8)) and a 1x1 conv 256 -> D:
  the 4 x 16 "patches" give an 8 x 32 token grid (256 tokens). ``stem="patch"`` uses a plain 4 x 16 patch-embedding
  conv instead (the ViT-S/16 variant).
- A CLS token, learned position embedding (1 + 256 tokens), 12 pre-norm blocks (D = 384, 6 heads, MLP 4 D, GELU,
  LayerScale init 1.0, LayerNorm eps 1e-6: DINOv2's block), final LayerNorm.
- Per-token weighting: w = Linear(D -> 1) on the 256 patch tokens, z = mean_tokens(x * (1 + sigmoid(w))).

``load_dinov2_weights`` initialises the transformer from a LOCAL DINOv2 checkpoint (never fetched).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from biloc_core.errors import ConfigError, ModelFileError
from biloc_core.models.ops import DropPath, Matmul

IMAGE_HW = (32, 512)


class ResContextBlock(nn.Module):
    """SalsaNext context block: 1x1 conv + LeakyReLU shortcut, then 3x3 and dilated 3x3 convs (+BN) added to it."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv3 = nn.Conv2d(cout, cout, 3, dilation=2, padding=2)
        self.bn2 = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, cin, H, W) -> (B, cout, H, W)
        shortcut = F.leaky_relu(self.conv1(x))
        a = self.bn1(F.leaky_relu(self.conv2(shortcut)))
        a = self.bn2(F.leaky_relu(self.conv3(a)))
        return shortcut + a


class ResBlock(nn.Module):
    """SalsaNext residual block without pooling: 3x3, dilated 3x3, dilated 2x2 convs, concatenated, fused by 1x1."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 1)
        self.conv2 = nn.Conv2d(cin, cout, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv3 = nn.Conv2d(cout, cout, 3, dilation=2, padding=2)
        self.bn2 = nn.BatchNorm2d(cout)
        self.conv4 = nn.Conv2d(cout, cout, 2, dilation=2, padding=1)
        self.bn3 = nn.BatchNorm2d(cout)
        self.conv5 = nn.Conv2d(3 * cout, cout, 1)
        self.bn4 = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, cin, H, W) -> (B, cout, H, W)
        shortcut = F.leaky_relu(self.conv1(x))
        a1 = self.bn1(F.leaky_relu(self.conv2(x)))
        a2 = self.bn2(F.leaky_relu(self.conv3(a1)))
        a3 = self.bn3(F.leaky_relu(self.conv4(a2)))
        fused = self.bn4(F.leaky_relu(self.conv5(torch.cat([a1, a2, a3], dim=1))))
        return shortcut + fused


class ConvStem(nn.Module):
    """DiffLoc's convolutional stem: (B, C, 32, 512) -> tokens (B, 8 * 32, D) for 4 x 16 patches."""

    def __init__(self, in_channels: int, base_channels: int, hidden_dim: int, embed_dim: int, patch: tuple[int, int]):
        super().__init__()
        ph, pw = patch
        if ph % 2 or pw % 2:
            raise ConfigError(f"ConvStem patch sides must be even, got {patch}")
        self.blocks = nn.Sequential(
            ResContextBlock(in_channels, base_channels),
            ResContextBlock(base_channels, base_channels),
            ResContextBlock(base_channels, base_channels),
            ResBlock(base_channels, hidden_dim),
        )
        self.pool = nn.AvgPool2d(kernel_size=(ph + 1, pw + 1), stride=(ph, pw), padding=(ph // 2, pw // 2))
        self.proj = nn.Conv2d(hidden_dim, embed_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.proj(self.pool(self.blocks(x)))  # (B, D, 8, 32)
        return x.flatten(2).transpose(1, 2)


class PatchEmbed(nn.Module):
    """Plain ViT patch embedding: conv with kernel = stride = patch, (B, C, H, W) -> (B, H/ph * W/pw, D)."""

    def __init__(self, in_channels: int, embed_dim: int, patch: tuple[int, int]) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, embed_dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Real multi-head self-attention with explicit (countable) Q K^T and A V products. (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ConfigError(f"attention dim {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.qk = Matmul()
        self.av = Matmul()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, h, N, dh)
        attn = self.qk(q * self.scale, k.transpose(-2, -1)).softmax(dim=-1)  # (B, h, N, N)
        out = self.av(attn, v).transpose(1, 2).reshape(b, n, d)
        return self.proj(out)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """DINOv2's pre-norm block (same parameter names): x += ls1(attn(norm1 x)); x += ls2(mlp(norm2 x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, drop_path: float, ls_init: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim, ls_init)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(round(dim * mlp_ratio)))
        self.ls2 = LayerScale(dim, ls_init)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.ls1(self.attn(self.norm1(x))))
        return x + self.drop_path(self.ls2(self.mlp(self.norm2(x))))


class TeacherEncoder(nn.Module):
    """DiffLoc's real-valued encoder: (B, in_channels, 32, 512) -> (B, dim).

    Args: ``dim``/``depth``/``heads`` of the transformer (ViT-S: 384/12/6), ``mlp_ratio`` 4, ``patch`` (4, 16),
    ``stem`` "conv" (DiffLoc's ConvStem with ``stem_base`` and ``stem_hidden`` channels) or "patch",
    ``drop_path`` rate (linearly increasing over depth), ``ls_init`` LayerScale init.
    """

    def __init__(
        self,
        in_channels: int = 5,
        image_hw: tuple[int, int] = IMAGE_HW,
        patch: tuple[int, int] = (4, 16),
        dim: int = 384,
        depth: int = 12,
        heads: int = 6,
        mlp_ratio: float = 4.0,
        stem: str = "conv",
        stem_base: int = 32,
        stem_hidden: int = 256,
        drop_path: float = 0.1,
        ls_init: float = 1.0,
    ) -> None:
        super().__init__()
        h, w = image_hw
        ph, pw = patch
        if h % ph or w % pw:
            raise ConfigError(f"image {image_hw} is not divisible by patch {patch}")
        self.grid = (h // ph, w // pw)
        self.patch = (ph, pw)
        self.in_channels = in_channels
        self.feature_dim = dim
        if stem == "conv":
            self.patch_embed: nn.Module = ConvStem(in_channels, stem_base, stem_hidden, dim, (ph, pw))
        elif stem == "patch":
            self.patch_embed = PatchEmbed(in_channels, dim, (ph, pw))
        else:
            raise ConfigError(f"teacher stem must be 'conv' or 'patch', got {stem!r}")
        self.stem = stem
        n = self.grid[0] * self.grid[1]
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + n, dim))
        rates = [drop_path * i / max(depth - 1, 1) for i in range(depth)]
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_ratio, r, ls_init) for r in rates)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.token_weight = nn.Linear(dim, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def tokens(self, images: torch.Tensor) -> torch.Tensor:
        """Patch tokens after the final norm: (B, C, H, W) -> (B, gh * gw, D) (CLS removed)."""
        if images.ndim != 4 or images.shape[1] != self.in_channels:
            raise ConfigError(f"expected images (B, {self.in_channels}, H, W), got {tuple(images.shape)}")
        x = self.patch_embed(images)  # (B, N, D)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1:]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, 32, 512) -> (B, D): z = mean_tokens(x * (1 + sigmoid(w x)))."""
        x = self.tokens(images)
        return (x * (1.0 + torch.sigmoid(self.token_weight(x)))).mean(dim=1)


# ---------------------------------------------------------------------------------------------------------------
# DINOv2 initialisation from a local file


@dataclass
class LoadReport:
    """What ``load_dinov2_weights`` did: model keys loaded (possibly adapted) and checkpoint keys left out, why."""

    loaded: list[str] = field(default_factory=list)
    adapted: dict[str, str] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)


_PREFIXES = ("module.", "backbone.", "encoder.", "teacher.")
_IGNORED = ("mask_token", "register_tokens", "head.")


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a tensor state dict from a local safetensors file or a plain ``torch.save`` dict (weights_only=True).

    Raises ModelFileError when the file is missing, unreadable, or holds anything but tensors.
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ModelFileError(f"checkpoint {p!r} does not exist (weights are read from local files only)")
    with open(p, "rb") as fh:
        head = fh.read(9)
    sd: object
    try:
        if len(head) == 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") < os.path.getsize(p):
            from safetensors.torch import load_file

            sd = load_file(p)
        else:
            sd = torch.load(p, map_location="cpu", weights_only=True)
    except ModelFileError:
        raise
    except Exception as err:  # safetensors / torch raise many unrelated types on corrupt input
        raise ModelFileError(f"cannot read {p!r} as safetensors or a weights-only state dict: {err}") from err
    if isinstance(sd, dict) and len(sd) == 1 and isinstance(next(iter(sd.values())), dict):
        sd = next(iter(sd.values()))  # {"model": {...}} / {"teacher": {...}}
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ModelFileError(f"{p!r} is not a flat dict of tensors")
    return {str(k): v for k, v in sd.items()}


def _strip(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for pre in _PREFIXES:
            if key.startswith(pre):
                key, changed = key[len(pre) :], True
    parts = key.split(".")
    # chunked blocks "blocks.<chunk>.<i>.<rest>" (DINOv2 BlockChunk) -> "blocks.<i>.<rest>"
    if len(parts) > 3 and parts[0] == "blocks" and parts[1].isdigit() and parts[2].isdigit():
        key = ".".join([parts[0]] + parts[2:])
    return key


def area_resample_matrix(n: int, m: int) -> torch.Tensor:
    """(m, n) matrix that resamples n cells on [0, 1] to m cells by exact area overlap (every row sums to 1)."""
    old = torch.arange(n + 1, dtype=torch.float64) / n
    new = torch.arange(m + 1, dtype=torch.float64) / m
    lo = torch.maximum(new[:-1, None], old[None, :-1])
    hi = torch.minimum(new[1:, None], old[None, 1:])
    return ((hi - lo).clamp_min(0.0) * m).float()


def adapt_patch_kernel(weight: torch.Tensor, in_channels: int, kernel_hw: tuple[int, int]) -> torch.Tensor:
    """Adapt a patch-embedding kernel (D, 3, kh, kw) to (D, in_channels, KH, KW).

    Channels: the RGB kernels are repeated cyclically and scaled by 3 / in_channels (timm's ``adapt_input_conv``),
    so a constant input over all channels gives the same response. Space: area resampling (the kernel as a
    piecewise-constant function on the unit square, averaged over the new cells), scaled by (kh kw) / (KH KW), so
    the kernel's sum (its response to a constant patch) is exactly unchanged.
    """
    d, c, kh, kw = weight.shape
    w = weight.float()
    if in_channels != c:
        idx = torch.arange(in_channels) % c
        w = w[:, idx] * (c / in_channels)
    rh = area_resample_matrix(kh, kernel_hw[0])
    rw = area_resample_matrix(kw, kernel_hw[1])
    w = torch.einsum("ij,dcjk,lk->dcil", rh, w, rw)
    return w * ((kh * kw) / (kernel_hw[0] * kernel_hw[1]))


def interpolate_pos_embed(pos: torch.Tensor, grid_hw: tuple[int, int], extra_tokens: int = 1) -> torch.Tensor:
    """Resize a (1, extra + g*g, D) position embedding to (1, extra + gh*gw, D): bicubic on the token grid."""
    if pos.ndim != 3:
        raise ModelFileError(f"pos_embed must be (1, N, D), got {tuple(pos.shape)}")
    extra, grid = pos[:, :extra_tokens], pos[:, extra_tokens:]
    g = int(round(math.sqrt(grid.shape[1])))
    if g * g != grid.shape[1]:
        raise ModelFileError(f"pos_embed holds {grid.shape[1]} grid tokens, not a square grid")
    d = grid.shape[-1]
    grid = grid.reshape(1, g, g, d).permute(0, 3, 1, 2).float()
    grid = F.interpolate(grid, size=grid_hw, mode="bicubic", align_corners=False)
    return torch.cat([extra.float(), grid.permute(0, 2, 3, 1).reshape(1, grid_hw[0] * grid_hw[1], d)], dim=1)


def load_dinov2_weights(model: TeacherEncoder, path: str | os.PathLike) -> LoadReport:
    """Initialise ``model`` from a local DINOv2 ViT checkpoint (e.g. ViT-S/14, DINOv2's key names).

    Blocks, final norm and CLS token are copied as they are; the position embedding is interpolated from the
    checkpoint's square grid (37 x 37 for ViT-S/14 at 518 px) to the model's 8 x 32 grid; the 14 x 14 x 3 patch
    kernel is adapted to the model's patch stem (see :func:`adapt_patch_kernel`). A ConvStem has no counterpart of
    the patch kernel: it is left as initialised (DiffLoc does the same). Checkpoint blocks beyond the model's depth,
    ``mask_token`` and ``register_tokens`` are skipped and reported. Any shape mismatch in what is loaded raises
    ConfigError; an unreadable file raises ModelFileError.
    """
    raw = read_state_dict(path)
    ckpt = {_strip(k): v for k, v in raw.items()}
    own = model.state_dict()
    report = LoadReport()
    new: dict[str, torch.Tensor] = {}
    for key, value in ckpt.items():
        if key.startswith(_IGNORED) or key == "mask_token":
            report.skipped[key] = "not used by the localization encoder"
            continue
        if key.startswith("patch_embed.proj."):
            if model.stem != "patch":
                report.skipped[key] = "ConvStem has no patch-embedding counterpart (left as initialised, as DiffLoc)"
                continue
            if key.endswith("weight"):
                target = own["patch_embed.proj.weight"]
                new[key] = adapt_patch_kernel(value, target.shape[1], tuple(target.shape[2:]))
                report.adapted[key] = f"{tuple(value.shape)} -> {tuple(target.shape)}"
                continue
        if key == "pos_embed":
            new[key] = interpolate_pos_embed(value, model.grid)
            report.adapted[key] = f"{tuple(value.shape)} -> {tuple(new[key].shape)}"
            continue
        if key not in own:
            report.skipped[key] = "no such parameter in the model (deeper checkpoint or other head)"
            continue
        new[key] = value
    for key, value in new.items():
        if key not in own:
            report.skipped[key] = "no such parameter in the model"
            continue
        if tuple(own[key].shape) != tuple(value.shape):
            raise ConfigError(
                f"DINOv2 tensor {key!r} has shape {tuple(value.shape)}, the model expects {tuple(own[key].shape)}"
            )
        own[key] = value.to(own[key].dtype)
        report.loaded.append(key)
    if not any(k.startswith("blocks.") for k in report.loaded):
        raise ModelFileError(f"{os.fspath(path)!r} holds no transformer block of DINOv2's layout")
    model.load_state_dict(own)
    return report
