"""Bad input through every subcommand: one line ``biloc X: error: ...`` (or argparse's usage error), exit 2, never a
traceback; outcomes that should be refused are refused before any work starts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from biloc_core.bags.writer import BagWriter
from biloc_core.cli import main

from synthetic_drives import T0, tiny_recipe, write_drive

pytestmark = pytest.mark.usefixtures("one_thread")

S = 1_000_000_000


def write_bag_without_clouds(path: Path) -> None:
    """A bag with odometry and tf_static but no PointCloud2 (what a LaserScan-only or packet bag looks like)."""
    with BagWriter(path) as w:
        w.write_tf_static(T0, [("base_link", "velodyne", np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))])
        q = np.array([1.0, 0.0, 0.0, 0.0])
        for k in range(20):
            w.write_odometry("/ground_truth", T0 + k * S // 10, "map", "base_link", np.array([k * 0.1, 0, 0]), q)


def write_bag_with_zero_scans(path: Path) -> None:
    """A bag whose cloud topic is declared (a recorder that subscribed) but never received a message."""
    from biloc_core.bags.messages import POINTCLOUD2

    with BagWriter(path) as w:
        w._connection("/velodyne_points", POINTCLOUD2)
        w.write_odometry("/ground_truth", T0, "map", "base_link", np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A workspace: a drive, a bag without clouds, a tiny trained teacher run, its deploy file, an evaluation,
    a plain file and a folder with no splits.yaml."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("ws")
    write_drive(root / "drive", 24)
    write_bag_without_clouds(root / "no_clouds")
    write_bag_with_zero_scans(root / "zero_scans")
    (root / "recipe.yaml").write_text(yaml.safe_dump(tiny_recipe(["drive"], epochs=1, max_steps_per_epoch=2)))
    base = ["--config", str(root / "recipe.yaml"), "--no-progress"]
    assert main(["train", *base, "--out", str(root / "teacher")]) == 0
    assert main(["export", "--checkpoint", str(root / "teacher"), "--out", str(root / "teacher.deploy")]) == 0
    ev = ["evaluate", "--model", str(root / "teacher"), "--bags", str(root / "drive"), "--no-plots"]
    assert main([*ev, "--out", str(root / "eval")]) == 0
    (root / "notes.txt").write_text("not a bag, not a model\n")
    (root / "empty").mkdir()
    torch.set_num_threads(before)
    return root


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Exit status and stderr of ``biloc ARGV``; argparse's usage errors (SystemExit 2) count as exit 2."""
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as err:  # argparse: "usage: ... error: ..."
        rc = int(err.code or 0)
    return rc, capsys.readouterr().err


