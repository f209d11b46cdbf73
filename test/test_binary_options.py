"""The binary options travel as one frozen BinaryOptions: one set of defaults, checked values, flat keys in model
configurations (files written before the class existed keep loading with the same layers)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from biloc_core.binary.layers import BinaryConv2d, BinaryLinear
from biloc_core.binary.options import DEFAULT_OPTIONS, OPTION_NAMES, BinaryOptions, fold_options
from biloc_core.errors import ConfigError
from biloc_core.inference import load_localizer
from biloc_core.models.bhvit import BHVIT_OPTIONS, BHViT
from biloc_core.models.binaryvit import BINARYVIT_OPTIONS
from biloc_core.models.reactnet_vit import REACTNET_OPTIONS
from biloc_core.models.registry import build_model, get_config
from biloc_core.models.teacher import TeacherEncoder

REPO = Path(__file__).resolve().parents[1]
#: the options each network's constructor defaulted to before BinaryOptions (an independent record of them)
BEFORE = {
    "bhvit": BinaryOptions("centred", "rsign", "rsign", "2bit", "bn"),
    "binaryvit": BinaryOptions("centred", "rsign", "rsign", "1bit", "bn"),
    "reactnet_vit": BinaryOptions("centred", "rsign", "rsign", "1bit", "bn"),
}
MODEL_FILES = [REPO / "test/data/model_format1_before_seam.safetensors"] + sorted(
    (REPO / "docs/results").glob("*/models/*.safetensors")
)


def test_one_set_of_defaults_and_checked_values() -> None:
    assert DEFAULT_OPTIONS == BinaryOptions("ste", "eq1", "eq1", "1bit", "bn")
    assert OPTION_NAMES == ("weight_mode", "input_binarizer", "qkv_binarizer", "attn_quant", "norm")
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT_OPTIONS.norm = "ln"  # type: ignore[misc]
    for field, bad, msg in [
        ("weight_mode", "dorefa", "weight mode must be one of"),
        ("input_binarizer", "sign", "input binarizer must be one of"),
        ("qkv_binarizer", "none", "or be 'real'"),
        ("attn_quant", "3bit", "attention quantizer must be one of"),
        ("norm", "gn", "token norm must be one of"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            BinaryOptions(**{field: bad})
    assert DEFAULT_OPTIONS.with_(norm="ln") == BinaryOptions(norm="ln")
    assert BinaryOptions.from_mapping({"attn_quant": "2bit", "dims": [1]}, BHVIT_OPTIONS) == BHVIT_OPTIONS
    assert BinaryOptions.from_mapping(BINARYVIT_OPTIONS.to_dict()) == BINARYVIT_OPTIONS
    ours = {"bhvit": BHVIT_OPTIONS, "binaryvit": BINARYVIT_OPTIONS, "reactnet_vit": REACTNET_OPTIONS}
    assert ours == BEFORE


def test_flat_configuration_keys_fold_over_the_networks_own_options() -> None:
    args = fold_options(BHViT, {"dims": (8, 16), "input_binarizer": "eq1"})
    assert args == {"dims": (8, 16), "options": BHVIT_OPTIONS.with_(input_binarizer="eq1")}
    assert fold_options(TeacherEncoder, {"dim": 8}) == {"dim": 8}  # no binary options
    fp = build_model(get_config("bhvit-fp-t"))  # weight / input / qkv "real", attention "none" as flat keys
    assert fp.backbone.stages[2][0].mixer.attention.attn_quantizer is None
    assert all(not m.binary for m in fp.modules() if isinstance(m, (BinaryLinear, BinaryConv2d)))
    vit = build_model(get_config("binaryvit-t"))
    assert (
        vit.backbone.stages[0][0].mlp.fc1.weight_mode == "centred" and vit.backbone.merges[0].conv.weight_mode == "ste"
    )
    with pytest.raises(ConfigError, match="takes no argument 'weight_modes'"):
        cfg = get_config("bhvit-t")
        bad = dataclasses.replace(cfg.backbone, kwargs={**cfg.backbone.kwargs, "weight_modes": "ste"})
        build_model(dataclasses.replace(cfg, backbone=bad))


@pytest.mark.parametrize("path", MODEL_FILES, ids=lambda p: p.name if p.parent.name == "data" else p.parents[1].name)
def test_files_written_before_keep_their_layers(path: Path) -> None:
    """A file loads, and every binary layer of the network its configuration builds (what the deploy runtime is
    converted from) has the options the configuration names: flat keys over the network's own options, the
    decoder's over the one set of defaults."""
    assert len(MODEL_FILES) >= 7
    _, info = load_localizer(path)
    model = build_model(info.model)
    kw = info.model.backbone.kwargs
    kind = info.model.backbone.kind
    enc = BinaryOptions.from_mapping(kw, BEFORE[kind]) if kind in BEFORE else None
    dec = BinaryOptions.from_mapping(info.model.decoder.binary_options)
    layers = 0
    for name, m in model.named_modules():
        mode = getattr(m, "weight_mode", None)
        if mode is None or name.endswith(("binarize", "binarize_input")):
            continue
        want = dec if name.startswith("denoiser.") else enc
        layers += 1
        if "mixer.convs" in name:  # MSGDC's convs: the shared binarizer ran first
            assert mode == want.weight_mode, name
        elif ".merges." in name and "conv_weight_mode" in kw:
            assert mode == kw["conv_weight_mode"], name
        else:
            assert (mode, m.input_binarizer) == (want.weight_mode, want.input_binarizer), name
    assert layers > 0 or (info.model.backbone.kind == "teacher" and not info.model.decoder.binary)
