"""Student backbones at CPU-small widths: shapes, eval determinism, gradients into every binary layer,
the range-image adaptations (azimuth-only wrap-around, windows per stage) and the factory."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from biloc_core.binary.layers import BinaryMatmul
from biloc_core.errors import ConfigError
from biloc_core.models.bhvit import BHVIT_OPTIONS, MSGDC, MSMHA, BHViT, shift_channel_mix_w, shift_mean_w
from biloc_core.models.binaryvit import BinaryViT, avg_pool_w_circular
from biloc_core.models.reactnet_vit import ReActNetViT
from biloc_core.models.students import STUDENT_KINDS, build_student_backbone

pytestmark = pytest.mark.usefixtures("one_thread")


SMALL: dict[str, dict] = {
    "reactnet": dict(dim=32, depth=2, heads=2, mlp_dim=64),
    "binaryvit": dict(dims=(8, 16, 32, 64), depths=(1, 1, 1, 1), heads=(1, 1, 2, 2), mlp_dims=(32, 64, 64, 128)),
    "bhvit": dict(dims=(8, 16, 32, 64), depths=(1, 1, 1, 1), heads=(1, 1, 2, 2), mlp_dims=(32, 64, 64, 128)),
}
VARIANTS = [
    ("reactnet", {}),
    ("binaryvit", {}),
    ("bhvit", {}),
    ("bhvit", {"real_merging": False, "input_binarizer": "eq1", "qkv_binarizer": "eq1", "weight_mode": "eq2"}),
]


def _image(batch: int = 2, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 5, 32, 512, generator=g)


@pytest.mark.parametrize("kind, extra", VARIANTS)
def test_shape_determinism_and_gradients(kind, extra):
    torch.manual_seed(0)
    model = build_student_backbone(kind, **SMALL[kind], **extra)
    x = _image(3)
    model.train()
    calls: list[BinaryMatmul] = []
    hooks = [
        m.register_forward_hook(lambda m, i, o: calls.append(m)) for m in model.modules() if isinstance(m, BinaryMatmul)
    ]
    y = model(x)
    for h in hooks:
        h.remove()
    assert y.shape == (3, model.feature_dim) and torch.isfinite(y).all()
    assert len(calls) > 0
    y.square().mean().backward()
    binary = [(n, m) for n, m in model.named_modules() if getattr(m, "binary", False) and hasattr(m, "weight")]
    assert len(binary) > 0
    for name, mod in binary:
        assert mod.weight.grad is not None and mod.weight.grad.abs().sum() > 0, name
    for name, p in model.named_parameters():
        if "attn_quantizer" in name:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    # one optimiser step changes the output
    model.eval()
    with torch.no_grad():
        before = model(x)
    torch.optim.SGD(model.parameters(), lr=0.1).step()
    with torch.no_grad():
        after, again, first = model(x), model(x), model(x[:1])
    assert not torch.allclose(before, after)
    assert torch.equal(after, again)
    np.testing.assert_allclose(first.numpy(), after[:1].numpy(), rtol=1e-5, atol=1e-5)


def test_feature_dims_and_paper_scale_layout():
    assert ReActNetViT(**SMALL["reactnet"]).feature_dim == 32
    vit = BinaryViT(**SMALL["binaryvit"])
    assert vit.grids == [(8, 32), (4, 16), (2, 8), (1, 4)]
    bh = BHViT(**SMALL["bhvit"])
    assert bh.grids == [(8, 32), (4, 16), (2, 8), (1, 4)] and bh.feature_dim == 64
    assert isinstance(bh.stages[0][0].mixer, MSGDC) and isinstance(bh.stages[2][0].mixer, MSMHA)
    # stage 3: 2 x 4 windows on the 2 x 8 grid; stage 4: one 1 x 4 window (global attention)
    assert bh.stages[2][0].mixer.window == (2, 4) and bh.stages[2][0].mixer.n_windows == 2
    assert bh.stages[3][0].mixer.window == (1, 4) and bh.stages[3][0].mixer.n_windows == 1


def test_input_checks_and_factory_errors():
    model = ReActNetViT(**SMALL["reactnet"])
    with pytest.raises(ConfigError, match=r"expected a range image batch \(B, 5, 32, 512\)"):
        model(torch.randn(1, 4, 32, 512))
    with pytest.raises(ConfigError, match="must be one of"):
        build_student_backbone("bnn")
    with pytest.raises(ConfigError, match="bad arguments"):
        build_student_backbone("bhvit", width=3)
    with pytest.raises(ConfigError, match="must tile"):
        BHViT(**{**SMALL["bhvit"], "windows": ((4, 8), (2, 8), (2, 3), (1, 4))})
    with pytest.raises(ConfigError, match="K/V reduction"):
        BinaryViT(**{**SMALL["binaryvit"], "kv_reductions": ((3, 4), (2, 2), (1, 1), (1, 1))})
    with pytest.raises(ConfigError, match="one entry per stage"):
        BinaryViT(**{**SMALL["binaryvit"], "depths": (1, 1)})
    assert sorted(STUDENT_KINDS) == ["bhvit", "binaryvit", "reactnet"]


def test_shifts_roll_along_azimuth_only():
    g = torch.arange(2 * 4 * 3 * 6, dtype=torch.float64).reshape(2, 4, 3, 6)
    ref = sum(np.roll(g.numpy(), s, axis=3) for s in (-1, 0, 1)) / 3
    np.testing.assert_allclose(shift_mean_w(g, 3).numpy(), ref)
    mixed = shift_channel_mix_w(g, 1).numpy()
    np.testing.assert_array_equal(mixed[:, :2], g.numpy()[:, :2])
    np.testing.assert_array_equal(mixed[:, 2:3], np.roll(g.numpy()[:, 2:3], 1, axis=3))
    np.testing.assert_array_equal(mixed[:, 3:], np.roll(g.numpy()[:, 3:], -1, axis=3))
    # circular azimuth pooling wraps: the first column averages the last, itself and the second
    pooled = avg_pool_w_circular(g, 3).numpy()
    np.testing.assert_allclose(pooled[..., 0], (g.numpy()[..., -1] + g.numpy()[..., 0] + g.numpy()[..., 1]) / 3)


def test_msgdc_is_azimuth_equivariant():
    torch.manual_seed(1)
    mixer = MSGDC(8).eval()
    x = torch.randn(2, 8, 4, 16)
    with torch.no_grad():
        a = mixer(torch.roll(x, 3, dims=3))
        b = torch.roll(mixer(x), 3, dims=3)
        c = mixer(torch.roll(x, 1, dims=2))
        d = torch.roll(mixer(x), 1, dims=2)
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-5)
    assert not torch.allclose(c, d, atol=1e-3)  # elevation is zero-padded, not wrapped


def test_msmha_window_split_merge_round_trip():
    att = MSMHA(8, 2, (2, 8), (2, 4), BHVIT_OPTIONS, 0.0)
    g = torch.randn(3, 8, 2, 8)
    w = att._split(g)
    assert w.shape == (3 * 2, 8, 8)
    assert torch.equal(w[1, 0], g[0, :, 0, 4])  # window 1 of sample 0 starts at column 4
    assert torch.equal(att._merge(w, 3), g)