# (argv with {ws} for the workspace, a fragment the error line must contain)
BAD_INPUTS: list[tuple[list[str], str]] = [
    # info
    (["info", "{ws}/missing_bag"], "bag not found"),
    (["info", "{ws}/notes.txt"], "cannot open bag"),
    (["info", "{ws}/drive", "--cloud-topic", "/points"], "topic '/points' not in bag"),
    (["info", "{ws}/drive", "--sensor", "hdl64"], "hdl64"),
    # simulate
    (["simulate", "--out", "{ws}/notes.txt"], "is a file"),
    (["simulate", "--out", "{ws}/sim", "--max-scans", "0"], "must be >= 1"),
    (["simulate", "--out", "{ws}/sim", "--drives", "train_99"], "unknown drives ['train_99']"),
    (["simulate", "--out", "{ws}/sim", "--seed", "one"], "invalid int value"),
    # train
    (["train", "--config", "{ws}/missing.yaml", "--out", "{ws}/t"], "cannot read recipe"),
    (["train", "--config", "{ws}/notes.txt", "--out", "{ws}/t"], "must be a mapping"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "train.lr=[0.1"], "not valid YAML"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "train.lr"], "NAME=VALUE"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "train.lr=fast"], "expected a number"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/notes.txt"], "is a file"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--data", "{ws}/empty"], "holds no splits.yaml"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--bags", "{ws}/missing"], "bags not found"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--bags", "{ws}/no_clouds"], "PointCloud2"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--bags", "{ws}/zero_scans"], "zero scans"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--epochs-now", "0"], "must be >= 1"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "model.preset=bilok"], "unknown model"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "model.hypotheses=0"], ">= 1"),
    (["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "data.val_bags=[nope]"], "validation"),
    (
        ["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "train.stage=student"]
        + ["--set", "aux.enabled=true", "--set", "train.teacher={ws}/no_teacher"],
        "teacher",
    ),
    (
        ["train", "--config", "{ws}/recipe.yaml", "--out", "{ws}/t", "--set", "model.preset=biloc-t"],
        "takes no argument",  # the recipe's diffloc backbone overrides do not fit BHViT: named, one line
    ),
    # evaluate
    (["evaluate", "--model", "{ws}/missing", "--bags", "{ws}/drive", "--out", "{ws}/e"], "does not exist"),
    (["evaluate", "--model", "{ws}/notes.txt", "--bags", "{ws}/drive", "--out", "{ws}/e"], "not a readable"),
    (["evaluate", "--model", "{ws}/empty", "--bags", "{ws}/drive", "--out", "{ws}/e"], "holds no best"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/missing", "--out", "{ws}/e"], "bag not found"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/no_clouds", "--out", "{ws}/e"], "PointCloud2"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/zero_scans", "--out", "{ws}/e"], "zero scans"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/drive", "--out", "{ws}/e", "-k", "0"], ">= 1"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/drive", "--out", "{ws}/e", "--x0-clip", "-1"], ">= 0"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/drive", "--out", "{ws}/notes.txt"], "is a file"),
    (["evaluate", "--model", "{ws}/teacher", "--bags", "{ws}/drive", "--out", "{ws}/eval"], "already holds"),
    # localize, score
    (["localize", "--model", "{ws}/missing", "--bags", "{ws}/drive", "--out", "{ws}/l"], "does not exist"),
    (["localize", "--model", "{ws}/teacher", "--bags", "{ws}/no_clouds", "--out", "{ws}/l"], "PointCloud2"),
    (["localize", "--model", "{ws}/teacher", "--bags", "{ws}/drive", "--out", "{ws}/l", "--hypotheses", "0"], ">= 1"),
    (["score", "--estimates", "{ws}/missing", "--truth", "{ws}/drive", "--out", "{ws}/s"], "estimates not found"),
    (["score", "--estimates", "{ws}/drive", "--truth", "{ws}/drive", "--out", "{ws}/s"], "topic '/pose' not in bag"),
    # export
    (["export", "--checkpoint", "{ws}/teacher.deploy", "--out", "{ws}/x.deploy"], "already a deploy file"),
    (["export", "--checkpoint", "{ws}/missing", "--out", "{ws}/x.deploy"], "does not exist"),
    (["export", "--checkpoint", "{ws}/teacher", "--out", "{ws}/empty"], "is a folder"),
    (["export", "--checkpoint", "{ws}/teacher", "--out", "{ws}/notes.txt/x.deploy"], "under the file"),
    # complexity, bench
    (["complexity", "--presets", "bilok"], "unknown model preset"),
    (["complexity", "--steps", "0"], ">= 1"),
    (["bench", "model", "-k", "0"], ">= 1"),
    (["bench", "kernels", "--min-time", "0"], "> 0"),
    # convert
    (["convert", "bag", "--src", "{ws}/missing", "--out", "{ws}/c"], "bag not found"),
    (["convert", "bag", "--src", "{ws}/no_clouds", "--out", "{ws}/c"], "no sensor_msgs/msg/PointCloud2 topic"),
    (["convert", "bag", "--src", "{ws}/drive", "--out", "{ws}/drive"], "exists"),
    (["convert", "nclt", "--root", "{ws}/missing", "--date", "2012-01-22", "--out", "{ws}/c"], "is not a folder"),
    (["convert", "nclt", "--root", "{ws}/empty", "--date", "2012-13-45", "--out", "{ws}/c"], "2012-13-45"),
    (["convert", "oxford", "--root", "{ws}/empty", "--split", "test", "--out", "{ws}/c", "--max-gap", "0"], "> 0"),
    # experiment
    (["experiment", "paper", "--out", "{ws}/x", "--seeds", "0"], ">= 1"),
    (["experiment", "results", "--out", "{ws}/empty"], "{ws}/empty"),
]


