"""Recipe schema: round trip, dotted names, overrides, typed errors, and the shipped recipes load."""

from __future__ import annotations

from pathlib import Path

import pytest

from biloc_core.config import RunConfig, load_config
from biloc_core.errors import ConfigError
from biloc_core.train import cache_settings_from, model_config_from

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_round_trip_and_dotted_names() -> None:
    cfg = RunConfig.from_dict({"train": {"lr": 2e-4, "epochs": 3}, "aux": {"enabled": True, "lambda1": 1}})
    assert cfg.train.lr == 2e-4 and cfg.aux.lambda1 == 1.0 and isinstance(cfg.aux.lambda1, float)
    assert RunConfig.from_dict(cfg.to_dict()) == cfg
    flat = cfg.flat()
    assert flat["train.lr"] == 2e-4 and flat["aux.stop_fraction"] == 0.4 and flat["augment.translate_m"][0] == [-5, 5]
    cfg2 = cfg.with_overrides(["train.lr=1e-3", "data.bags=[a, b]", "model.overrides.decoder={layers: 2}"])
    assert cfg2.train.lr == 1e-3 and cfg2.data.bags == ["a", "b"]
    assert cfg2.model.overrides == {"decoder": {"layers": 2}}


def test_errors_name_the_dotted_key() -> None:
    with pytest.raises(ConfigError, match=r"unknown config keys \['lr'\] in aux"):
        RunConfig.from_dict({"aux": {"lr": 1}})
    with pytest.raises(ConfigError, match="train.epochs: expected an integer"):
        RunConfig.from_dict({"train": {"epochs": 2.5}})
    with pytest.raises(ConfigError, match="train.stage must be one of"):
        RunConfig.from_dict({"train": {"stage": "pupil"}})
    with pytest.raises(ConfigError, match="augment.label_mode"):
        RunConfig.from_dict({"augment": {"label_mode": "whatever"}})
    with pytest.raises(ConfigError, match="unknown config key 'train.lrr'"):
        RunConfig().with_overrides(["train.lrr=1"])
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        RunConfig().with_overrides(["train.lr"])


@pytest.mark.parametrize(
    "name,preset,steps,epochs,batch",
    [("oxford", "diffloc", 10, 200, 50), ("nclt", "diffloc", 15, 200, 50), ("simtown", "diffloc-t", 10, 20, 16)],
)
def test_shipped_recipes(name: str, preset: str, steps: int, epochs: int, batch: int) -> None:
    cfg = load_config(CONFIG / f"{name}.yaml")
    assert cfg.root == str(CONFIG)
    m = model_config_from(cfg)
    assert m.name == preset and m.diffusion.ddim_steps == steps
    assert cfg.train.epochs == epochs and cfg.train.batch_size == batch and cfg.train.lr == 1e-3
    assert (
        cfg.aux.lambda1 == 0.8
        and cfg.aux.lambda2 == 0.05
        and round(cfg.aux.stop_fraction * cfg.train.epochs) == (round(0.4 * epochs))
    )
    assert cache_settings_from(cfg).projection.row_mode == "ring"
    student = cfg.with_overrides(["train.stage=student", "model.preset=biloc-t", "model.overrides={}"])
    assert model_config_from(student).backbone.kind == "bhvit"
