"""The packed deploy model: export a trained localizer to a kernel-ready safetensors file and run it.

File layout (format ``biloc-deploy/1``): the tensors are the state dict of the localizer after
:func:`~biloc_core.deploy.layers.convert_binary_layers` (real-valued parameters and buffers as they were; every
binary layer as packed sign bits ``uint64`` stored as ``int64``, the folded per-channel scale rho, its bias and input
threshold beta); the metadata holds ``format`` and ``biloc`` = the :class:`~biloc_core.modelfile.ModelInfo` JSON of
the model file (architecture config, projection, sensor, extrinsic, pose statistics, decode defaults ...), so the
file alone rebuilds the runtime. Every BatchNorm is folded into one per-channel affine (scale, shift). Nothing is
unpickled. At load (and in :func:`to_deploy`) :func:`~biloc_core.deploy.fused.fuse_runtime` fuses the runtime in
memory (BatchNorms into the kernels' output transforms, leaner real-valued ops); the file keeps the unfused tensors.

The runtime is the same :class:`~biloc_core.models.localizer.Localizer` (same encode-once / decode-window API for the
node) whose real-valued parts run in torch and whose binary layers run in the C kernels; a student's whole DDIM decode
(its real parts included) is one C call per ``decode_window``.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from biloc_core import safetensors_io
from biloc_core.binary.layers import BinaryConv2d, BinaryLinear
from biloc_core.binary.quantizers import sign_pm1
from biloc_core.deploy.fused import fuse_runtime
from biloc_core.deploy.layers import (
    FoldedBatchNorm,
    KernelAV,
    KernelConv2d,
    KernelLinear,
    KernelQK,
    convert_binary_layers,
    fold_batchnorms,
)
from biloc_core.errors import BilocError, ModelFileError
from biloc_core.modelfile import ModelInfo, load_checked_state, set_runtime_defaults
from biloc_core.models.localizer import Localizer
from biloc_core.models.registry import build_model

FORMAT = "biloc-deploy/1"

__all__ = [
    "FORMAT",
    "FoldedBatchNorm",
    "KernelAV",
    "KernelConv2d",
    "KernelLinear",
    "KernelQK",
    "binary_mac_share",
    "convert_binary_layers",
    "decision_flips",
    "export_deploy",
    "fold_batchnorms",
    "fuse_runtime",
    "load_deploy",
    "to_deploy",
]


def to_deploy(
    model: Localizer, threads: int = 1, fuse: bool = True, trunk: bool = True, decode: bool = True
) -> Localizer:
    """A deploy copy of ``model`` (eval mode): every binary layer replaced by its kernel-backed module, every
    BatchNorm folded, and (``fuse=True``, what :func:`load_deploy` gives) the runtime fusions of
    :func:`~biloc_core.deploy.fused.fuse_runtime`; ``fuse=False`` keeps the unfused runtime (for comparisons);
    ``trunk=False`` fuses all but the whole-block C calls (the decoder trunk and BHViT's stages then run op by op,
    for comparisons); ``decode=False`` keeps one C trunk call per DDIM step instead of the whole decode as one C
    call (for comparisons). The decoder's feature standardisation is folded into its input projection first."""
    dm = copy.deepcopy(model).eval()
    dm.denoiser.fold_feature_standardisation()
    dm = fold_batchnorms(convert_binary_layers(dm, threads))
    return fuse_runtime(dm, trunk=trunk, decode=decode) if fuse else dm  # type: ignore[return-value]


def export_deploy(model: Localizer, info: ModelInfo, path: str | os.PathLike, threads: int = 1) -> int:
    """Writes the deploy file of ``model`` to ``path`` atomically; returns its size in bytes."""
    dm = to_deploy(model, threads)
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in dm.state_dict().items()}
    return safetensors_io.write_file(path, tensors, {"format": FORMAT, "biloc": json.dumps(info.to_dict())})


def load_deploy(path: str | os.PathLike, threads: int = 1) -> tuple[Localizer, ModelInfo]:
    """Rebuilds the deploy runtime of a deploy file (eval mode, pose statistics and decode defaults set)."""
    p = os.fspath(path)
    meta = safetensors_io.read_metadata(p, FORMAT, "deploy file")
    info = ModelInfo.from_dict(safetensors_io.json_entry(meta, "biloc", p))
    tensors = safetensors_io.read_tensors(p)
    try:
        model = fold_batchnorms(convert_binary_layers(build_model(info.model), threads, empty=True), empty=True)
    except BilocError as err:
        raise ModelFileError(f"{p!r}: cannot build the deploy runtime of {info.model.name!r}: {err}") from err
    load_checked_state(model, tensors, f"{p!r}", f"the deploy runtime of {info.model.name!r}")
    fuse_runtime(model)
    set_runtime_defaults(model, info)
    return model, info  # type: ignore[return-value]


