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
    argv = ["bench", "kernels", "--preset", PRESET, "--steps", "1", "--repeats", "1", "--min-time", "0.001", "--json"]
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


def _tiny_deploy():
    from biloc_core.deploy import to_deploy

    torch.manual_seed(0)
    return to_deploy(build_model(get_config(PRESET)).eval())


def test_core_profile_times_nested_parts_of_a_decode_and_nothing_outside() -> None:
    import numpy as np

    from biloc_core import kernels as K

    dm = _tiny_deploy()
    plan = dm.kernel_decode.plan
    temb, coef = dm.kernel_decode._schedule(2)
    rng = np.random.default_rng(0)
    z = rng.standard_normal((4, 3, plan.feat)).astype(np.float32)
    x = rng.standard_normal((4, 3, 6)).astype(np.float32)
    plan.run(z, x.copy(), temb, coef)  # outside a profile: not counted
    with K.profile() as idle:
        pass
    assert set(idle) == set(K.PROFILE_SLOTS) and all(v == 0.0 for v in idle.values())
    with K.profile() as prof:
        plan.run(z, x.copy(), temb, coef)
    binary = prof["binary_linear"] + prof["binary_attention"]
    assert prof["binary_linear"] > 0 and prof["binary_attention"] > 0
    assert prof["decode"] >= prof["trunk"] >= binary  # nested intervals of one clock
    assert prof["binary_conv"] == prof["blocks"] == 0.0  # no encoder stage ran
    with K.profile() as enc:
        with torch.inference_mode():
            dm.encode(torch.zeros(1, 5, 32, 512))
    assert enc["blocks"] > 0 and enc["blocks"] >= enc["binary_linear"] > 0 and enc["decode"] == 0.0


def test_scan_cost_parts_add_up_per_path() -> None:
    from biloc_core import kernels as K
    from biloc_core.deploy.scan_cost import PATH_STREAM, scan_cost, scan_cost_lines

    dm = _tiny_deploy()
    paths = K.available_paths()[-1:]  # the best path only: seconds on any machine
    res = scan_cost(dm, steps=2, ks=(1, 2), node_k=2, repeats=2, paths=paths, peak_runs=3)
    assert list(res["paths"]) == paths and res["cpu"]
    for path, row in res["paths"].items():
        s = row["stream"]
        assert s["variant"] == PATH_STREAM[path] and s["min_bit_macs_per_s"] <= s["median_bit_macs_per_s"]
        assert s["median_bit_macs_per_s"] <= s["max_bit_macs_per_s"] and s["min_bit_macs_per_s"] > 0
        for k, d in row["decode"].items():
            assert d["binary_bit_macs"] == dm.kernel_decode.plan.binary_macs(int(k), 3, 2) > 0
            assert d["c_call_ms"] == pytest.approx(d["binary_ms"] + d["trunk_real_ms"] + d["outside_trunk_real_ms"])
            assert d["binary_ms"] == pytest.approx(d["binary_linear_ms"] + d["binary_attention_ms"])
            assert d["binary_ms"] > 0
            assert d["binary_fraction_of_stream"] == pytest.approx(
                d["binary_bit_macs_per_s"] / s["median_bit_macs_per_s"]
            )
            assert d["trunk_real_ms"] >= 0 and d["outside_trunk_real_ms"] >= 0
        assert row["encode"]["profile_ms"]["blocks"] > 0
        assert row["node_basis"]["p50_ms"] > 0 and row["paper_basis"]["p50_ms"] > 0
    assert len(scan_cost_lines(res)) == 1 + len(paths) * (3 + 2)  # stream, encode, 2 decodes, bases per path


def test_cli_bench_model_deploy_only_with_parts(capsys: pytest.CaptureFixture[str]) -> None:
    from biloc_core import kernels as K

    argv = ["bench", "model", "--presets", PRESET, "--steps", "1", "-k", "2", "--repeats", "2", "--deploy-only"]
    assert main([*argv, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {(r["preset"], r["variant"]) for r in res["rows"]} == {(PRESET, "deploy")}  # no fp32 / fake-quant rows
    assert res["cpu"] and res["kernel_path"] == K.resolve_path(None)
    sc = res["scan_cost"][PRESET]
    assert list(sc["paths"]) == [p for p in K.available_paths() if p != "scalar"]
    assert all(set(row["decode"]) == {"1", "2", "4"} for row in sc["paths"].values())
    assert main([*argv, "--no-parts", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scan_cost"] == {}
