"""Params, OPs and memory of a model, counted from its real modules on an actual forward pass.

Protocol (Bi-Real Net / ReActNet, as BiLoc's Table 1):
- a multiply-accumulate (MAC) of a real layer is one FLOP; a binary MAC is one BOP; OPs = FLOPs + BOPs / 64;
- memory = 32 bits x real parameters + 1 bit x binary parameters; "Params (M)" = the memory-equivalent count
  real + binary / 32 (the paper's 3.01 M for a ViT-S-sized binary model).

Counting sites (forward hooks): ``nn.Linear`` (MACs = output elements x in_features), ``nn.Conv2d``
(output elements x in_channels / groups x kh x kw), and activation x activation product modules (any module with
a ``binary`` class attribute that is a :class:`~biloc_core.models.ops.Matmul` or defines ``macs``: the
``Matmul`` / ``BinaryMatmul`` of ``biloc_core.binary``; MACs = batch x n x k x m, times
``planes`` for BHViT's 2-bit attention = three binary planes). A site is binary when its class says
``binary = True``; the binary parameters are the weights of binary Linear / Conv sites, every other parameter is
real (biases, scales, norms, embeddings). Sites nested inside a site are not counted twice. Element-wise ops,
norms, softmax and pooling are not MACs and are not counted (as in the protocol).

The paper's basis: one window = three frame encodings + ``steps`` DDIM steps with K = 1; the per-scan cost of a
node that caches features is one encoding + ``steps`` DDIM steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import nn

from biloc_core.errors import ConfigError
from biloc_core.models.ops import Matmul
from biloc_core.models.registry import build_model, get_config
from biloc_core.window_rule import WINDOW

BOPS_PER_OP = 64
PARTS = ("encoder", "decoder")


@dataclass
class MacCount:
    """MACs of one traced call, split by part ('encoder' / 'decoder' / 'other') and real / binary.

    ``executed`` counts every product once, as a float emulation runs it (for checks against a FLOP counter);
    ``real`` / ``binary`` count binary products with their ``planes``.
    """

    real: dict[str, int] = field(default_factory=dict)
    binary: dict[str, int] = field(default_factory=dict)
    executed: int = 0

    def add(self, part: str, macs: int, is_binary: bool, planes: int) -> None:
        table = self.binary if is_binary else self.real
        table[part] = table.get(part, 0) + macs * planes
        self.executed += macs


def _is_linear(m: nn.Module) -> bool:
    return isinstance(m, nn.Linear)


def _is_conv(m: nn.Module) -> bool:
    return isinstance(m, nn.Conv2d)


def _is_product(m: nn.Module) -> bool:
    if _is_linear(m) or _is_conv(m) or not hasattr(type(m), "binary"):
        return False
    return isinstance(m, Matmul) or callable(getattr(type(m), "macs", None))


def _is_site(m: nn.Module) -> bool:
    return _is_linear(m) or _is_conv(m) or _is_product(m)


def _is_binary(m: nn.Module) -> bool:
    return bool(getattr(m, "binary", False))


def counting_sites(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """(name, module) of every counting site of ``model``, outermost only."""
    sites: list[tuple[str, nn.Module]] = []
    for name, m in model.named_modules():
        if not _is_site(m):
            continue
        if any(name.startswith(prefix + ".") for prefix, _ in sites):
            continue
        sites.append((name, m))
    return sites


def _part_of(name: str) -> str:
    head = name.split(".", 1)[0]
    return {"backbone": "encoder", "denoiser": "decoder"}.get(head, "other")


def _site_macs(m: nn.Module, inputs: tuple, output: torch.Tensor) -> int:
    if _is_linear(m):
        return int(output.numel()) * int(m.in_features)  # type: ignore[union-attr]
    if _is_conv(m):
        kh, kw = m.kernel_size  # type: ignore[union-attr,misc]
        return int(output.numel()) * (int(m.in_channels) // int(m.groups)) * int(kh) * int(kw)  # type: ignore
    a, b = inputs[0], inputs[1]
    batch = torch.broadcast_shapes(tuple(a.shape[:-2]), tuple(b.shape[:-2]))
    return int(math.prod(batch)) * int(a.shape[-2]) * int(a.shape[-1]) * int(b.shape[-1])


@contextmanager
def count_macs(model: nn.Module) -> Iterator[MacCount]:
    """Context manager: every forward of ``model``'s counting sites inside it adds to the yielded MacCount."""
    count = MacCount()
    handles = []
    for name, m in counting_sites(model):
        part = _part_of(name)
        binary = _is_binary(m)

        def hook(mod: nn.Module, inputs: tuple, output: torch.Tensor, part: str = part, binary: bool = binary) -> None:
            count.add(part, _site_macs(mod, inputs, output), binary, int(getattr(mod, "planes", 1) or 1))

        handles.append(m.register_forward_hook(hook))
    try:
        yield count
    finally:
        for h in handles:
            h.remove()