def binary_mac_share(deploy_model: nn.Module, run: Callable[[], Any]) -> tuple[int, int]:
    """(binary MACs executed in the C kernels, binary MACs executed by torch) while ``run()`` runs ``deploy_model``.

    Kernel modules count their products (attention planes included); any module still flagged ``binary`` that is not
    a kernel module counts as torch. A complete deploy runtime gives (n, 0).
    """
    counts = [0, 0]

    def hook(mod: nn.Module, inputs: tuple[Any, ...], out: torch.Tensor) -> None:
        x = inputs[0]
        if callable(getattr(mod, "binary_macs", None)):  # one C call: decoder trunk or whole decode, BHViT stage
            macs = mod.binary_macs(*inputs)
        elif isinstance(mod, KernelLinear):
            macs = x.numel() // x.shape[-1] * mod.in_features * mod.out_features
        elif isinstance(mod, KernelConv2d):
            kh, kw = mod.kernel_size
            macs = out.numel() * (mod.in_channels // mod.groups) * kh * kw
        elif isinstance(mod, (KernelQK, KernelAV)):
            macs = out.numel() * x.shape[-1] * int(getattr(mod, "planes", 1))
        else:
            macs = out.numel() * (x.shape[-1] if x.dim() else 1)
        counts[0 if getattr(mod, "kernel", False) else 1] += int(macs)

    handles = [m.register_forward_hook(hook) for m in deploy_model.modules() if getattr(m, "binary", False)]
    try:
        with torch.no_grad():
            run()
    finally:
        for h in handles:
            h.remove()
    return counts[0], counts[1]


def decision_flips(train_model: nn.Module, deploy_model: nn.Module, run: Callable[[nn.Module], Any]) -> tuple[int, int]:
    """(binary input decisions that differ, decisions compared) between the eval-mode training model and its
    deploy runtime on the same ``run(model)`` call (every call of every binary linear / conv layer).

    A decision is the sign bit of one input value of one binary linear / conv layer: the training model's
    binarizer output vs the kernel's packing rule ``x - beta < 0``. They differ only where float rounding upstream
    moved a value across its threshold. Blocks that run as one C call (``record_taps``) report the float inputs of
    their binary linears / convs as taps, which stand in for those layers' inputs.
    """
    train_signs: dict[str, list[torch.Tensor]] = {}
    deploy_signs: dict[str, list[torch.Tensor]] = {}
    handles = []
    for name, m in train_model.named_modules():
        if isinstance(m, (BinaryLinear, BinaryConv2d)) and m.binary:

            def th(mod: nn.Module, inputs: tuple[Any, ...], _out: Any, name: str = name) -> None:
                train_signs.setdefault(name, []).append(sign_pm1(mod.binarize_input(inputs[0])).flatten())

            handles.append(m.register_forward_hook(th))

    def deploy_sign(mod: nn.Module, x: torch.Tensor, name: str) -> None:
        border = getattr(mod, "known_border", None)
        if border is not None and mod.offset is None:  # put back the zero border the training conv saw
            x = torch.nn.functional.pad(x, (border[1], border[1], border[0], border[0]))
        if mod.offset is not None:
            shape = [1] * x.dim()
            shape[-1 if isinstance(mod, KernelLinear) else 1] = -1
            x = x - mod.offset.view(shape)
        deploy_signs.setdefault(name, []).append(sign_pm1(x).flatten())

    names = {id(m): name for name, m in deploy_model.named_modules()}
    trunks = [m for m in deploy_model.modules() if hasattr(m, "record_taps")]  # whole-block C calls: their taps
    for name, m in deploy_model.named_modules():
        if isinstance(m, (KernelLinear, KernelConv2d)):

            def dh(mod: nn.Module, inputs: tuple[Any, ...], _out: Any, name: str = name) -> None:
                deploy_sign(mod, inputs[0], name)

            handles.append(m.register_forward_hook(dh))

    def trunk_taps(mod: nn.Module, _inputs: tuple[Any, ...], _out: Any) -> None:
        for lin, x in mod.taps:  # the binary linears' inputs of this call, layer by layer (the training call order)
            deploy_sign(lin, x, names[id(lin)])
        mod.taps.clear()

    for t in trunks:
        t.record_taps, t.taps = True, []
        handles.append(t.register_forward_hook(trunk_taps))
    try:
        with torch.no_grad():
            run(train_model)
            run(deploy_model)
    finally:
        for h in handles:
            h.remove()
        for t in trunks:
            t.record_taps, t.taps = False, []
    if set(train_signs) != set(deploy_signs):
        raise ModelFileError(
            f"deploy runtime and training model ran different binary layers: "
            f"{sorted(set(train_signs) ^ set(deploy_signs))[:5]}"
        )
    flips = total = 0
    for k, ts in train_signs.items():
        t, d = torch.cat(ts), torch.cat(deploy_signs[k])
        if t.shape != d.shape:
            raise ModelFileError(f"binary layer {k!r} saw {t.numel()} inputs in training, {d.numel()} in deploy")
        flips += int((t != d).sum())
        total += t.numel()
    return flips, total
