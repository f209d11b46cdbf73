"""`biloc train` on a YAML recipe: results folder, overrides, resume, and recipe errors."""

from __future__ import annotations

import json

import pytest
import yaml

from biloc_core.cli import main

from synthetic_drives import tiny_recipe, write_drive

pytestmark = pytest.mark.usefixtures("one_thread")


def test_train_cli_runs_a_recipe_and_resumes(tmp_path, capsys) -> None:
    write_drive(tmp_path / "drive_a", 24)
    recipe = tiny_recipe(["drive_a"], epochs=2, max_steps_per_epoch=2)  # bag path relative to the recipe
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(recipe))
    run = tmp_path / "run"
    argv = ["train", "--config", str(tmp_path / "r.yaml"), "--out", str(run), "--no-progress"]
    widen = ["--set", "train.noise_scale=1.0"]  # the exposure-bias noise widening, end to end
    assert main(argv + ["--epochs-now", "1", "--set", "train.lr=0.002"] + widen) == 0
    assert "1 epochs, 2 steps" in capsys.readouterr().out
    used = yaml.safe_load((run / "config.yaml").read_text())
    assert used["train"]["lr"] == 0.002 and used["root"] == str(tmp_path)
    assert used["train"]["noise_scale"] == 1.0
    assert main(argv) == 2  # the run exists: refuses without --resume
    assert "--resume" in capsys.readouterr().err
    assert main(argv + ["--resume"] + widen) == 2  # another recipe than the run was started with
    assert "train.lr: 0.002 -> 0.001" in capsys.readouterr().err
    assert main(argv + ["--resume", "--set", "train.lr=0.002"] + widen) == 0
    assert "2 epochs, 4 steps" in capsys.readouterr().out
    steps = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in steps if r["kind"] == "step"] == [1, 2, 3, 4]


def test_train_cli_reports_recipe_errors(tmp_path, capsys) -> None:
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"train": {"lr": "fast"}}))
    assert main(["train", "--config", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "train.lr: expected a number" in capsys.readouterr().err
    (tmp_path / "bad2.yaml").write_text(yaml.safe_dump({"trian": {}}))
    assert main(["train", "--config", str(tmp_path / "bad2.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "unknown config keys ['trian']" in capsys.readouterr().err
