"""Runtime fusion of the deploy model (biloc_core.deploy.fused) and its one-pass C RPReLU (kernels.rprelu)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from biloc_core import kernels as K
from biloc_core.deploy import binary_mac_share, decision_flips, fuse_runtime, to_deploy
from biloc_core.deploy import fused as fused_mod
from biloc_core.deploy.fused import _DepthwiseShifts, _FusedMLP, _FusedMSGDCBlock, _FusedSelfAttention
from biloc_core.errors import KernelError
from biloc_core.models.bhvit import ShiftBranches
from biloc_core.models.registry import build_model, get_config

pytestmark = pytest.mark.usefixtures("one_thread")


def _torch_rprelu(y, gamma, slope, zeta, res=None, affine=None):
    t = y if affine is None else y * affine[0] + affine[1]
    if res is not None:
        t = t + res.repeat(1, y.shape[1] // res.shape[1])
    u = t - gamma
    return torch.where(u >= 0, u, slope * u) + zeta


@pytest.mark.parametrize("m,c,p", [(1, 3, 3), (7, 64, 64), (5, 512, 64), (3, 24, 8)])
def test_rprelu_is_bit_equal_to_the_torch_ops(m: int, c: int, p: int) -> None:
    g = torch.Generator().manual_seed(m * c + p)
    y, res = torch.randn(m, c, generator=g), torch.randn(m, p, generator=g)
    gamma, slope, zeta, s, t = (torch.randn(c, generator=g) for _ in range(5))
    y[0, 0] = gamma[0] - res[0, 0]  # u == 0 exactly: the training rule keeps u (where(u >= 0, ...))
    params = (gamma.numpy(), slope.numpy(), zeta.numpy())
    for r, aff in [(None, None), (res, None), (res, (s, t)), (None, (s, t))]:
        ref = _torch_rprelu(y, gamma, slope, zeta, r, aff)
        out = K.rprelu(
            y.numpy().copy(),
            *params,
            res=None if r is None else r.numpy(),
            affine=None if aff is None else (aff[0].numpy(), aff[1].numpy()),
        )
        assert np.array_equal(out.view(np.uint32), ref.numpy().view(np.uint32))  # bit-equal, signed zeros included
    acc = torch.randn(m, c, generator=g)
    got = K.rprelu(y.numpy().copy(), *params, res=res.numpy(), out=acc.numpy().copy(), accumulate=True)
    assert torch.equal(torch.from_numpy(got), acc + _torch_rprelu(y, gamma, slope, zeta, res))
    inplace = y.numpy().copy()
    assert K.rprelu(inplace, *params, out=inplace) is inplace
    assert torch.equal(torch.from_numpy(inplace), _torch_rprelu(y, gamma, slope, zeta))


def test_rprelu_refuses_bad_operands() -> None:
    y = np.zeros((2, 6), np.float32)
    v = np.zeros(6, np.float32)
    with pytest.raises(KernelError, match="must divide"):
        K.rprelu(y, v, v, v, res=np.zeros((2, 4), np.float32))
    with pytest.raises(KernelError, match="C-contiguous"):
        K.rprelu(np.zeros((2, 6)), v, v, v)
    with pytest.raises(KernelError, match="accumulate"):
        K.rprelu(y, v, v, v, accumulate=True)
    with pytest.raises(KernelError, match="6 values"):
        K.rprelu(y, np.zeros(5, np.float32), v, v)


def test_depthwise_shifts_equal_the_rolls() -> None:
    torch.manual_seed(0)
    for hw, c in (((8, 32), 64), ((1, 4), 16)):
        ref = ShiftBranches(c, hw, (3, 5))
        for prm in ref.parameters():
            torch.nn.init.normal_(prm)
        fused = copy.deepcopy(ref)
        fused.__class__ = _DepthwiseShifts
        fused.build()
        x = torch.randn(2, hw[0] * hw[1], c)
        with torch.no_grad():
            a, b = ref(x), fused(x)
        assert float((a - b).abs().max()) <= 1e-5 * float(a.abs().max())


def _trained(name: str) -> torch.nn.Module:
    """Random weights moved off their initial values (LayerScales, RPReLU, biases, BN statistics all non-trivial)."""
    torch.manual_seed(0)
    model = build_model(get_config(name)).eval()
    with torch.no_grad():
        for n, p in model.named_parameters():
            if p.dim() == 1 and "weight" not in n:
                p.add_(0.05 * torch.randn_like(p))
        for mod in model.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.running_mean.normal_(0, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    return model


def test_the_class_swaps_are_the_docstring_table() -> None:
    """Every swap is original -> a subclass of it, and the module docstring's table lists exactly those pairs."""
    rows = [r for r in (line.split() for line in fused_mod.__doc__.splitlines()) if r[1:] and r[1].startswith("``_")]
    table = {r[0].strip("`"): r[1].strip("`") for r in rows}
    assert table == {a.__name__: b.__name__ for a, b in fused_mod.FUSED_CLASSES.items()}
    assert all(issubclass(b, a) and b is not a for a, b in fused_mod.FUSED_CLASSES.items())
    with pytest.raises(TypeError, match="expected a RPReLU"):
        fused_mod._swap(torch.nn.ReLU(), fused_mod.RPReLU)


