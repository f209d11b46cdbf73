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


def _step_losses(run) -> list[float]:
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if r["kind"] == "step"]


def test_student_is_the_same_on_a_cold_or_warm_cache_and_resumes_exactly_before_its_first_checkpoint(
    tmp_path, capsys, monkeypatch
) -> None:
    import biloc_core.train as train_module

    write_drive(tmp_path / "drive_a", 24)
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(tiny_recipe(["drive_a"], epochs=1, max_steps_per_epoch=2)))
    assert (
        main(["train", "--config", str(tmp_path / "t.yaml"), "--out", str(tmp_path / "teacher"), "--no-progress"]) == 0
    )
    student = tiny_recipe(["drive_a"], stage="student", epochs=2, max_steps_per_epoch=2)
    student["aux"] = {"enabled": True, "stop_fraction": 0.5}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(student))
    base = [
        "train",
        "--config",
        str(tmp_path / "s.yaml"),
        "--no-progress",
        "--set",
        f"train.teacher={tmp_path / 'teacher'}",
    ]
    capsys.readouterr()
    # A: cold cache (frames and teacher features built in this call); B: the same run on A's warm cache
    assert main(base + ["--out", str(tmp_path / "a")]) == 0
    assert main(base + ["--out", str(tmp_path / "b"), "--set", f"data.cache_dir={tmp_path / 'a' / 'cache'}"]) == 0
    cold = _step_losses(tmp_path / "a")
    assert len(cold) == 4 and _step_losses(tmp_path / "b") == cold

    # C: Ctrl-C at the end of epoch 0, before the first checkpoint is written; --resume then starts anew on the
    # now warm cache and gives the uninterrupted run's losses
    def interrupt(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "save_checkpoint", interrupt)
    capsys.readouterr()
    assert main(base + ["--out", str(tmp_path / "c")]) == 130
    err = capsys.readouterr().err
    assert "biloc train: interrupted;" in err and "plus --resume" in err
    assert not (tmp_path / "c" / "checkpoint.safetensors").exists() and len(_step_losses(tmp_path / "c")) == 2
    monkeypatch.undo()
    assert main(base + ["--out", str(tmp_path / "c"), "--resume"]) == 0
    assert "holds no checkpoint yet; starting a new run there" in capsys.readouterr().err
    assert _step_losses(tmp_path / "c") == cold
    # a finished run: --resume says so and how to train longer; a larger train.epochs is refused with the way out
    assert main(base + ["--out", str(tmp_path / "a"), "--resume"]) == 0
    assert "had already finished its 2 epochs" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "a"), "--resume", "--set", "train.epochs=3"]) == 2
    err = capsys.readouterr().err
    assert "train.epochs: 2 -> 3" in err and "not extended in place" in err and "another --out" in err
    # an auxiliary objective whose stop epoch rounds to 0 warns (and trains)
    short = ["--out", str(tmp_path / "d"), "--set", "train.epochs=1", "--set", "aux.stop_fraction=0.4"]
    assert main(base + short) == 0
    assert "warning: aux.stop_fraction 0.4 of train.epochs 1 rounds to epoch 0" in capsys.readouterr().err


def test_progress_bars_do_not_flood_a_log_and_every_long_command_takes_no_progress(monkeypatch) -> None:
    import io

    from biloc_core.cli import build_parser
    from biloc_core.cli.progress import progress_bar

    log = io.StringIO()  # not a terminal
    monkeypatch.setattr("sys.stderr", log)
    with progress_bar(total=5000, unit="scan") as bar:
        for _ in range(5000):
            bar.update(1)
    redraws = log.getvalue().count("\r") + log.getvalue().count("\n")
    assert 1 <= redraws <= 3 and "5000/5000" in log.getvalue()  # the first and the final line, not 5000
    log.truncate(0)
    with progress_bar(True, total=10) as bar:
        bar.update(10)
    assert log.getvalue() == ""
    parser = build_parser()
    for argv in (
        ["train", "--config", "c.yaml", "--out", "o"],
        ["simulate", "--out", "o"],
        ["evaluate", "--model", "m", "--bags", "b", "--out", "o"],
        ["convert", "nclt", "--root", "r", "--date", "2012-01-22", "--out", "o"],
        ["convert", "oxford", "--root", "r", "--split", "test", "--out", "o"],
        ["convert", "bag", "--src", "s", "--out", "o"],
        ["experiment", "paper", "--out", "o"],
    ):
        assert parser.parse_args(argv + ["--no-progress"]).no_progress is True


def test_recipe_paths_data_and_preset_overrides_follow_the_command_line(tmp_path) -> None:
    import os

    from biloc_core.config import load_config, resolve_path
    from biloc_core.models.registry import get_config
    from biloc_core.sim.generate import plan_drives
    from biloc_core.sim.presets import get_sim_preset
    from biloc_core.sim.world import build_world
    from biloc_core.train import model_config_from

    from conftest import REPO

    recipe = REPO / "config" / "simtown.yaml"
    # the bags config/simtown.yaml names are the ones `biloc simulate --preset standard` writes
    cfg = load_config(recipe)
    plans = plan_drives(build_world(0), get_sim_preset("standard"), 0)
    names = {split: [p.name for p in plans if p.split == split] for split in ("train", "validation")}
    assert [os.path.basename(b) for b in cfg.data.bags] == names["train"]
    assert [os.path.basename(b) for b in cfg.data.val_bags] == names["validation"]
    # recipe paths resolve from the recipe's folder; command-line paths from the working directory
    assert resolve_path(cfg, cfg.data.bags[0]) == str(REPO / "data" / "simtown-standard" / "train_00")
    sets = ["train.teacher=runs/teacher", "data.val_bags=[v0, /abs/v1]", "train.lr=0.002"]
    cli = load_config(recipe, sets, cwd=tmp_path)
    assert resolve_path(cli, cli.train.teacher) == str(tmp_path / "runs" / "teacher")
    assert cli.data.val_bags == [str(tmp_path / "v0"), "/abs/v1"] and cli.train.lr == 0.002
    # --data DIR: its splits.yaml replaces the recipe's bags; the shared frame cache goes to DIR/cache
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "splits.yaml").write_text(yaml.safe_dump({"train": ["a", "b"], "validation": ["v"]}))
    data = load_config(recipe, [], data_dir=tmp_path / "d")
    assert data.data.bags == [str(tmp_path / "d" / "a"), str(tmp_path / "d" / "b")]
    assert data.data.val_bags == [str(tmp_path / "d" / "v")] and data.data.cache_dir == str(tmp_path / "d" / "cache")
    # the teacher's backbone settings apply to its preset only: a student keeps its preset's backbone
    assert model_config_from(cfg).backbone.kwargs["stem"] == "patch"
    for student in ("biloc-t", "bhvit-t", "reactnet-t"):
        chosen = load_config(recipe, [f"model.preset={student}"])
        assert model_config_from(chosen).backbone == get_config(student).backbone
