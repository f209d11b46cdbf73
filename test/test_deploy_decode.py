"""The whole DDIM decode as ONE C call (deploy.fused._KernelDecode, kernels.DecoderPlan, csrc/bk_decode.c)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from test_deploy import STUDENTS, _briefly_trained, _info, _rel, _rounding_bound
from test_deploy_trunk import _assert_exact_decisions_all_in_c, _calls, _decoder_variant

from biloc_core import kernels as K
from biloc_core.deploy import decision_flips, export_deploy, load_deploy, to_deploy
from biloc_core.deploy.fused import _FusedLocalizer, _KernelBlocks, _KernelDecode
from biloc_core.errors import ConfigError, KernelError
from biloc_core.models.denoiser import PoseDenoiser
from biloc_core.models.localizer import Localizer
from biloc_core.models.registry import build_model, get_config

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("name", STUDENTS)
def test_whole_decode_is_one_c_call_equal_to_the_training_model(name: str) -> None:
    model = _briefly_trained(name)
    dm, per_step = to_deploy(model), to_deploy(model, decode=False)
    assert isinstance(dm, _FusedLocalizer) and isinstance(dm, Localizer) and isinstance(dm.kernel_decode, _KernelDecode)
    assert type(per_step) is Localizer and not hasattr(per_step, "kernel_decode")
    assert dm.state_dict().keys() == per_step.state_dict().keys()  # the decode call adds no parameters or buffers

    window = torch.randn(2, 3, model.feature_dim, generator=torch.Generator().manual_seed(1))
    x_init = torch.randn(2, 3, 3, 6, generator=torch.Generator().manual_seed(2))  # B = 2 windows, K = 3
    calls = _calls(dm, (_KernelDecode, _KernelBlocks, PoseDenoiser))
    with torch.inference_mode():
        one = [m.decode_window(window, steps=1, k=3, x_init=x_init) for m in (dm, per_step, model)]
        p_dec = dm.decode_window(window, steps=3, k=3, x_init=x_init)
        p_step = per_step.decode_window(window, steps=3, k=3, x_init=x_init)
    assert calls == {"kernel_decode": 2}  # one C call per decode: no denoiser module, no per-step trunk call
    # one step (no chain of binary decisions): the real parts agree to float rounding
    assert _rel(one[2], one[0]) <= 1e-5 and _rel(one[1], one[0]) <= 1e-5
    # three steps: as close to the per-step runtime as the training model is to itself under rounding
    assert _rel(p_step, p_dec) <= _rounding_bound(lambda w: model.decode_window(w, 3, 3, x_init=x_init), window, 1e-3)
    assert not torch.equal(one[0], x_init.reshape(one[0].shape))  # x_init is not modified in place ...
    assert torch.equal(x_init, torch.randn(2, 3, 3, 6, generator=torch.Generator().manual_seed(2)))  # ... at all

    x1 = torch.randn(1, 1, 3, 6, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        p1_train, p1_dec = (m.decode_window(window[:1], steps=3, k=1, x_init=x1) for m in (model, dm))
        # the generator path draws x_T as the training model does
        g_dec = dm.decode_window(window, steps=2, k=2, generator=torch.Generator().manual_seed(9))
        g_train = model.decode_window(window, steps=2, k=2, generator=torch.Generator().manual_seed(9))
        x_g = torch.randn(4, 3, 6, generator=torch.Generator().manual_seed(9)).reshape(2, 2, 3, 6)
        assert torch.equal(g_dec, dm.decode_window(window, steps=2, k=2, x_init=x_g))
        # decode() returns the newest frame
        assert torch.equal(dm.decode(window, steps=2, k=2, x_init=x_g), g_dec[:, :, -1])
    assert _rel(p1_train, p1_dec) <= _rounding_bound(
        lambda w: model.decode_window(w, 3, 1, x_init=x1), window[:1], 1e-4
    )
    gen9 = lambda w: model.decode_window(w, 2, 2, generator=torch.Generator().manual_seed(9))  # noqa: E731
    assert _rel(g_train, g_dec) <= _rounding_bound(gen9, window, 1e-3)
    # features that need gradients take the torch path of Localizer.decode_window (the C call has no backward)
    p_grad = dm.decode_window(window.clone().requires_grad_(), steps=1, k=3, x_init=x_init)
    assert p_grad.requires_grad and _rel(p_grad.detach(), one[0]) <= 1e-5
    with pytest.raises(ConfigError):
        dm.decode_window(window, steps=0, k=1)
    with pytest.raises(ConfigError):
        dm.decode_window(window, steps=2, k=2, x_init=x1)
    with pytest.raises(ConfigError):
        dm.decode_window(window[:, :2], steps=2, k=1)

    image = torch.randn(2, 5, 32, 512, generator=torch.Generator().manual_seed(6))

    def run(m: torch.nn.Module, steps: int = 2) -> None:
        m.encode(image)
        m.decode_window(window[:1], steps=steps, k=2, x_init=x_init[:1, :2])

    # the encode and the first step: every decision as in training, but for float rounding at a threshold
    flips, total = decision_flips(model, dm, lambda m: run(m, steps=1))
    assert total > 200_000 and flips / total <= 1e-5
    # the decode's taps, step after step. The first step's x0 estimate divides by sqrt(alpha_bar_T) and so
    # magnifies float rounding ~100 x into the second step's inputs (1e-6 -> 2e-4 relative on a Zen 4), where a
    # value at 1e-5 of its scale from its threshold can flip and carry through the following layers (6 of
    # 21,504 decisions there); a wrong step or misplaced tap would flip a large share
    _assert_exact_decisions_all_in_c(model, dm, per_step, run, max_flip_rate=1e-3)
    assert not dm.kernel_decode.record_taps and dm.kernel_decode.taps == []


def _plan_inputs(dm: torch.nn.Module, m: int, steps: int) -> tuple[np.ndarray, ...]:
    dec = dm.kernel_decode
    temb, coef = dec._schedule(steps)
    gen = torch.Generator().manual_seed(11)
    z = torch.randn(m, 3, dm.feature_dim, generator=gen).numpy()
    x = torch.randn(m, 3, 6, generator=gen).numpy()
    return z, x, temb, coef


def test_every_dispatch_path_gives_the_same_decode() -> None:
    model = _briefly_trained("biloc-t")
    dm = to_deploy(model)
    plan = dm.kernel_decode.plan
    z, x, temb, coef = _plan_inputs(dm, 5, 3)
    ref = plan.run(z, x.copy(), temb, coef, path="scalar")
    assert np.isfinite(ref).all() and not np.array_equal(ref, x)
    for path in K.available_paths():  # binary products are integers: every path gives the same bits
        assert np.array_equal(plan.run(z, x.copy(), temb, coef, path=path), ref), path
    # the plan equals the module path (the localizer's own decode on those x_T)
    with torch.inference_mode():
        out = dm.kernel_decode(torch.from_numpy(z), torch.from_numpy(x), 3)
    assert np.array_equal(out.numpy(), plan.run(z, x.copy(), temb, coef))
    # taps: the trunk's taps of every step, in step order
    sizes = plan.tap_sizes(5, 3)
    taps = np.full(3 * sum(map(sum, sizes)), np.nan, np.float32)
    assert np.array_equal(plan.run(z, x.copy(), temb, coef, taps), ref) and np.isfinite(taps).all()
    with pytest.raises(KernelError):
        plan.run(z, x.copy(), temb, coef, np.empty(5, np.float32))  # taps too small
    with pytest.raises(KernelError):
        plan.run(z[:, :, :-1].copy(), x.copy(), temb, coef)
    with pytest.raises(KernelError):
        plan.run(z, x.copy(), temb[:, :-1].copy(), coef)
    with pytest.raises(KernelError):
        plan.run(z, x.astype(np.float64), temb, coef)
    with pytest.raises(KernelError):
        plan.run(z, x.copy(), temb, coef, path="no-such-path")


def test_decoder_plan_checks_its_weights() -> None:
    model = _briefly_trained("biloc-t")
    dm = to_deploy(model)
    den = dm.denoiser
    lin1, ln, _, lin2 = den.head
    real = {
        "freqs": den.pose_embed.freqs.numpy(), "time_dim": den.time_embed.out_dim, "feat": den.feature_dim,
        "pivot_flag": True, "w_in": den.input_proj.weight.detach().numpy(),
        "b_in": den.input_proj.bias.detach().numpy(), "w_h1": lin1.weight.detach().numpy(),
        "b_h1": lin1.bias.detach().numpy(), "ln_g": ln.weight.detach().numpy(), "ln_b": ln.bias.detach().numpy(),
        "ln_eps": ln.eps, "w_h2": lin2.weight.detach().numpy(), "b_h2": lin2.bias.detach().numpy(),
    }  # fmt: skip
    plan = K.DecoderPlan(den.kernel_trunk.plan, real)
    z, x, temb, coef = _plan_inputs(dm, 2, 2)
    assert np.array_equal(plan.run(z, x.copy(), temb, coef), dm.kernel_decode.plan.run(z, x.copy(), temb, coef))
    with pytest.raises(KernelError):
        K.DecoderPlan(den.kernel_trunk.plan, {**real, "pivot_flag": False})  # w_in then has one column too many
    with pytest.raises(KernelError):
        K.DecoderPlan(den.kernel_trunk.plan, {**real, "b_h2": real["b_h2"][:5]})
    with pytest.raises(KernelError):
        K.DecoderPlan(K.TransformerPlan([]), real)  # no trunk layers


@pytest.mark.parametrize("options", [{"attn_quant": "2bit", "layerscale_init": 0.1}, {"layerscale_init": 0.5}])
def test_whole_decode_handles_2bit_attention_and_layerscales(options: dict[str, object]) -> None:
    model = _decoder_variant(options)
    dm, per_step = to_deploy(model), to_deploy(model, decode=False)
    assert isinstance(dm.kernel_decode, _KernelDecode)
    window = torch.randn(1, 3, model.feature_dim, generator=torch.Generator().manual_seed(1))
    x_init = torch.randn(1, 2, 3, 6, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        outs = [m.decode_window(window, steps=1, k=2, x_init=x_init) for m in (dm, per_step, model)]
    assert _rel(outs[1], outs[0]) <= 1e-5 and _rel(outs[2], outs[0]) <= 1e-5


def test_fuse_runtime_again_rebuilds_or_removes_the_decode_call() -> None:
    from biloc_core.deploy import fuse_runtime

    model = _briefly_trained("binaryvit-t")
    dm = to_deploy(model)
    first = dm.kernel_decode
    window = torch.randn(1, 3, model.feature_dim, generator=torch.Generator().manual_seed(1))
    x_init = torch.randn(1, 1, 3, 6, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        before = dm.decode_window(window, steps=2, k=1, x_init=x_init)
        fuse_runtime(dm)  # idempotent: a fresh decode call with the same weights
        assert isinstance(dm.kernel_decode, _KernelDecode) and dm.kernel_decode is not first
        assert torch.equal(dm.decode_window(window, steps=2, k=1, x_init=x_init), before)
        fuse_runtime(dm, decode=False)  # back to one trunk call per step
        assert type(dm) is Localizer and "kernel_decode" not in dm._modules
        assert _rel(before, dm.decode_window(window, steps=2, k=1, x_init=x_init)) <= 1e-5


def test_x0_prediction_carries_into_the_deploy_file_and_its_c_decode(tmp_path) -> None:
    model = _briefly_trained("biloc-t")
    cfg = get_config("biloc-t")
    cfg = replace(cfg, diffusion=replace(cfg.diffusion, prediction="x0"))
    x0_model = build_model(cfg).eval()
    x0_model.load_state_dict(model.state_dict())  # the same weights, their output read as the pose
    path = tmp_path / "biloc-t.deploy.safetensors"
    export_deploy(x0_model, replace(_info("biloc-t"), model=cfg), path)
    dm, info = load_deploy(path)
    assert info.model.diffusion.prediction == "x0" and dm.prediction == "x0"
    assert isinstance(dm.kernel_decode, _KernelDecode)
    gen = torch.Generator().manual_seed(8)
    window = torch.randn(2, 3, model.feature_dim, generator=gen)
    x_init = torch.randn(2, 2, 3, 6, generator=gen)
    with torch.inference_mode():
        one = [m.decode_window(window, steps=1, k=2, x_init=x_init) for m in (x0_model, dm, model)]
        three = [m.decode_window(window, steps=3, k=2, x_init=x_init) for m in (x0_model, dm)]
        # one step returns the head's output itself: the pose, not (x_T - sqrt(1 - a) eps) / sqrt(a)
        head = x0_model.denoiser(x_init.reshape(4, 3, 6), torch.full((4,), 99), window.repeat_interleave(2, 0))
    assert _rel(one[0], one[1]) <= 1e-5 and _rel(three[0], three[1]) <= 1e-3
    assert _rel(one[1], head.reshape(one[1].shape)) <= 1e-5
    assert _rel(one[1], one[2]) > 0.1  # the eps model's decode of the same weights is another pose


def test_x0_clip_and_feature_standardisation_carry_into_the_deploy_file(tmp_path) -> None:
    model = _briefly_trained("biloc-t")
    cfg = get_config("biloc-t")
    cfg = replace(cfg, diffusion=replace(cfg.diffusion, x0_clip=0.4))  # tight: the clamp bites at every step
    clipped = build_model(cfg).eval()
    clipped.load_state_dict(model.state_dict())
    assert clipped.x0_clip == 0.4
    gen = torch.Generator().manual_seed(4)
    mean, std = torch.randn(model.feature_dim, generator=gen), 0.5 + torch.rand(model.feature_dim, generator=gen)
    clipped.denoiser.set_feature_standardisation(mean, std, preserve=False)
    path = tmp_path / "biloc-t.deploy.safetensors"
    export_deploy(clipped, replace(_info("biloc-t"), model=cfg), path)
    dm, info = load_deploy(path)
    assert info.model.diffusion.x0_clip == 0.4 and dm.x0_clip == 0.4
    assert isinstance(dm.kernel_decode, _KernelDecode)  # folded standardisation: the whole decode stays in C
    assert bool((dm.denoiser.feature_inv_std == 1).all())
    window = 2.0 * torch.randn(2, 3, model.feature_dim, generator=gen) + mean
    x_init = 3.0 * torch.randn(2, 2, 3, 6, generator=gen)
    with torch.inference_mode():
        one = [m.decode_window(window, steps=1, k=2, x_init=x_init) for m in (clipped, dm)]
        three = [m.decode_window(window, steps=3, k=2, x_init=x_init) for m in (clipped, dm, model)]
    bound = _rounding_bound(lambda w: clipped.decode_window(w, 3, 2, x_init=x_init), window, 1e-3)
    assert _rel(one[0], one[1]) <= 1e-5 and _rel(three[0], three[1]) <= bound  # 3 steps: as test_whole_decode_...
    for out in (*one, three[0], three[1]):
        assert float(out[..., :3].abs().max()) <= 0.4 + 1e-6 and float(out[..., 3:].abs().max()) <= math.pi / 2 + 1e-6
    assert float(three[2][..., :3].abs().max()) > 0.4  # the unclipped model's estimate leaves those bounds
    with pytest.raises(KernelError, match="clip"):
        dm.kernel_decode.plan.run(*_plan_inputs(dm, 1, 2), clip=np.ones(5, np.float32))
    with pytest.raises(ValueError, match="bitkernels"):  # a negative bound reaches the C core's check
        dm.kernel_decode.plan.run(*_plan_inputs(dm, 1, 2), clip=-np.ones(6, np.float32))
