"""The one safetensors reader / writer (checkpoints, model files, deploy files): atomic, durable, checked (a failed
write keeping the previous file: test_checkpoint)."""

from __future__ import annotations

import os
import stat

import pytest
import torch

from biloc_core import safetensors_io
from biloc_core.errors import ModelFileError


def test_write_is_durable_readable_and_world_readable(tmp_path, monkeypatch) -> None:
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    path = tmp_path / "sub" / "f.safetensors"
    size = safetensors_io.write_file(path, {"w": torch.arange(6.0).reshape(2, 3)}, {"format": "x/1", "a": "[1, 2]"})
    assert size == path.stat().st_size > 0
    assert len(synced) == 2  # the file before the rename, then its directory
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    meta = safetensors_io.read_metadata(path, ("y/1", "x/1"), "model file")
    assert meta == {"format": "x/1", "a": "[1, 2]"}
    assert safetensors_io.json_entry(meta, "a", path) == [1, 2]
    assert torch.equal(safetensors_io.read_tensors(path)["w"], torch.arange(6.0).reshape(2, 3))
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.safetensors"]


def test_reads_refuse_missing_corrupt_and_foreign_files(tmp_path) -> None:
    with pytest.raises(ModelFileError, match="deploy file .* does not exist"):
        safetensors_io.read_metadata(tmp_path / "none.safetensors", "x/1", "deploy file")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not safetensors")
    with pytest.raises(ModelFileError, match="not a readable safetensors file"):
        safetensors_io.read_metadata(bad, "x/1", "checkpoint")
    with pytest.raises(ModelFileError, match="not a readable safetensors file"):
        safetensors_io.read_tensors(bad)
    other = tmp_path / "other.safetensors"
    safetensors_io.write_file(other, {"w": torch.zeros(1)}, {"format": "pt", "j": "{no json"})
    with pytest.raises(ModelFileError, match="expected a checkpoint of format 'x/1', found 'pt'"):
        safetensors_io.read_metadata(other, "x/1", "checkpoint")
    with pytest.raises(ModelFileError, match=r"one of \('x/1', 'y/1'\)"):
        safetensors_io.read_metadata(other, ("x/1", "y/1"), "model file")
    meta = safetensors_io.read_metadata(other, "pt", "model file")
    for key in ("j", "missing"):
        with pytest.raises(ModelFileError, match=f"the '{key}' metadata entry is missing or not JSON"):
            safetensors_io.json_entry(meta, key, other)
