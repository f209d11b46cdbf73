"""Cost counting: hand-checkable modules, a check against torch's FLOP counter, BiLoc's Table 1."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from biloc_core.binary.layers import BinaryLinear, BinaryMatmul
from biloc_core.cli import main
from biloc_core.complexity import TABLE1, count_macs, count_params, measure_model, measure_preset
from biloc_core.models.ops import Matmul
from biloc_core.models.registry import CPU_PRESETS, build_model, get_config


class _Enc(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(4, 8, 3, padding=1, groups=2)
        self.fc = nn.Linear(4, 3)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.conv(x).sum() + self.fc(y).sum()


class _Dec(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.blin = BinaryLinear(8, 4)
        self.mm = Matmul()
        self.bmm = BinaryMatmul(planes=3)

    def forward(self, z: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return self.blin(z).sum() + self.mm(a, b).sum() + self.bmm(a, b).sum()


class _Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.backbone = _Enc()
        self.denoiser = _Dec()


def test_hand_checked_counts() -> None:
    toy = _Toy()
    with count_macs(toy) as c:
        toy.backbone(torch.randn(1, 4, 6, 6), torch.randn(2, 5, 4))
        toy.denoiser(torch.randn(7, 8), torch.randn(2, 3, 4), torch.randn(1, 4, 5))
    conv = 1 * 8 * 6 * 6 * (4 // 2) * 3 * 3  # 5184
    fc = 2 * 5 * 3 * 4  # 120
    assert c.real == {"encoder": conv + fc, "decoder": 2 * 3 * 4 * 5}
    assert c.binary == {"decoder": 7 * 4 * 8 + 3 * (2 * 3 * 4 * 5)}  # BinaryLinear + 3-plane BinaryMatmul
    assert c.executed == conv + fc + 2 * 3 * 4 * 5 + 7 * 4 * 8 + 2 * 3 * 4 * 5
    p = count_params(toy)
    assert p.binary == {"decoder": 8 * 4}
    assert p.real == {
        "encoder": 8 * 2 * 9 + 8 + 4 * 3 + 3,
        "decoder": sum(q.numel() for q in toy.denoiser.parameters()) - 32,
    }


def test_counts_each_call_and_nothing_outside() -> None:
    toy = _Toy()
    x, y = torch.randn(1, 4, 6, 6), torch.randn(1, 4)
    toy.backbone(x, y)  # outside the context: not counted
    with count_macs(toy) as c:
        toy.backbone(x, y)
        toy.backbone(x, y)
    assert c.real["encoder"] == 2 * (8 * 36 * 18 + 12)
    with count_macs(toy) as c2:
        pass
    assert c2.real == {} and c2.executed == 0


@pytest.mark.parametrize("name", list(CPU_PRESETS))
def test_hook_counts_match_flop_counter(name: str) -> None:
    """Hook MACs (every product once) x 2 = torch's FlopCounterMode FLOPs of the same forward, within 1%."""
    torch.manual_seed(0)
    model = build_model(get_config(name)).eval()
    imgs = torch.randn(1, 5, 32, 512)
    x_init = torch.randn(1, 2, 3, 6)

    def run() -> None:
        with torch.no_grad():
            f = model.encode(imgs)
            model.decode(f.expand(3, -1)[None], steps=2, k=2, x_init=x_init)

    with count_macs(model) as c:
        run()
    flop_counter = FlopCounterMode(display=False)
    with flop_counter:
        run()
    traced = flop_counter.get_total_flops()
    assert traced > 0
    assert abs(2 * c.executed - traced) / traced < 0.01, (2 * c.executed, traced)


def test_report_of_a_cpu_preset_is_consistent() -> None:
    r = measure_preset("bhvit-t")
    d = r.to_dict()
    assert d["params_m"] == pytest.approx(d["encoder"]["params_m"] + d["decoder"]["params_m"], abs=2e-4)
    assert d["ops_g"] == pytest.approx(d["encoder"]["ops_g"] + d["decoder"]["ops_g"], abs=2e-4)
    # per scan: the encoder once instead of three times, the same ten decoder steps
    assert d["scan_ops_g"] == pytest.approx(d["encoder"]["ops_g"] / 3 + d["decoder"]["ops_g"], abs=2e-4)
    assert d["memory_mb"] == pytest.approx(
        (32 * sum(r.params_real.values()) + sum(r.params_binary.values())) / 8e6, abs=1e-4
    )
    model = build_model(get_config("bhvit-t"))
    steps15 = measure_model(model, steps=15)
    assert steps15.ops_g(part="decoder") == pytest.approx(1.5 * r.ops_g(part="decoder"), rel=1e-6)


def test_paper_scale_diffloc_reproduces_table1() -> None:
    d = measure_preset("diffloc").to_dict()  # meta device: shapes only
    params, ops = TABLE1["diffloc"]
    assert abs(d["params_m"] - params) / params < 0.01
    assert abs(d["ops_g"] - ops) / ops < 0.01
    assert d["decoder"]["params_m"] == pytest.approx(17.27, abs=0.01)
    assert 25.0 < d["encoder"]["ops_g"] / 3 < 26.0  # ~25.6 G per frame
    assert d["decoder"]["ops_g"] == pytest.approx(0.516, abs=0.01)  # ten denoiser steps ~0.5 G


def test_paper_scale_binary_decoder_cost() -> None:
    """The students' decoder, by hand: 8 layers x (4 d^2 + 2 d ffn) binary weights, 3 tokens x 10 steps."""
    r = measure_preset("bhvit")
    d = r.to_dict()
    dm, ffn, layers = 512, 1024, 8
    bops = 10 * 3 * layers * (4 * dm * dm + 2 * dm * ffn)  # linears
    bops += 10 * layers * 4 * (2 * 3 * 3 * (dm // 4))  # Q K^T and A V per head (1-bit attention matrix)
    assert r.window_binary_macs["decoder"] == bops
    assert d["decoder"]["params_binary"] == layers * (4 * dm * dm + 2 * dm * ffn)
    first = (126 + 128 + 512 + 1) * dm  # input projection [pose, time, feature, flag] -> d_model stays real
    flops = 10 * 3 * (first + dm * 128 + 128 * 6) + 10 * (256 * 128 + 128 * 128)  # + head, time embedding
    assert r.window_real_macs["decoder"] == flops
    # BHViT / BiLoc: 3.01 M memory-equivalent parameters (Table 1)
    assert abs(d["params_m"] - TABLE1["bhvit"][0]) / TABLE1["bhvit"][0] < 0.10


def test_cli_json(capsys) -> None:
    assert main(["complexity", "--json", "--presets", "diffloc-t", "bhvit-t", "biloc-t"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"diffloc-t", "bhvit-t", "biloc-t"}
    for v in out.values():
        assert {"params_m", "ops_g", "memory_mb", "scan_ops_g", "encoder", "decoder"} <= set(v)
    assert out["bhvit-t"] == out["biloc-t"]
    # relative costs of the CPU scale follow the paper scale: the real model costs far more than a student
    assert out["diffloc-t"]["ops_g"] > 100 * out["bhvit-t"]["ops_g"]
    assert main(["complexity", "--presets", "nope"]) == 2