def test_fusion_swaps_only_by_the_table() -> None:
    model = to_deploy(build_model(get_config("biloc-t")).eval(), fuse=False)
    before = {name: type(m) for name, m in model.named_modules()}
    fuse_runtime(model)
    swapped = {name: (before[name], type(m)) for name, m in model.named_modules() if name in before}
    changed = {pair for pair in swapped.values() if pair[0] is not pair[1]}
    table = fused_mod.FUSED_CLASSES.items()
    assert changed and all(any(issubclass(a, k) and b is v for k, v in table) for a, b in changed)
    assert {a for a, _ in changed} >= {fused_mod.BinarySelfAttention, fused_mod.RPReLU, fused_mod.Localizer}


@pytest.mark.parametrize("name", ["biloc-t", "binaryvit-t"])
def test_fused_runtime_equals_the_unfused_one(name: str) -> None:
    model = _trained(name)
    fused, plain = to_deploy(model), to_deploy(model, fuse=False)
    kinds = {type(m) for m in fused.modules()}
    assert _FusedSelfAttention in kinds and _FusedMLP in kinds  # the decoder is fused for every student
    if name == "biloc-t":
        assert {_FusedMSGDCBlock, _DepthwiseShifts} <= kinds
    state_f, state_p = fused.state_dict(), plain.state_dict()
    assert state_f.keys() == state_p.keys() and all(torch.equal(state_f[k], state_p[k]) for k in state_f)
    before = {k: v.clone() for k, v in state_f.items()}
    fuse_runtime(fused)  # idempotent
    assert all(torch.equal(before[k], v) for k, v in fused.state_dict().items())

    image = torch.randn(2, 5, 32, 512)
    window = torch.randn(1, 3, model.feature_dim)
    x_init = torch.randn(1, 2, 3, 6)

    def run(m: torch.nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        f = m.encode(image)
        return f, m.decode_window(window, steps=2, k=2, x_init=x_init)

    with torch.inference_mode():
        (fa, pa), (fb, pb) = run(plain), run(fused)
    assert float((fa - fb).norm() / fa.norm()) <= 1e-5
    assert float((pa - pb).norm() / pa.norm()) <= 1e-5
    flips, total = decision_flips(model, fused, run)  # the training model's decisions (hooks see every layer)
    assert total > 10_000 and flips / total <= 1e-5
    assert binary_mac_share(fused, lambda: run(fused)) == binary_mac_share(plain, lambda: run(plain))


def test_token_patch_merging_and_cached_time_embedding_equal_the_modules() -> None:
    from biloc_core.binary.layers import RealPatchMerging
    from biloc_core.deploy.fused import _CachedTimeEmbedding, _TokenPatchMerging
    from biloc_core.models.denoiser import TimeEmbedding

    torch.manual_seed(0)
    ref = RealPatchMerging(16, 32, (4, 8)).eval()
    for prm in ref.parameters():
        torch.nn.init.normal_(prm)
    fused = fuse_runtime(copy.deepcopy(ref))
    assert type(fused) is _TokenPatchMerging
    x = torch.randn(3, 32, 16)
    with torch.no_grad():
        a, b = ref(x), fused(x)
    assert a.shape == b.shape == (3, 8, 32) and float((a - b).norm() / a.norm()) <= 1e-6

    te = TimeEmbedding(16, 8)
    cached = fuse_runtime(copy.deepcopy(te))
    assert type(cached) is _CachedTimeEmbedding
    t1, t2 = torch.tensor([5, 5]), torch.tensor([7, 7])
    with torch.no_grad():
        first = cached(t1)
        assert torch.equal(first, te(t1)) and cached(t1) is first  # computed once, then kept
        assert torch.equal(cached(t2), te(t2)) and not torch.equal(cached(t2), first)
    fuse_runtime(cached)  # a new fusion drops the kept values
    assert cached.__dict__["_cache"] == {}
