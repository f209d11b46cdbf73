"""The packed deploy model: export, reload, same outputs as the eval-mode training model, every binary MAC in C."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from biloc_core.cli import main
from biloc_core.complexity import count_macs, count_params
from biloc_core.deploy import binary_mac_share, decision_flips, export_deploy, load_deploy, to_deploy
from biloc_core.errors import ModelFileError
from biloc_core.modelfile import ModelInfo, save_model
from biloc_core.models.localizer import Localizer
from biloc_core.models.poses import PoseStats
from biloc_core.models.registry import build_model, get_config
from biloc_core.projection import ProjectionConfig

STUDENTS = ["reactnet-t", "binaryvit-t", "bhvit-t", "biloc-t"]


pytestmark = pytest.mark.usefixtures("one_thread")


def _info(name: str) -> ModelInfo:
    return ModelInfo(
        model=get_config(name),
        projection=ProjectionConfig.for_sensor("hdl32e"),
        extrinsic_t=(0.0, 0.0, 1.8),
        extrinsic_q=(1.0, 0.0, 0.0, 0.0),
        stamp_convention="end",
        pose_stats=PoseStats((1.0, 2.0, 3.0), (4.0, 5.0, 6.0)),
        map_origin=(0.0, 0.0, 0.0),
        scan_period_s=0.1,
        ddim_steps=3,
        hypotheses=1,
    )


def _briefly_trained(name: str) -> Localizer:
    """One optimizer step on a random frame: quantizers initialised, BatchNorm statistics and weights moved."""
    torch.manual_seed(0)
    model = build_model(get_config(name))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model.train()
    feats = model.encode(torch.randn(1, 5, 32, 512)).reshape(1, 1, -1).repeat(1, 3, 1)
    noise = model.denoiser(torch.randn(1, 3, 6), torch.tensor([50]), feats)
    loss = feats.pow(2).mean() + noise.pow(2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()
    return model.eval()


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / a.norm().clamp_min(1e-12))


def _rounding_bound(run: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, floor: float) -> float:
    """Tolerance for ``run(x)`` against another runtime: ``floor``, or twice the largest relative change of the
    training model's own ``run`` under relative perturbations of its input of 1e-6 (float32 rounding) if larger.

    A decode of several steps passes binary decisions from step to step: where rounding moves a value across a
    threshold, the decision flips, and the training model then differs from ITSELF by that much (on a Zen 4, a
    1e-7 perturbation moves a briefly trained biloc-t's 3-step decode by 5e-3), so no runtime can be closer.
    A wrong step (schedule, clamp, a misplaced scale) still moves the output by far more. The sensitivity itself
    must stay small (<= 1e-2), or the comparison would say nothing."""
    gen = torch.Generator().manual_seed(123)
    with torch.inference_mode():
        ref = run(x)
        sens = max(_rel(ref, run(x * (1 + 1e-6 * torch.randn(x.shape, generator=gen)))) for _ in range(4))
    assert sens <= 1e-2, f"the decode is too sensitive to rounding ({sens:.1e}) for a comparison to mean anything"
    return max(floor, 2 * sens)


@pytest.mark.parametrize("name", STUDENTS)
def test_deploy_matches_training_model(name: str, tmp_path: Path) -> None:
    model = _briefly_trained(name)
    path = tmp_path / f"{name}.deploy.safetensors"
    export_deploy(model, _info(name), path)
    dm, info = load_deploy(path)
    assert info.model == get_config(name) and dm.ddim_steps == 3 and dm.pose_stats == info.pose_stats

    image = torch.randn(1, 5, 32, 512)
    window = torch.randn(1, 3, model.feature_dim)
    x_init = torch.randn(1, 1, 3, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        p_train = model.decode_window(window, steps=3, k=1, x_init=x_init)
        p_dep = dm.decode_window(window, steps=3, k=1, x_init=x_init)
    assert _rel(p_train, p_dep) <= 1e-4

    # one encoding + one denoiser step: same outputs, every binary MAC in the C kernels, (almost) no flipped signs
    outs: dict[str, torch.Tensor] = {}

    def run(m: torch.nn.Module) -> None:
        outs[f"{id(m)}"] = m.encode(image)
        m.decode_window(window, steps=1, k=1, x_init=x_init)

    flips, total = decision_flips(model, dm, run)
    assert total > 50_000 and flips / total <= 1e-5
    assert _rel(outs[f"{id(model)}"], outs[f"{id(dm)}"]) <= 1e-4
    in_c, in_torch = binary_mac_share(dm, lambda: run(dm))
    with torch.no_grad(), count_macs(model) as counted:
        run(model)
    assert in_torch == 0 and in_c == sum(counted.binary.values()) > 0


def test_full_precision_twin_deploys_with_its_layers_real(tmp_path: Path) -> None:
    """bhvit-fp-t's real-mode binary-class layers stay torch layers (no sign packing): same outputs, no kernel MAC."""
    model = _briefly_trained("bhvit-fp-t")
    path = tmp_path / "fp.deploy.safetensors"
    export_deploy(model, _info("bhvit-fp-t"), path)
    dm, _ = load_deploy(path)
    image = torch.randn(1, 5, 32, 512)
    with torch.no_grad():
        assert _rel(model.encode(image), dm.encode(image)) <= 1e-5
    assert not any(type(m).__name__.startswith("Kernel") for m in dm.modules())
    assert binary_mac_share(dm, lambda: dm.encode(image)) == (0, 0)


def test_paper_scale_file_size_within_ten_percent_of_memory_figure(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_model(get_config("biloc")).eval()
    size = export_deploy(model, _info("biloc"), tmp_path / "biloc.safetensors")
    params = count_params(model)
    memory = (32 * sum(params.real.values()) + sum(params.binary.values())) / 8
    assert abs(size / memory - 1) <= 0.10


def test_cli_export_from_model_file_and_foreign_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = _briefly_trained("biloc-t")
    src, out = tmp_path / "model.safetensors", tmp_path / "deploy.safetensors"
    save_model(src, model, _info("biloc-t"))
    assert main(["export", "--checkpoint", str(src), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["file_bytes"] == out.stat().st_size and summary["preset"] == "biloc-t"
    dm, _ = load_deploy(out)
    images = torch.randn(1, 5, 32, 512)
    with torch.no_grad():
        assert _rel(model.encode(images), dm.encode(images)) <= 1e-4
        assert _rel(to_deploy(model).encode(images), dm.encode(images)) == 0.0
    with pytest.raises(ModelFileError, match="expected a deploy file of format"):
        load_deploy(src)
    with pytest.raises(ModelFileError, match="does not exist"):
        load_deploy(tmp_path / "missing.safetensors")


def test_cli_bench_model_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "model", "--presets", "biloc-t", "--real-preset", "diffloc-t", "--steps", "1", "-k", "2"]
    assert main([*argv, "--repeats", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    variants = {(r["preset"], r["variant"], r["basis"]) for r in res["rows"]}
    assert variants == {
        (p, v, b)
        for p, v in [("diffloc-t", "fp32"), ("biloc-t", "fake-quant"), ("biloc-t", "deploy")]
        for b in ("paper", "node")
    }
    deploy = [r for r in res["rows"] if r["variant"] == "deploy"]
    assert all(r["binary_macs_in_kernels_share"] == 1.0 and r["p99_ms"] >= r["p50_ms"] > 0 for r in deploy)
