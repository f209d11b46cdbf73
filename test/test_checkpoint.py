"""Checkpoints: safetensors only, exact round trip of model/optimizer/scheduler/RNG, atomic replace."""

from __future__ import annotations

import json
import random
import struct

import numpy as np
import pytest
import torch
from torch import nn

from biloc_core import safetensors_io
from biloc_core.checkpoint import Checkpoint, capture_rng, load_checkpoint, read_metadata, restore_rng, save_checkpoint
from biloc_core.errors import ModelFileError
from biloc_core.optim import WarmupCosine, build_adamw


def _setup(seed: int = 0):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 8), nn.Dropout(0.3), nn.Linear(8, 2))
    opt = build_adamw([model], lr=1e-2, weight_decay=0.01)
    sched = WarmupCosine(opt, total_steps=20, warmup_steps=3)
    return model, opt, sched


def _step(model, opt, sched, gen: torch.Generator) -> float:
    x = torch.randn(5, 4, generator=gen)
    loss = model(x).pow(2).mean()  # dropout draws from the global torch RNG
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    return loss.item()


def test_round_trip_continues_bit_identically(tmp_path) -> None:
    model, opt, sched = _setup()
    gen = torch.Generator().manual_seed(7)
    np_rng = np.random.default_rng(3)
    for _ in range(4):
        _step(model, opt, sched, gen)
    path = tmp_path / "ckpt.safetensors"
    save_checkpoint(
        path,
        Checkpoint(
            model=model.state_dict(),
            config={"train": {"lr": 0.01}},
            model_config={"preset": "x"},
            optimizer=opt.state_dict(),
            scheduler=sched.state_dict(),
            rng=capture_rng({"noise": gen}, np_rng),
            progress={"epoch": 1, "step": 4},
            extra={"pose_mean": torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)},
        ),
    )
    reference = [_step(model, opt, sched, gen) for _ in range(5)]
    ref_np = np_rng.random()
    ref_py = random.random()

    model2, opt2, sched2 = _setup(seed=99)
    torch.manual_seed(1234)
    gen2 = torch.Generator().manual_seed(0)
    np2 = np.random.default_rng(0)
    ck = load_checkpoint(path)
    model2.load_state_dict(ck.model)
    opt2.load_state_dict(ck.optimizer)
    sched2.load_state_dict(ck.scheduler)
    restore_rng(ck.rng, {"noise": gen2}, np2)
    resumed = [_step(model2, opt2, sched2, gen2) for _ in range(5)]
    assert resumed == reference  # bit-identical
    assert np2.random() == ref_np
    assert random.random() == ref_py
    assert ck.progress == {"epoch": 1, "step": 4}
    assert ck.config == {"train": {"lr": 0.01}} and ck.model_config == {"preset": "x"}
    assert ck.extra["pose_mean"].dtype == torch.float64
    assert ck.optimizer["param_groups"][0]["betas"] == (0.9, 0.999)


def test_file_is_plain_safetensors(tmp_path) -> None:
    model, opt, sched = _setup()
    path = tmp_path / "c.safetensors"
    save_checkpoint(path, Checkpoint(model=model.state_dict(), optimizer=opt.state_dict(), rng=capture_rng()))
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    assert header["__metadata__"]["format"] == "biloc-checkpoint/1"
    assert "model/0.weight" in header and "rng/torch" in header
    assert read_metadata(path)["progress"] == {}


def test_atomic_write_keeps_the_previous_file_on_failure(tmp_path, monkeypatch) -> None:
    model, _, _ = _setup()
    path = tmp_path / "c.safetensors"
    save_checkpoint(path, Checkpoint(model=model.state_dict(), progress={"epoch": 1}))
    before = path.read_bytes()

    def broken(tensors, filename, metadata=None):
        with open(filename, "wb") as fh:
            fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(safetensors_io, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, Checkpoint(model=model.state_dict(), progress={"epoch": 2}))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.safetensors"]


def test_bad_files_raise_model_file_error(tmp_path) -> None:
    with pytest.raises(ModelFileError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelFileError, match="safetensors"):
        load_checkpoint(bad)


def test_warmup_cosine_values() -> None:
    p = nn.Parameter(torch.zeros(2, 2))
    opt = torch.optim.AdamW([p], lr=1.0)
    s = WarmupCosine(opt, total_steps=10, warmup_steps=2, min_ratio=0.0)
    lrs = [opt.param_groups[0]["lr"]]
    for _ in range(10):
        s.step()
        lrs.append(opt.param_groups[0]["lr"])
    assert lrs[0] == pytest.approx(0.5) and lrs[1] == pytest.approx(1.0)
    assert lrs[6] == pytest.approx(0.5)  # halfway through the cosine (step 6 of 2..10)
    assert lrs[10] == pytest.approx(0.0, abs=1e-12)