@dataclass(frozen=True)
class ParamCount:
    """Real and binary parameter counts by part."""

    real: dict[str, int]
    binary: dict[str, int]


def count_params(model: nn.Module) -> ParamCount:
    """Parameters of ``model`` split by part and real / binary (binary = weights of binary Linear / Conv sites)."""
    binary_ids: set[int] = set()
    for _, m in model.named_modules():
        if _is_binary(m) and (_is_linear(m) or _is_conv(m)):
            binary_ids.add(id(m.weight))
    real: dict[str, int] = {}
    binary: dict[str, int] = {}
    for name, p in model.named_parameters():
        table = binary if id(p) in binary_ids else real
        part = _part_of(name)
        table[part] = table.get(part, 0) + p.numel()
    return ParamCount(real, binary)


@dataclass(frozen=True)
class CostReport:
    """Cost of one preset on a basis (window or scan). Units: counts (MACs, parameters)."""

    name: str
    params_real: dict[str, int]
    params_binary: dict[str, int]
    window_real_macs: dict[str, int]
    window_binary_macs: dict[str, int]
    scan_real_macs: dict[str, int]
    scan_binary_macs: dict[str, int]
    steps: int
    frames: int

    @staticmethod
    def _sum(d: dict[str, int]) -> int:
        return int(sum(d.values()))

    def params_m(self, part: str | None = None) -> float:
        """Memory-equivalent parameters (M): real + binary / 32."""
        r = self.params_real.get(part, 0) if part else self._sum(self.params_real)
        b = self.params_binary.get(part, 0) if part else self._sum(self.params_binary)
        return (r + b / 32.0) / 1e6

    def memory_mb(self, part: str | None = None) -> float:
        """(32 x real + 1 x binary) bits in MB (1e6 bytes)."""
        r = self.params_real.get(part, 0) if part else self._sum(self.params_real)
        b = self.params_binary.get(part, 0) if part else self._sum(self.params_binary)
        return (32 * r + b) / 8 / 1e6

    def ops_g(self, basis: str = "window", part: str | None = None) -> float:
        """OPs (G) = FLOPs + BOPs / 64 on ``basis`` 'window' (paper) or 'scan' (encoder once per scan)."""
        real, binary = (
            (self.window_real_macs, self.window_binary_macs)
            if basis == "window"
            else (self.scan_real_macs, self.scan_binary_macs)
        )
        r = real.get(part, 0) if part else self._sum(real)
        b = binary.get(part, 0) if part else self._sum(binary)
        return (r + b / BOPS_PER_OP) / 1e9

    def to_dict(self) -> dict:
        """JSON-ready summary: params_m, ops_g, memory_mb (paper basis) plus the per-part / per-scan split."""
        out: dict = {
            "params_m": round(self.params_m(), 4),
            "ops_g": round(self.ops_g("window"), 4),
            "memory_mb": round(self.memory_mb(), 4),
            "scan_ops_g": round(self.ops_g("scan"), 4),
            "basis": {"window_frames": self.frames, "ddim_steps": self.steps, "hypotheses": 1},
        }
        for part in PARTS:
            out[part] = {
                "params_m": round(self.params_m(part), 4),
                "params_real": int(self.params_real.get(part, 0)),
                "params_binary": int(self.params_binary.get(part, 0)),
                "memory_mb": round(self.memory_mb(part), 4),
                "flops_g": round(self.window_real_macs.get(part, 0) / 1e9, 4),
                "bops_g": round(self.window_binary_macs.get(part, 0) / 1e9, 4),
                "ops_g": round(self.ops_g("window", part), 4),
                "scan_ops_g": round(self.ops_g("scan", part), 4),
            }
        return out


