"""`biloc bench kernels`: the layer shapes come from the real model and the report adds up."""

from __future__ import annotations

import json

import pytest
import torch

from biloc_core.cli import main
from biloc_core.complexity import count_macs
from biloc_core.kernels.benchmark import collect_shapes
from biloc_core.models.registry import build_model, get_config

PRESET = "biloc-t"


def test_shapes_cover_every_binary_mac_of_a_frame_and_a_decode_step() -> None:
    torch.manual_seed(0)
    model = build_model(get_config(PRESET)).eval()
    with count_macs(model) as counted:  # the cost table's own counter sees the same forward passes
        shapes = collect_shapes(PRESET, 1, model=model)
    want = sum(counted.binary.values())
    assert sum(s.bit_macs * s.calls for s in shapes) == want > 0
    assert {s.kind for s in shapes} == {"linear", "conv", "qk", "attn_v"}
    assert {s.part for s in shapes} == {"encoder", "decoder"}


def test_cli_json_report_adds_up(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "kernels", "--preset", PRESET, "--steps", "1", "--repeats", "1", "--min-time", "0", "--json"]
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["preset"] == PRESET and res["ddim_steps"] == 1 and len(res["layers"]) > 10
    layers = res["layers"]
    assert res["total_kernel_ms"] == pytest.approx(sum(r["kernel_us"] * r["calls"] for r in layers) / 1e3)
    assert res["speedup_vs_fp32"] == pytest.approx(res["total_fp32_ms"] / res["total_kernel_ms"])
    assert res["speedup_vs_bf16"] == pytest.approx(res["total_bf16_ms"] / res["total_kernel_ms"])
    assert res["fraction_of_peak"] == pytest.approx(res["achieved_bit_macs_per_s"] / res["peak_bit_macs_per_s"])
    assert res["peak_bit_macs_per_s"] == max(res["stream_bit_macs_per_s"].values())
    assert res["bit_macs"] == sum(r["bit_macs"] * r["calls"] for r in layers)
    assert res["kernel_path"] in res["available_paths"]
