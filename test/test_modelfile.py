"""Model files: safetensors + JSON metadata round trip; corrupt and foreign files raise ModelFileError."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file, save_file

from biloc_core.errors import ModelFileError
from biloc_core.modelfile import ModelInfo, load_model, read_model_info, save_model
from biloc_core.models.poses import PoseStats
from biloc_core.models.registry import build_model, get_config
from biloc_core.projection import ProjectionConfig
from biloc_core.sensors import get_sensor


def _info(name: str = "bhvit-t") -> ModelInfo:
    proj = ProjectionConfig.for_sensor("hdl32e")
    return ModelInfo(
        model=get_config(name),
        projection=proj,
        extrinsic_t=(0.1, 0.0, 1.8),
        extrinsic_q=(1.0, 0.0, 0.0, 0.0),
        stamp_convention="end",
        pose_stats=PoseStats((5735480.03, 620014.66, -110.65), (391.38, 253.58, 2.61)),
        map_origin=(5735000.0, 620000.0, 0.0),
        scan_period_s=0.1,
        ddim_steps=15,
        hypotheses=4,
        training_data={"bags": ["train_00"], "sha256": "ab" * 32},
    )


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = build_model(get_config("bhvit-t"))
    model.train()
    model.window_features(torch.randn(2, 3, 5, 32, 512))  # move BatchNorm running stats off their init
    model.eval()
    path = tmp_path / "model.safetensors"
    save_model(path, model, _info())
    return model, path


def test_round_trip_identical_outputs(saved) -> None:
    model, path = saved
    loaded, info = load_model(path)
    assert info == _info()
    assert info.pose_stats.mean[0] == 5735480.03  # float64 survives JSON
    assert loaded.ddim_steps == 15 and loaded.hypotheses == 4 and loaded.pose_stats == info.pose_stats
    assert not loaded.training
    x = torch.randn(3, 5, 32, 512)
    with torch.no_grad():
        fa, fb = model.encode(x), loaded.encode(x)
        torch.testing.assert_close(fa, fb, rtol=0, atol=0)
        g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
        a = model.decode(fa[None], steps=3, k=4, generator=g())
        torch.testing.assert_close(a, loaded.decode(fb[None], steps=3, generator=g()), rtol=0, atol=0)
    assert read_model_info(path) == info
    assert info.projection == ProjectionConfig.for_sensor("hdl32e")
    assert info.sensor == "hdl32e" and info.ring_elevations_deg == get_sensor("hdl32e").ring_elevations_deg


def test_missing_truncated_and_foreign_files(tmp_path, saved) -> None:
    _, path = saved
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model(tmp_path / "nope.safetensors")
    data = path.read_bytes()
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError):
        load_model(bad)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x80\x04pickle-ish bytes that are not safetensors")
    with pytest.raises(ModelFileError, match="not a readable safetensors"):
        load_model(junk)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(ModelFileError, match="biloc-model/1"):
        load_model(foreign)


def _rewrite(path, tmp_path, meta_edit=None, tensor_edit=None):
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        meta = dict(fh.metadata())
    tensors = load_file(str(path))
    doc = json.loads(meta["biloc"])
    if meta_edit:
        meta_edit(doc)
    if tensor_edit:
        tensor_edit(tensors)
    out = tmp_path / "edited.safetensors"
    save_file(tensors, str(out), metadata={"format": meta["format"], "biloc": json.dumps(doc)})
    return out


def test_invalid_metadata_and_tensors(tmp_path, saved) -> None:
    _, path = saved
    cases = [
        (lambda d: d.pop("scan_period_s"), "lacks the fields"),
        (lambda d: d.update(stamp_convention="middle"), "stamp_convention"),
        (lambda d: d["extrinsic"].update(q=[1.0, 1.0, 0.0, 0.0]), "unit quaternion"),
        (lambda d: d["pose_stats"].update(std=[1.0, 0.0, 1.0]), "pose_stats"),
        (lambda d: d["model"]["backbone"].update(kind="resnet"), "architecture"),
        (lambda d: d["projection"].update(row_mode="columns"), "projection"),
        (lambda d: d.update(ddim_steps=0), "ddim_steps"),
    ]
    for edit, match in cases:
        with pytest.raises(ModelFileError, match=match):
            load_model(_rewrite(path, tmp_path, meta_edit=edit))
    with pytest.raises(ModelFileError, match="missing"):
        load_model(_rewrite(path, tmp_path, tensor_edit=lambda t: t.pop(next(iter(t)))))
    k = "denoiser.input_proj.weight"
    with pytest.raises(ModelFileError, match="expects"):
        load_model(_rewrite(path, tmp_path, tensor_edit=lambda t: t.update({k: torch.zeros(3, 3)})))
    other = replace(_info(), model=get_config("diffloc-t"))
    with pytest.raises(ModelFileError, match="do not match"):
        load_model(_rewrite(path, tmp_path, meta_edit=lambda d: d.update(model=other.model.to_dict())))


def test_info_validation() -> None:
    with pytest.raises(ModelFileError, match="scan_period_s"):
        replace(_info(), scan_period_s=0.0)
    with pytest.raises(ModelFileError, match="map_origin"):
        replace(_info(), map_origin=(1.0, 2.0))