def _trace(model: nn.Module, fn: Callable[[], object]) -> MacCount:
    with torch.no_grad(), count_macs(model) as c:
        fn()
    return c


def measure_model(
    model: nn.Module,
    name: str = "",
    steps: int = 10,
    frames: int = 3,
    image_hw: tuple[int, int] = (32, 512),
    in_channels: int = 5,
    device: torch.device | str = "cpu",
) -> CostReport:
    """Cost of a :class:`~biloc_core.models.localizer.Localizer` on the paper's basis and per scan.

    Runs ``encode`` on ``frames`` images and ``decode`` of one window with ``steps`` DDIM steps, K = 1, from a
    fixed x_T, in eval mode, counting MACs with hooks. Frames are encoded independently, so the per-scan encoder
    cost is the window's divided by ``frames`` (exact: every site's MACs scale with the batch).
    """
    if frames != WINDOW:
        raise ConfigError(f"a window has {WINDOW} frames, got frames={frames}")
    was_training = model.training
    model.eval()
    try:
        h, w = image_hw
        imgs = torch.zeros(frames, in_channels, h, w, device=device)
        d = model.feature_dim  # type: ignore[attr-defined]
        feats = torch.zeros(1, WINDOW, d, device=device)
        x_init = torch.zeros(1, 1, WINDOW, 6, device=device)
        enc = _trace(model, lambda: model.encode(imgs))  # type: ignore[operator]
        dec = _trace(model, lambda: model.decode(feats, steps=steps, k=1, x_init=x_init))  # type: ignore[operator]
    finally:
        model.train(was_training)
    params = count_params(model)

    def merge(a: dict[str, int], b: dict[str, int], div: int = 1) -> dict[str, int]:
        out = dict(b)
        for k, v in a.items():
            out[k] = out.get(k, 0) + v // div
        return out

    return CostReport(
        name=name,
        params_real=params.real,
        params_binary=params.binary,
        window_real_macs=merge(enc.real, dec.real),
        window_binary_macs=merge(enc.binary, dec.binary),
        scan_real_macs=merge(enc.real, dec.real, frames),
        scan_binary_macs=merge(enc.binary, dec.binary, frames),
        steps=steps,
        frames=frames,
    )


def has_binary_sites(model: nn.Module) -> bool:
    """Whether any counting site of ``model`` is binary."""
    return any(_is_binary(m) for _, m in counting_sites(model))


def measure_preset(name: str, steps: int = 10, device: str = "auto") -> CostReport:
    """Build preset ``name`` and measure it (:func:`measure_model`).

    ``device``: "cpu" (real arithmetic on zeros), "meta" (shapes only, no arithmetic) or "auto": meta for purely
    real-valued models (their convs and linears have direct meta kernels: the 77 G OPs of DiffLoc cost no
    arithmetic), CPU for models with binary sites (their quantizers decompose slowly on meta; their float
    emulation is cheap).
    """
    cfg = get_config(name)
    if device not in ("auto", "cpu", "meta"):
        raise ConfigError(f"device must be 'auto', 'cpu' or 'meta', got {device!r}")
    if device in ("auto", "meta"):
        with torch.device("meta"):
            model = build_model(cfg)
        if device == "meta" or not has_binary_sites(model):
            return measure_model(model, name, steps, image_hw=cfg.image_hw, in_channels=cfg.in_channels, device="meta")
    model = build_model(cfg)
    return measure_model(model, name, steps, image_hw=cfg.image_hw, in_channels=cfg.in_channels)


#: BiLoc Table 1 (params M memory-equivalent, OPs G per window) of the paper-scale presets.
TABLE1: dict[str, tuple[float, float]] = {
    "diffloc": (39.96, 77.06),
    "reactnet": (2.89, 0.38),
    "binaryvit": (2.83, 0.14),
    "bhvit": (3.01, 0.17),
    "biloc": (3.01, 0.17),
}
