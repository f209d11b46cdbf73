"""`biloc evaluate` end to end on a briefly trained tiny model: files, table format, baselines, calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from biloc_core.cli import main
from biloc_core.config import RunConfig
from biloc_core.evaluate import SHUFFLED_ROW, Predictions
from biloc_core.geometry import rotation_error_deg, translation_error_m
from biloc_core.inference import load_localizer as load_model
from biloc_core.train import train

from synthetic_drives import tiny_recipe, write_drive

pytestmark = pytest.mark.usefixtures("one_thread")


def test_evaluate_cli_writes_tables_plots_and_predictions(tmp_path, capsys) -> None:
    write_drive(tmp_path / "train_a", 24)
    write_drive(tmp_path / "test_a", 20, x0=2.0)
    write_drive(tmp_path / "far", 20, x0=60.0)
    cfg = RunConfig.from_dict(tiny_recipe([str(tmp_path / "train_a")], epochs=1, max_steps_per_epoch=2))
    train(cfg, tmp_path / "run")
    out = tmp_path / "eval"
    argv = [
        "evaluate",
        "--model",
        str(tmp_path / "run"),
        "--bags",
        str(tmp_path / "test_a"),
        str(tmp_path / "far"),
        "--out",
        str(out),
        "-k",
        "3",
        "--steps",
        "2",
        "--cache-dir",
        str(tmp_path / "cache"),
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| model (K=1) |" in printed and "Scan Context retrieval" in printed
    table = json.loads((out / "table.json").read_text())
    assert set(table) == {"sequences", "average"} and set(table["sequences"]) == {"test_a", "far"}
    assert set(table["average"]) >= {"mean_t_m", "mean_r_deg", "median_t_m", "median_r_deg"}
    res = json.loads((out / "results.json").read_text())
    assert res["info"]["train_bags"]  # recorded training bags were found and used
    assert {"model (K=1)", "model (K-mean)", "mean training pose", "Scan Context retrieval"} <= set(res["rows"])
    assert SHUFFLED_ROW in res["rows"]  # the feature-use control
    p = Predictions.load_npz(out / "predictions" / "test_a.npz")
    assert p.t_hyp.shape[1:] == (3, 3) and p.q_hyp.shape[1:] == (3, 4)
    # the stored table is rebuilt exactly from the stored predictions
    te = translation_error_m(p.t_pred, p.t_gt)
    re = rotation_error_deg(p.q_pred, p.q_gt)
    assert abs(table["sequences"]["test_a"]["mean_t_m"] - te.mean()) < 1e-9
    assert abs(table["sequences"]["test_a"]["median_r_deg"] - np.median(re)) < 1e-9
    # seen / novel: test_a overlaps the training drive, 'far' starts 60 m further on
    far = Predictions.load_npz(out / "predictions" / "far.npz")
    assert p.seen.mean() > 0.8 and far.seen.mean() < p.seen.mean()
    # one training drive: every seen frame was passed by one sequence, and the rows say so
    np.testing.assert_array_equal(p.passes, p.seen.astype(int))
    one = res["rows"]["model (K=1), passed by 1 training sequence"]["sequences"]["test_a"]
    assert one["n"] == int(p.seen.sum()) and abs(one["mean_t_m"] - te[p.seen].mean()) < 1e-9
    calib = json.loads((out / "calibration.json").read_text())
    assert calib["test_a"]["k"] == 3 and calib["test_a"]["mean_nees_t"] > 0
    assert (out / "plots" / "trajectory_test_a.png").stat().st_size > 1000
    assert (out / "plots" / "error_cdf.png").exists()
    assert (out / "predictions" / "far.csv").read_text().count("\n") == len(far.frame) + 1
    assert "Calibration" in (out / "results.md").read_text()

    # --x0-clip overrides the model's clamp: every estimate lies within 0.05 training stds of the mean pose
    clipped = tmp_path / "eval_clip"
    argv = ["evaluate", "--model", str(tmp_path / "run"), "--bags", str(tmp_path / "test_a"), "--out", str(clipped)]
    assert main([*argv, "--steps", "2", "--x0-clip", "0.05", "--cache-dir", str(tmp_path / "cache"), "--no-plots"]) == 0
    assert json.loads((clipped / "results.json").read_text())["info"]["x0_clip"] == 0.05
    _, info = load_model(str(tmp_path / "run"))
    mean, std = np.asarray(info.pose_stats.mean), np.asarray(info.pose_stats.std)
    pc = Predictions.load_npz(clipped / "predictions" / "test_a.npz")
    assert np.all(np.abs(pc.t_hyp - mean) <= 0.05 * std + 1e-6)
    assert not np.all(np.abs(p.t_hyp - mean) <= 0.05 * std + 1e-6)  # the unclamped run's estimates are not
