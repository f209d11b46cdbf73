"""Model presets: names, round trip, the CPU-scale factors, building every preset."""

from __future__ import annotations

import json

import pytest
import torch

from biloc_core.errors import ConfigError
from biloc_core.models.registry import (
    CPU_PRESETS,
    DEPTH_FACTOR,
    PAPER_PRESETS,
    WIDTH_FACTOR,
    ModelConfig,
    build_model,
    get_config,
    preset_names,
)


def test_preset_names() -> None:
    assert list(PAPER_PRESETS) == ["diffloc", "reactnet", "binaryvit", "bhvit", "biloc", "bhvit-fp"]
    assert list(CPU_PRESETS) == [f"{n}-t" for n in PAPER_PRESETS]
    assert preset_names()[:6] == list(PAPER_PRESETS)
    with pytest.raises(ConfigError, match="known presets"):
        get_config("resnet")


def test_biloc_is_bhvit_architecture() -> None:
    a, b = get_config("biloc").to_dict(), get_config("bhvit").to_dict()
    a.pop("name"), b.pop("name")
    assert a == b


def test_bhvit_fp_is_bhvit_with_every_binary_site_real() -> None:
    """bhvit-fp: BHViT's network and the real decoder; its parameters are BHViT's but the binarizers' and the
    attention quantizers' (same names and shapes), and it has no binary site."""
    fp, bh = get_config("bhvit-fp-t"), get_config("bhvit-t")
    assert fp.backbone.kind == "bhvit" and fp.decoder == get_config("diffloc-t").decoder
    assert {k: v for k, v in fp.backbone.kwargs.items() if k not in bh.backbone.kwargs} == {
        "weight_mode": "real",
        "input_binarizer": "real",
        "qkv_binarizer": "real",
        "attn_quant": "none",
    }
    torch.manual_seed(0)
    fp_net, bh_net = build_model(fp).backbone, build_model(bh).backbone
    fp_shapes = {k: v.shape for k, v in fp_net.state_dict().items()}
    bh_shapes = {k: v.shape for k, v in bh_net.state_dict().items()}
    extra = set(bh_shapes) - set(fp_shapes)
    assert set(fp_shapes) < set(bh_shapes) and all(fp_shapes[k] == bh_shapes[k] for k in fp_shapes)
    assert {k.split(".")[-2] for k in extra} == {
        "binarize",
        "binarize_input",
        "bin_q",
        "bin_k",
        "bin_v",
        "attn_quantizer",
    }
    assert not any(getattr(m, "binary", False) for m in fp_net.modules())
    assert sum(getattr(m, "binary", False) for m in bh_net.modules()) > 20


@pytest.mark.parametrize("name", preset_names())
def test_round_trip(name: str) -> None:
    cfg = get_config(name)
    back = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.to_dict() == cfg.to_dict()


def test_cpu_presets_scale_by_the_same_factors() -> None:
    assert (WIDTH_FACTOR, DEPTH_FACTOR) == (1 / 8, 1 / 2)
    for name, paper in PAPER_PRESETS.items():
        small = CPU_PRESETS[f"{name}-t"]
        assert small.decoder.d_model == paper.decoder.d_model // 8
        assert small.decoder.ffn_dim == paper.decoder.ffn_dim // 8
        assert small.decoder.layers == paper.decoder.layers // 2
        assert small.decoder.heads == paper.decoder.heads and small.decoder.binary == paper.decoder.binary
        kw, pk = small.backbone.kwargs, paper.backbone.kwargs
        for key in ("dim", "mlp_dim", "stem_base", "stem_hidden"):
            if key in pk:
                assert kw[key] == pk[key] // 8
        for key in ("dims", "mlp_dims"):
            if key in pk:
                assert kw[key] == [v // 8 for v in pk[key]]
        if "depth" in pk:
            assert kw["depth"] == pk["depth"] // 2
        if "depths" in pk:
            assert kw["depths"] == [-(-v // 2) for v in pk["depths"]]
        assert kw.get("heads") == pk.get("heads")


def test_config_errors() -> None:
    d = get_config("diffloc-t").to_dict()
    d["backbone"]["kind"] = "resnet"
    with pytest.raises(ConfigError, match="backbone kind"):
        ModelConfig.from_dict(d)
    d = get_config("diffloc-t").to_dict()
    del d["decoder"]
    with pytest.raises(ConfigError, match="missing"):
        ModelConfig.from_dict(d)


@pytest.mark.parametrize("name", list(CPU_PRESETS))
def test_build_cpu_presets_and_train_step(name: str) -> None:
    """Every CPU-scale preset runs, and one training step gives every binary layer a non-zero gradient."""
    torch.manual_seed(0)
    model = build_model(get_config(name)).train()
    feats = model.window_features(torch.randn(2, 3, 5, 32, 512))
    assert feats.shape == (2, 3, model.feature_dim)
    out = model.loss({"features": feats, "poses": torch.randn(2, 3, 6)}, noise_samples=2)
    out["loss"].backward()
    for n, m in model.named_modules():
        if getattr(m, "binary", False) and isinstance(m, (torch.nn.Linear, torch.nn.Conv2d)):
            assert m.weight.grad is not None and m.weight.grad.abs().sum() > 0, n
    model.eval()
    with torch.no_grad():
        assert model.decode(feats, steps=2).shape == (2, 1, 6)
