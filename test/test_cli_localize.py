"""`biloc localize`: the online pipeline over bags, its bag / predictions / summary, and `biloc score` of its bag
equal to `biloc evaluate` on the same frames with the committed deploy model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from biloc_core.bags import messages as m
from biloc_core.bags.reader import iter_messages, open_bag
from biloc_core.bags.writer import BagWriter
from biloc_core.cli import build_parser, main
from biloc_core.cli.localize import settings_from_args
from biloc_core.evaluate import Predictions, evaluate_model
from biloc_core.geometry import pose_errors
from biloc_core.inference import LocalizerSettings, setting_specs
from biloc_core.localize import _clouds_in_stamp_order, _stamp_order
from biloc_core.score import read_estimates

from synthetic_drives import T0, S, write_drive

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
K = 8
N_SCANS = 8


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """sim-town tiny's test drive, its first 8 scans (0.6 s apart; the committed model's period is 0.4 s, and both
    paths window by the model's)."""
    from biloc_core.sim.generate import generate
    from biloc_core.sim.presets import get_sim_preset

    out = tmp_path_factory.mktemp("sim")
    generate(get_sim_preset("tiny"), out, drives=["test_00"], max_scans=N_SCANS)
    return out / "test_00"


@pytest.fixture(scope="module")
def localized(drive: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("loc") / "loc"
    argv = ["localize", "--model", str(MODEL), "--bags", str(drive), "--out", str(out), "--no-progress"]
    assert main([*argv, "--hypotheses", str(K), "--seed", "0"]) == 0
    return out


def test_score_of_the_localize_bag_equals_evaluate(drive: Path, localized: Path, tmp_path: Path, capsys) -> None:
    ev = evaluate_model(str(MODEL), [str(drive)], tmp_path / "eval", train_bags=[], hypotheses=K, seed=0)
    p_ev = ev.predictions[0]
    assert main(["score", "--estimates", str(localized / "estimates"), "--truth", str(drive), "--no-plots",
                 "--out", str(tmp_path / "score")]) == 0  # fmt: skip
    capsys.readouterr()
    p_sc = Predictions.load_npz(tmp_path / "score" / "predictions" / "test_00.npz")
    # the same frames scored (every scan: at a stream's start the window clamps to its first frame in both)
    np.testing.assert_array_equal(p_sc.stamp_ns, p_ev.stamp_ns)
    assert len(p_sc.stamp_ns) == N_SCANS
    np.testing.assert_allclose(p_sc.t_gt, p_ev.t_gt, atol=1e-9)
    # hypothesis 0 against evaluate's K = 1 answer, the published pose (the seam's mean) against evaluate's K-mean
    te_sc, re_sc = pose_errors(p_sc.t_hyp[:, 0], p_sc.q_hyp[:, 0], p_sc.t_gt, p_sc.q_gt)
    te_ev, re_ev = pose_errors(p_ev.t_pred, p_ev.q_pred, p_ev.t_gt, p_ev.q_gt)
    np.testing.assert_allclose(te_sc, te_ev, atol=1e-3)
    np.testing.assert_allclose(re_sc, re_ev, atol=1e-2)
    tm, qm = p_ev.kmean()
    te_pub, re_pub = pose_errors(p_sc.extra["t_published"], p_sc.extra["q_published"], p_sc.t_gt, p_sc.q_gt)
    te_km, re_km = pose_errors(tm, qm, p_ev.t_gt, p_ev.q_gt)
    np.testing.assert_allclose(te_pub, te_km, atol=1e-3)
    np.testing.assert_allclose(re_pub, re_km, atol=1e-2)
    rows = json.loads((tmp_path / "score" / "results.json").read_text())["rows"]
    assert rows["published pose"]["sequences"]["test_00"]["mean_t_m"] == pytest.approx(float(te_km.mean()), abs=1e-3)
    assert rows["hypothesis 0"]["sequences"]["test_00"]["mean_t_m"] == pytest.approx(
        ev.rows["model (K=1)"]["sequences"]["test_00"]["mean_t_m"], abs=1e-3
    )


def test_bag_predictions_and_summary(drive: Path, localized: Path) -> None:
    est = read_estimates([localized / "estimates"], frame_id="map", child_frame_id="base_link")
    with open_bag(drive) as reader:
        cloud_stamps = np.sort(_stamp_order(reader, "/velodyne_points"))
    # one estimate per scan, stamped with the cloud's stamp, in the model's map frame, K hypotheses each
    np.testing.assert_array_equal(est.stamps_ns, cloud_stamps)
    assert est.msgtype == m.POSE_COV_STAMPED and est.counts["other_frames"] == 0
    assert est.t_hyp is not None and est.t_hyp.shape == (N_SCANS, K, 3)
    p = Predictions.load_npz(localized / "predictions" / "test_00.npz")
    np.testing.assert_allclose(est.t, p.extra["t_published"], atol=1e-9)
    np.testing.assert_allclose(est.covariance, p.extra["covariance"], rtol=1e-12)
    np.testing.assert_allclose(est.t_hyp, p.t_hyp, atol=1e-9)
    np.testing.assert_allclose(p.extra["covariance_diagonal"], np.diagonal(p.extra["covariance"], axis1=1, axis2=2))
    # the published pose is the hypotheses' mean; the covariance their spread plus the seam's floor (> 0)
    np.testing.assert_allclose(p.extra["t_published"], p.t_hyp.mean(axis=1), atol=1e-9)
    assert (p.extra["covariance_diagonal"] >= 1e-5).all()
    np.testing.assert_array_equal(p.frame, np.arange(N_SCANS))
    assert np.isfinite(p.t_gt).all()  # the sim bag's ground truth, interpolated
    head, first = (localized / "predictions" / "test_00_estimates.csv").read_text().splitlines()[:2]
    row = dict(zip(head.split(","), first.split(","), strict=True))
    assert float(row["var_x"]) == pytest.approx(p.extra["covariance_diagonal"][0, 0], rel=1e-6)
    summary = json.loads((localized / "summary.json").read_text())
    assert summary["frame_id"] == "map" and summary["settings"]["hypotheses"] == K
    assert summary["bags"][0]["estimates"] == N_SCANS and summary["dropped"] == {}
    assert set(summary["median_times_s"]) == {"project", "encode", "decode"}


def test_flags_come_from_the_settings_schema() -> None:
    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices["localize"]  # type: ignore[union-attr]
    actions = {a.dest: a for a in sub._actions}
    for spec in setting_specs():
        a = actions[f"setting_{spec.name}"]
        assert a.option_strings == ["--" + spec.name.replace("_", "-")]
        assert spec.description in a.help
        if spec.min is not None:
            assert f"range {spec.min:.0f} .. " in a.help  # every minimum is a whole number
        assert (a.choices or []) == list(spec.choices)
    assert "(range 1 .. 256; default 8)" in actions["setting_hypotheses"].help
    assert "(range 0 .. 2147483647; default 0)" in actions["setting_seed"].help
    assert "(range 0 .. 86400; default 0.0)" in actions["setting_max_gap_s"].help
    args = parser.parse_args(
        ["localize", "--model", "x", "--bags", "b", "--out", "o", "--hypotheses", "3", "--max-gap-s", "1.5",
         "--image-dtype", "float32", "--extrinsic", "0", "0", "1", "1", "0", "0", "0"]
    )  # fmt: skip
    s = settings_from_args(args)
    assert s == LocalizerSettings(hypotheses=3, max_gap_s=1.5, image_dtype="float32", extrinsic=(0, 0, 1, 1, 0, 0, 0))
    with pytest.raises(SystemExit):  # choices checked by argparse
        parser.parse_args(["localize", "--model", "x", "--bags", "b", "--out", "o", "--image-dtype", "int8"])


def test_clear_errors(drive: Path, tmp_path: Path, capsys) -> None:
    def run(*argv: str) -> str:
        assert main(["localize", "--no-progress", *argv]) == 2
        return capsys.readouterr().err

    base = ["--model", str(MODEL), "--bags"]
    assert "threads must be >= 1" in run(*base, str(drive), "--out", str(tmp_path / "a"), "--threads", "0")
    err = run("--model", str(tmp_path / "none.safetensors"), "--bags", str(drive), "--out", str(tmp_path / "b"))
    assert "biloc localize: error: model file" in err and "does not exist" in err
    # a bag without clouds: only ground truth
    poses = tmp_path / "poses_only"
    with BagWriter(poses) as w:
        w.write_odometry("/ground_truth", T0, "map", "base_link", np.zeros(3), np.array([1.0, 0, 0, 0]))
    err = run(*base, str(poses), "--out", str(tmp_path / "c"))
    assert f"bag {poses}: no clouds to localize" in err and "/ground_truth" in err
    # clouds without a ring field: not the model's HDL-32E (rows by ring)
    other = tmp_path / "other_sensor"
    write_drive(other, 4)
    err = run(*base, str(other), "--out", str(tmp_path / "d"))
    assert "do not fit the model's sensor ('hdl32e')" in err and "no ring field" in err


def test_clouds_are_read_in_stamp_order(tmp_path: Path) -> None:
    """A bag whose clouds were logged out of header-stamp order is localized in stamp order."""
    path = tmp_path / "shuffled"
    order = [0, 2, 1, 3, 6, 4, 5, 7]
    with BagWriter(path) as w:
        for i, k in enumerate(order):
            xyz = np.full((3, 3), float(k), np.float32)
            msg = m.make_pointcloud2(T0 + k * S, "velodyne", *_xyz_fields(xyz))
            w.write_raw("/velodyne_points", m.POINTCLOUD2, T0 + i * S, msg)  # logged in order i
    with open_bag(path) as reader:
        stamps = _stamp_order(reader, "/velodyne_points")
        got = list(_clouds_in_stamp_order(reader, "/velodyne_points", stamps))
    assert [s for s, _ in got] == [T0 + k * S for k in range(8)]
    assert [float(c.xyz[0, 0]) for _, c in got] == [float(k) for k in range(8)]


def _xyz_fields(xyz: np.ndarray):
    from biloc_core.pointcloud import encode_xyzirt

    fields, step, data = encode_xyzirt(xyz, None, None, None)
    return fields, step, data, True


def test_drops_are_counted_by_reason(drive: Path, tmp_path: Path, capsys) -> None:
    """Every scan under min_valid_points: no estimate, the reason counted in summary.json and printed; K = 1 warns."""
    out = tmp_path / "drops"
    argv = ["localize", "--model", str(MODEL), "--bags", str(drive), "--out", str(out), "--no-progress"]
    assert main([*argv, "--min-valid-points", "100000", "--hypotheses", "1"]) == 0
    printed = capsys.readouterr()
    assert f"no estimate for {N_SCANS} scan(s): too_few_points {N_SCANS}" in printed.out
    assert "warning: hypotheses = 1" in printed.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dropped"] == {"too_few_points": N_SCANS}
    assert summary["bags"][0] == {
        "name": "test_00",
        "path": str(drive),
        "cloud_topic": "/velodyne_points",
        "clouds": N_SCANS,
        "estimates": 0,
        "dropped": {"too_few_points": N_SCANS},
        "resets": {},
    }
    assert not (out / "predictions" / "test_00.npz").exists()
    assert messages_in(out / "estimates") == 0


def test_a_gap_resets_the_stream_and_a_repeated_stamp_is_dropped(drive: Path, tmp_path: Path, capsys) -> None:
    """The drive's clouds re-stamped 100 s later from scan 4 on (a gap beyond max_gap_s), scan 2 recorded twice:
    the gap's scan is answered as the first of a new stream and counted as a reset, the repeat is dropped."""
    import dataclasses as dc

    edited = tmp_path / "gap"
    with open_bag(drive) as reader, BagWriter(edited) as w:
        clouds = [msg for _, _, msg in iter_messages(reader, "/velodyne_points", (m.POINTCLOUD2,))]
        for i, msg in enumerate(clouds[:3] + [clouds[2]] + clouds[3:]):
            stamp = m.stamp_to_ns(msg.header.stamp) + (100 * S if i >= 5 else 0)
            msg = dc.replace(msg, header=m.make_header(stamp, msg.header.frame_id))
            w.write_raw("/velodyne_points", m.POINTCLOUD2, stamp, msg)
    out = tmp_path / "loc"
    argv = ["localize", "--model", str(MODEL), "--bags", str(edited), "--out", str(out), "--no-progress"]
    assert main([*argv, "--hypotheses", "2"]) == 0
    printed, err = capsys.readouterr()
    assert f"warning: bag {edited}: no ground truth for the predictions (their truth is NaN)" in err
    assert f"gap: {N_SCANS} estimates from {N_SCANS + 1} clouds on /velodyne_points; 1 reset(s) by gap" in printed
    assert "no estimate for 1 scan(s): duplicate_stamp 1" in printed
    p = Predictions.load_npz(out / "predictions" / "gap.npz")
    assert list(p.extra["reset"]) == ["", "", "", "", "gap", "", "", ""]
    # the new stream's first window clamps to its first frame
    np.testing.assert_array_equal(p.extra["window_stamps_ns"][4], [p.stamp_ns[4]] * 3)
    assert json.loads((out / "summary.json").read_text())["bags"][0]["resets"] == {"gap": 1}
    # the edited bag has no ground truth: NaN truth and errors, the files still written
    assert np.isnan(p.t_gt).all()
    for name in ("gap.csv", "gap_estimates.csv"):
        head, *rows = (out / "predictions" / name).read_text().splitlines()
        col = head.split(",").index("err_t_m")
        assert len(rows) == N_SCANS and all(r.split(",")[col] == "nan" for r in rows)


def messages_in(path: Path) -> int:
    """Messages in the estimates bag (0: the bag exists, with no /pose)."""
    with open_bag(path) as reader:
        return sum(c.msgcount for c in reader.connections)


def test_bag_name_of_a_directory_its_storage_file_and_a_ros1_file(tmp_path: Path) -> None:
    from biloc_core.bags.reader import bag_name

    write_drive(tmp_path / "drive_a", 1)
    (storage,) = [p for p in (tmp_path / "drive_a").iterdir() if p.suffix == ".db3"]
    assert bag_name(tmp_path / "drive_a") == bag_name(storage) == "drive_a"
    assert bag_name(tmp_path / "2012-01-08.bag") == "2012-01-08"
