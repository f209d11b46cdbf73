"""Whole binary blocks as ONE C call (deploy.fused._KernelBlocks, kernels.TransformerPlan): the decoder trunk, MSMHA."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np
import pytest
import torch
from test_deploy import STUDENTS, _briefly_trained, _rel

from biloc_core import kernels as K
from biloc_core.complexity import count_macs
from biloc_core.deploy import binary_mac_share, decision_flips, to_deploy
from biloc_core.deploy.fused import _KernelBlocks, _TrunkLayers
from biloc_core.deploy.layers import KernelLinear
from biloc_core.errors import KernelError
from biloc_core.models.bhvit import MSGDCBlock, MSMHABlock
from biloc_core.models.registry import build_model, get_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _calls(model: torch.nn.Module, kinds: tuple[type, ...]) -> dict[str, int]:
    """A counter of forward calls per module name for modules of ``kinds`` (read after running the model)."""
    counts: dict[str, int] = {}
    for name, m in model.named_modules():
        if isinstance(m, kinds):
            m.register_forward_hook(lambda *_a, name=name: counts.__setitem__(name, counts.get(name, 0) + 1))
    return counts


@pytest.mark.parametrize("name", STUDENTS)
def test_trunk_equals_the_per_op_runtime_and_the_training_model(name: str) -> None:
    model = _briefly_trained(name)
    dm, per_op = to_deploy(model, decode=False), to_deploy(model, trunk=False)  # one trunk call per step
    trunk = dm.denoiser.kernel_trunk
    assert isinstance(trunk, _KernelBlocks) and isinstance(dm.denoiser.layers, _TrunkLayers)
    assert not hasattr(per_op.denoiser, "kernel_trunk")
    assert dm.state_dict().keys() == per_op.state_dict().keys()  # the trunk adds no parameters or buffers

    window = torch.randn(1, 3, model.feature_dim, generator=torch.Generator().manual_seed(1))
    x_init = torch.randn(1, 2, 3, 6, generator=torch.Generator().manual_seed(2))  # K = 2: two sequences per call
    trunk_calls = _calls(dm, (_KernelBlocks,))
    linear_calls = _calls(dm.denoiser, (KernelLinear,))
    with torch.inference_mode():
        p_trunk = dm.decode_window(window, steps=3, k=2, x_init=x_init)
        p_ops = per_op.decode_window(window, steps=3, k=2, x_init=x_init)
        p_train = model.decode_window(window, steps=3, k=2, x_init=x_init)
        p_unfused = to_deploy(model, fuse=False).decode_window(window, steps=3, k=2, x_init=x_init)
    # one C call per denoiser step; the binary linears of the decoder layers are not called as modules any more
    assert trunk_calls == {"denoiser.kernel_trunk": 3}
    assert not any(k.startswith("layers.") for k in linear_calls)
    assert _rel(p_ops, p_trunk) <= 1e-6  # bit-equal outside the softmax's exp (libm vs torch)
    # the training model: over a K = 2 decode the per-op and unfused runtimes differ from it by up to ~2e-4 on
    # reactnet-t already (the same for all three runtimes); the 1e-4 bound of test_deploy.py holds at K = 1
    assert _rel(p_train, p_trunk) <= 1e-3 and _rel(p_unfused, p_trunk) <= 1e-6
    x1 = torch.randn(1, 1, 3, 6, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        p1_train, p1_trunk = (m.decode_window(window, steps=3, k=1, x_init=x1) for m in (model, dm))
    assert _rel(p1_train, p1_trunk) <= 1e-4

    # one denoiser call on fresh tokens: the trunk's outputs themselves, and its binarisation decisions
    x_t = torch.randn(2, 3, 6, generator=torch.Generator().manual_seed(4))
    t = torch.tensor([7, 40])
    z = torch.randn(2, 3, model.feature_dim, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        e_trunk, e_ops, e_train = (m.denoiser(x_t, t, z) for m in (dm, per_op, model))
    assert _rel(e_ops, e_trunk) <= 1e-6 and _rel(e_train, e_trunk) <= 1e-4

    image = torch.randn(2, 5, 32, 512, generator=torch.Generator().manual_seed(6))

    def run(m: torch.nn.Module) -> None:
        m.encode(image)
        m.decode_window(window, steps=2, k=2, x_init=x_init)

    _assert_exact_decisions_all_in_c(model, dm, per_op, run)
    assert not trunk.record_taps and trunk.taps == []  # decision_flips leaves the trunk as it found it


def _assert_exact_decisions_all_in_c(
    model: torch.nn.Module,
    dm: torch.nn.Module,
    other: torch.nn.Module,
    run: Callable[[torch.nn.Module], None],
    max_flip_rate: float = 1e-5,
) -> None:
    """``run`` (at least 2 decode steps of K = 2 on a window) on the deploy model ``dm``: binarisation flip rate
    <= ``max_flip_rate`` against the training ``model`` over every decoder linear's inputs (the C calls' taps stand
    in for them), every binary MAC in C and as many as ``complexity`` counts, and ``other`` (another deploy
    variant) executing the same MACs."""
    flips, total = decision_flips(model, dm, run)
    n_layers, d = len(model.denoiser.layers), model.denoiser.input_proj.out_features
    ffn = model.denoiser.layers[0].mlp.fc1.out_features
    assert total > 2 * 2 * 3 * n_layers * (5 * d + ffn)  # the decoder: steps x K x tokens x (q, k, v, o, fc1, fc2)
    assert flips / total <= max_flip_rate
    in_c, in_torch = binary_mac_share(dm, lambda: run(dm))
    with torch.no_grad(), count_macs(model) as counted:
        run(model)
    assert in_torch == 0 and in_c == sum(counted.binary.values())
    assert (in_c, in_torch) == binary_mac_share(other, lambda: run(other))


def _decoder_variant(options: dict[str, object]) -> torch.nn.Module:
    """biloc-t with other binary decoder options (2-bit attention, LayerScales), weights and statistics moved."""
    cfg = get_config("biloc-t")
    cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, binary_options=options))
    torch.manual_seed(0)
    model = build_model(cfg)
    model.train()
    with torch.no_grad():  # a training-mode call initialises the 2-bit quantizers and moves the BN statistics
        model.denoiser(torch.randn(2, 3, 6), torch.tensor([3, 60]), torch.randn(2, 3, model.feature_dim))
        for n, p in model.denoiser.named_parameters():
            if p.dim() == 1 and "alpha" not in n:
                p.add_(0.05 * torch.randn_like(p))
    return model.eval()


@pytest.mark.parametrize(
    "options", [{"attn_quant": "2bit"}, {"attn_quant": "2bit", "layerscale_init": 0.1}, {"layerscale_init": 0.5}]
)
def test_trunk_handles_2bit_attention_and_layerscales(options: dict[str, object]) -> None:
    model = _decoder_variant(options)
    dm, per_op = to_deploy(model), to_deploy(model, trunk=False)
    assert isinstance(dm.denoiser.kernel_trunk, _KernelBlocks)
    planes = {p for _, _, p in dm.denoiser.kernel_trunk.plan._attn}
    assert planes == ({3} if options.get("attn_quant") == "2bit" else {1})
    x_t, t = torch.randn(3, 3, 6), torch.tensor([1, 30, 99])
    z = torch.randn(3, 3, model.feature_dim)
    with torch.inference_mode():
        e_trunk, e_ops, e_train = (m.denoiser(x_t, t, z) for m in (dm, per_op, model))
    assert _rel(e_ops, e_trunk) <= 1e-6 and _rel(e_train, e_trunk) <= 1e-4


def test_every_dispatch_path_gives_the_same_bits_and_bad_input_is_refused() -> None:
    dm = to_deploy(_briefly_trained("biloc-t"))
    blocks = {n: m for n, m in dm.named_modules() if isinstance(m, _KernelBlocks)}
    assert {m.kind for m in blocks.values()} == {"layers", "msmha", "msgdc"}
    rng = np.random.default_rng(0)
    for name, mod in blocks.items():
        plan = mod.plan
        if mod.kind == "layers":
            x = rng.standard_normal((2, 3, plan.d)).astype(np.float32)
        else:
            blk = mod.__dict__["_blocks"][0]
            h, w = blk.hw if mod.kind == "msgdc" else blk.mixer.hw
            x = rng.standard_normal((2, h * w, blk.norm1.norm.scale.numel())).astype(np.float32)
        outs = {path: plan.run(x.copy(), path=path) for path in K.available_paths()}
        ref = outs["scalar"]
        assert all(np.array_equal(o.view(np.uint32), ref.view(np.uint32)) for o in outs.values()), name
        assert not np.array_equal(ref, x)
        with pytest.raises(KernelError, match="C-contiguous"):
            plan.run(x.astype(np.float64))
        with pytest.raises(KernelError):
            plan.run(np.zeros((1, x.shape[1], x.shape[2] + 1), np.float32))
        with pytest.raises(KernelError, match="taps"):
            plan.run(x.copy(), np.zeros(5, np.float32))  # too small a taps buffer: refused by the C core's checks


@pytest.mark.parametrize("name", ["bhvit-t", "biloc-t"])
def test_bhvit_stages_equal_the_per_op_runtime_and_the_training_model(name: str) -> None:
    model = _briefly_trained(name)
    dm, per_op = to_deploy(model), to_deploy(model, trunk=False)
    n_stages = len(model.backbone.stages)
    stage_mods = {f"backbone.kernel_stage{s}" for s in range(n_stages)}  # 2 MSGDC stages, then MSMHA stages
    assert {n for n, m in dm.named_modules() if isinstance(m, _KernelBlocks)} == stage_mods | {"denoiser.kernel_trunk"}
    kinds = {n: m.kind for n, m in dm.named_modules() if n in stage_mods}
    assert kinds == {f"backbone.kernel_stage{s}": "msgdc" if s < 2 else "msmha" for s in range(n_stages)}
    calls = _calls(dm, (_KernelBlocks, MSMHABlock, MSGDCBlock))
    image = torch.randn(3, 5, 32, 512, generator=torch.Generator().manual_seed(7))
    with torch.inference_mode():
        f_c, f_ops, f_train = (m.encode(image) for m in (dm, per_op, model))
    assert calls == {n: 1 for n in stage_mods}  # one call per stage; the blocks themselves do not run
    assert _rel(f_ops, f_c) <= 1e-5 and _rel(f_train, f_c) <= 1e-4

    def run(m: torch.nn.Module) -> None:
        m.encode(image[:1])

    flips, total = decision_flips(model, dm, run)
    assert total > 10_000 and flips / total <= 1e-5
    in_c, in_torch = binary_mac_share(dm, lambda: run(dm))
    assert in_torch == 0 and (in_c, in_torch) == binary_mac_share(per_op, lambda: run(per_op))


def test_cli_bench_model_per_op_variant_and_breakdown(capsys: pytest.CaptureFixture[str]) -> None:
    from biloc_core.cli import main

    argv = ["bench", "model", "--presets", "biloc-t", "--real-preset", "diffloc-t", "--steps", "1", "-k", "2"]
    assert main([*argv, "--repeats", "2", "--per-op", "--per-step", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    variants = {(r["variant"], r["basis"]) for r in res["rows"] if r["preset"] == "biloc-t"}
    kinds = ("fake-quant", "deploy", "deploy-per-op", "deploy-per-step")
    assert variants == {(v, b) for v in kinds for b in ("paper", "node")}
    assert all(r["binary_macs_in_kernels_share"] == 1.0 for r in res["rows"] if r["variant"].startswith("deploy"))
    parts = res["breakdown"]["biloc-t"]
    cpu = parts.pop("parts_cpu_ms")
    assert set(parts) == {"encode_3_frames_p50_ms", "decode_p50_ms", "denoiser_step_p50_ms", "denoiser_trunk_p50_ms"}
    assert all(v > 0 for v in parts.values())
    # the deploy runtime decodes in ONE C call per window (kernel_decode), not through the denoiser's trunk module
    assert {"encoder.kernel_stage0", "encoder.kernel_stage3", "decoder.kernel_decode", "window"} <= set(cpu)
    assert "denoiser.kernel_trunk" not in cpu and "denoiser" not in cpu
    assert cpu["window"] >= cpu["encoder"] + cpu["decoder.kernel_decode"]
    assert res["speedups"]["biloc-t"]["deploy_vs_per_op_paper_basis"] > 0
    assert res["speedups"]["biloc-t"]["deploy_vs_per_step_paper_basis"] > 0


def test_a_multithreaded_runtime_keeps_the_per_op_kernels() -> None:
    model = _briefly_trained("binaryvit-t")
    one, two = to_deploy(model), to_deploy(model, threads=2)
    assert any(isinstance(m, _KernelBlocks) for m in one.modules())
    assert not any(isinstance(m, _KernelBlocks) for m in two.modules())  # the C blocks run on one thread only
    window = torch.randn(1, 3, model.feature_dim, generator=torch.Generator().manual_seed(8))
    x_init = torch.randn(1, 1, 3, 6, generator=torch.Generator().manual_seed(9))
    with torch.inference_mode():
        a, b = (m.decode_window(window, steps=2, k=1, x_init=x_init) for m in (one, two))
    assert _rel(b, a) <= 1e-6