@pytest.mark.parametrize(
    "argv, fragment", BAD_INPUTS, ids=[" ".join(a[:2]) + f" [{i}]" for i, (a, _) in enumerate(BAD_INPUTS)]
)
def test_bad_input_gives_one_error_line_and_exit_2(ws: Path, argv, fragment, capsys) -> None:
    argv = [a.replace("{ws}", str(ws)) for a in argv]
    rc, err = run_cli(argv, capsys)
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [x for x in err.splitlines() if ": error: " in x]
    assert len(lines) == 1 and lines[0].startswith(f"biloc {argv[0]}"), err  # one error line, named for the command
    assert fragment.replace("{ws}", str(ws)) in err
    assert not (ws / "t").exists()  # train refuses before it creates the run folder or builds a frame cache
    assert not (ws / "e").exists()  # evaluate refuses before it writes anything


def test_info_says_when_a_bag_has_no_cloud_topic(ws: Path, capsys) -> None:
    rc, _ = run_cli(["info", str(ws / "no_clouds")], capsys)
    assert rc == 0
    assert main(["info", str(ws / "no_clouds")]) == 0
    out = capsys.readouterr().out
    assert "note: no sensor_msgs/msg/PointCloud2 topic" in out and "poses /ground_truth" in out
    assert main(["info", str(ws / "no_clouds"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["clouds"] == {} and "PointCloud2" in doc["note"]
    assert main(["info", str(ws / "drive"), "--json"]) == 0
    assert "note" not in json.loads(capsys.readouterr().out)


def test_evaluate_overwrite_clears_the_old_evaluation_and_says_so(ws: Path, capsys) -> None:
    stale = ws / "eval" / "predictions" / "old_bag.npz"
    stale.write_bytes(b"from another evaluation")
    argv = ["evaluate", "--model", str(ws / "teacher"), "--bags", str(ws / "drive"), "--no-plots"]
    rc, err = run_cli([*argv, "--out", str(ws / "eval"), "--overwrite"], capsys)
    assert rc == 0, err
    assert f"replaced the evaluation in {ws / 'eval'}" in err
    assert not stale.exists()  # nothing of the old evaluation stays beside the new one
    assert sorted(p.name for p in (ws / "eval" / "predictions").iterdir()) == ["drive.csv", "drive.npz"]
    assert json.loads((ws / "eval" / "results.json").read_text())["rows"]


# (argv, what the interrupted line must say): every subcommand says how to continue after Ctrl-C
INTERRUPTIONS = [
    (["info", "bag"], "run the same command again"),
    (["simulate", "--out", "o"], "--overwrite"),
    (["convert", "nclt", "--root", "r", "--date", "2012-01-22", "--out", "o"], "complete bags are skipped"),
    (["convert", "bag", "--src", "s", "--out", "o"], "run the same command again"),
    (["train", "--config", "c.yaml", "--out", "o"], "plus --resume"),
    (["train", "--config", "c.yaml", "--out", "o", "--resume"], "continue with the same command (the"),
    (["evaluate", "--model", "m", "--bags", "b", "--out", "o"], "reuses the cache"),
    (["export", "--checkpoint", "c", "--out", "o"], "run the same command again"),
    (["localize", "--model", "m", "--bags", "b", "--out", "o"], "remove OUT"),
    (["score", "--estimates", "e", "--truth", "t", "--out", "o"], "run the same command again"),
    (["complexity"], "run the same command again"),
    (["bench", "kernels"], "run the same command again"),
    (["experiment", "paper", "--out", "o"], "resumes from its last checkpoint"),
    (["experiment", "results", "--out", "o"], "run the same command again"),
]


@pytest.mark.parametrize("argv, hint", INTERRUPTIONS, ids=[" ".join(a[:2]) for a, _ in INTERRUPTIONS])
def test_every_interrupted_line_says_how_to_continue(argv, hint, capsys, monkeypatch) -> None:
    import importlib

    from biloc_core.cli import SUBCOMMANDS

    module = importlib.import_module(f"biloc_core.cli.{dict((n, m) for n, m, _ in SUBCOMMANDS)[argv[0]]}")

    def ctrl_c(_args):
        raise KeyboardInterrupt

    monkeypatch.setattr(module, "run", ctrl_c)
    rc, err = run_cli(argv, capsys)
    assert rc == 130
    name = " ".join(argv[:2]) if argv[0] in ("convert", "experiment") else argv[0]
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"biloc {name}: interrupted; ") and hint in line, line
