"""`biloc simulate` after a Ctrl-C: no half-written bag under a drive's name, the same command is refused with the
way out, and --overwrite writes the dataset again, identical to an uninterrupted run."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

import biloc_core.sim.generate as generate
from biloc_core.bags.reader import open_bag, topics
from biloc_core.cli import main


def _counts(bag: Path) -> dict[str, int]:
    with open_bag(bag) as reader:
        return {t.name: t.count for t in topics(reader)}


def test_interrupted_simulate_leaves_only_complete_bags_and_overwrite_continues(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "sim"
    argv = ["simulate", "--preset", "tiny", "--out", str(out), "--max-scans", "2", "--no-progress"]
    original = generate.simulate_drive
    calls: list[str] = []

    def ctrl_c_in_the_second_drive(world, plan, model, bag_path, *args):
        calls.append(plan.name)
        if len(calls) < 2:
            return original(world, plan, model, bag_path, *args)

        def on_scan(name: str, i: int, n: int) -> None:
            raise KeyboardInterrupt  # after the first scan of the second drive is written

        return original(world, plan, model, bag_path, *args[:3], on_scan)

    monkeypatch.setattr(generate, "simulate_drive", ctrl_c_in_the_second_drive)
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "biloc simulate: interrupted;" in err and "--overwrite" in err
    assert sorted(p.name for p in out.iterdir()) == ["train_00"]  # no val_00, no val_00.partial, no splits.yaml
    assert _counts(out / "train_00")["/velodyne_points"] == 2
    monkeypatch.undo()

    assert main(argv) == 2  # the same command is refused, with the way out
    err = capsys.readouterr().err
    assert "already holds the drive bags ['train_00']" in err and "--overwrite" in err
    assert main(argv + ["--overwrite"]) == 0
    splits = yaml.safe_load((out / "splits.yaml").read_text())
    assert splits["train"] == ["train_00"] and splits["validation"] == ["val_00"] and splits["test"] == ["test_00"]
    assert sorted(p.name for p in out.iterdir()) == ["splits.yaml", "test_00", "train_00", "val_00"]
    for name in ("train_00", "val_00", "test_00"):
        assert _counts(out / name)["/velodyne_points"] == 2
    assert main(argv) == 2  # a complete dataset: refused without --overwrite
    assert "already holds a sim-town dataset" in capsys.readouterr().err
