"""`biloc score`: recorded estimates against a truth drive, with known offsets and covariances, exact values."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from biloc_core.bags import messages as m
from biloc_core.bags.writer import BagWriter
from biloc_core.cli import main
from biloc_core.consistency import chi2_cdf, covariance_calibration, nees
from biloc_core.errors import BagError, PoseError, TopicError
from biloc_core.evaluate import CHI2_2DOF, CHI2_3DOF, Predictions, mean_pose
from biloc_core.geometry import quat_exp, quat_from_euler, quat_mul
from biloc_core.inference import pose_error_vector
from biloc_core.score import score_estimates

from synthetic_drives import T0, S, write_drive

COV_DIAG = np.array([1.0, 4.0, 0.25, 0.01, 0.04, 0.0025])  # x, y, z (m^2), rot X, Y, Z about the map (rad^2)
# the published pose's error e = (t_true - t_est, rotvec(q_true q_est^-1)) of estimate k is PATTERN[k % 4]
PATTERN_T = np.array([[0.5, 0.0, 0.0], [0.0, 3.0, 0.0], [2.5, 0.0, 0.0], [0.9, 0.0, 0.6]])
PATTERN_R = np.array([[0.05, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.15], [0.02, 0.0, 0.0]])
# NEES by hand with COV_DIAG: translation e^2 / var summed, xy the first two, rotation likewise
NEES_T = np.array([0.25, 9.0 / 4.0, 6.25, 0.81 + 0.36 / 0.25])  # 0.25, 2.25, 6.25, 2.25
NEES_XY = np.array([0.25, 2.25, 6.25, 0.81])
NEES_R = np.array([0.0025 / 0.01, 0.09 / 0.04, 0.0225 / 0.0025, 0.0004 / 0.01])  # 0.25, 2.25, 9, 0.04
ERR_T = np.array([0.5, 3.0, 2.5, math.sqrt(0.81 + 0.36)])
ERR_R_DEG = np.degrees([0.05, 0.3, 0.15, 0.02])
HYP0_T = np.array([0.0, 0.0, 1.0])  # hypothesis 0: 1 m above the truth, 0.1 rad about the map's Z
HYP0_R = np.array([0.0, 0.0, 0.1])
N_SCORED = 20


def truth_pose(ts: float, x0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """synthetic_drives.write_drive's ground truth at ts seconds after T0."""
    return np.array([x0 + 4.0 * ts, 1.5 * np.sin(0.5 * ts), 0.0]), quat_from_euler(0.0, 0.0, 0.2 * np.sin(ts))


def offset(t: np.ndarray, q: np.ndarray, e_t: np.ndarray, e_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The estimate whose error against (t, q) is (e_t, e_r): t - e_t and exp(-e_r) q (rotation in the map frame)."""
    return t - e_t, quat_mul(quat_exp(-np.asarray(e_r) / 2.0), q)


def write_estimates(
    path: Path, ks: list[int], extra: list[tuple[int, np.ndarray]] = (), frame: str = "map", storage: str = "sqlite3"
) -> None:
    """Estimates at cloud k (stamp T0 + k / 10 s) with PATTERN's errors and COV_DIAG, plus (stamp, translation
    offset) extras, and 3 hypotheses per stamp (hypothesis 0 off by HYP0_T / HYP0_R)."""
    cov = np.diag(COV_DIAG)
    with BagWriter(path, storage=storage) as w:
        items = [(T0 + k * S // 10, k / 10, PATTERN_T[k % 4], PATTERN_R[k % 4]) for k in ks]
        items += [(stamp, (stamp - T0) / S, off, np.zeros(3)) for stamp, off in extra]
        for stamp, ts, e_t, e_r in items:
            t, q = truth_pose(ts)
            te, qe = offset(t, q, e_t, e_r)
            w.write_raw("/pose", m.POSE_COV_STAMPED, stamp, m.make_pose_cov_stamped(stamp, frame, te, qe, cov))
            hyps = [offset(t, q, HYP0_T, HYP0_R), (t + [2.0, 0, 0], q), (t - [2.0, 0, 0], q)]
            ht, hq = np.stack([h[0] for h in hyps]), np.stack([h[1] for h in hyps])
            w.write_raw("/pose_hypotheses", m.POSE_ARRAY, stamp, m.make_pose_array(stamp, frame, ht, hq))


@pytest.fixture
def drive(tmp_path: Path) -> tuple[Path, Path]:
    """A truth drive (24 clouds, ground truth 0 .. 2.6 s) and a folder of two estimate bags (sqlite3, mcap): 20
    estimates at clouds 0..19, one before and one after the truth's range, and a repeat of cloud 5's stamp (9 m off)
    in the second bag, which the first bag's estimate of that stamp wins."""
    write_drive(tmp_path / "truth", 24)
    est = tmp_path / "estimates"
    est.mkdir()
    write_estimates(est / "a_first", list(range(12)), extra=[(T0 - S, np.zeros(3))])
    write_estimates(
        est / "b_second",
        list(range(12, 20)),
        extra=[(T0 + 5 * S, np.zeros(3)), (T0 + S // 2, [9.0, 0, 0])],
        storage="mcap",  # as `record --storage mcap` writes
    )
    return tmp_path / "truth", est


def expected_over(ks: np.ndarray, values: np.ndarray) -> np.ndarray:
    return values[np.asarray(ks) % 4]


def test_score_of_known_offsets_and_covariances(drive: tuple[Path, Path], tmp_path: Path) -> None:
    truth, est = drive
    sc = score_estimates(est, truth, tmp_path / "out")
    ks = np.arange(N_SCORED)
    c = sc.info["counts"]
    assert c == {
        "messages": 23,
        "other_frames": 0,
        "duplicate_stamps": 1,
        "outside_truth_range": 2,
        "across_truth_gap": 0,
        "scored": 20,
    }
    p = sc.predictions
    np.testing.assert_array_equal(p.stamp_ns, T0 + ks * S // 10)
    assert p.t_hyp.shape == (N_SCORED, 3, 3) and p.q_hyp.shape == (N_SCORED, 3, 4)
    # the published pose in extra, its 6-D error exactly the pattern (the repeat of stamp 5 was dropped)
    np.testing.assert_allclose(p.extra["error"][:, :3], PATTERN_T[ks % 4], atol=1e-9)
    np.testing.assert_allclose(p.extra["error"][:, 3:], PATTERN_R[ks % 4], atol=1e-9)
    np.testing.assert_allclose(p.extra["covariance"], np.tile(np.diag(COV_DIAG), (N_SCORED, 1, 1)))

    pub = sc.rows["published pose"]["sequences"]["truth"]
    assert pub["n"] == N_SCORED
    assert pub["mean_t_m"] == pytest.approx(ERR_T.mean(), abs=1e-9)
    assert pub["median_t_m"] == pytest.approx((ERR_T[3] + 2.5) / 2, abs=1e-9)  # 5 of each value: middle pair
    assert pub["mean_r_deg"] == pytest.approx(ERR_R_DEG.mean(), abs=1e-6)
    h0 = sc.rows["hypothesis 0"]["sequences"]["truth"]
    assert h0["mean_t_m"] == pytest.approx(1.0, abs=1e-9)
    assert h0["mean_r_deg"] == pytest.approx(math.degrees(0.1), abs=1e-6)
    assert list(sc.rows) == ["published pose", "hypothesis 0"]  # no baselines without training bags

    cal = sc.calibration
    for block, values, dof in (
        ("translation_3d", NEES_T, 3),
        ("horizontal_xy", NEES_XY, 2),
        ("rotation_3d", NEES_R, 3),
        ("pose_6d", NEES_T + NEES_R, 6),
    ):
        b = cal[block]
        assert b["n"] == N_SCORED and b["without_covariance"] == 0 and b["dof"] == dof
        assert b["mean_nees"] == pytest.approx(values.mean(), abs=1e-9), block
        assert b["share_1sigma"] == np.mean(values <= 1.0), block
        assert b["share_2sigma"] == np.mean(values <= 4.0), block
        np.testing.assert_allclose(p.extra[f"nees_{block}"], expected_over(ks, values), atol=1e-9)
    assert (cal["translation_3d"]["share_1sigma"], cal["translation_3d"]["share_2sigma"]) == (0.25, 0.75)
    assert (cal["horizontal_xy"]["share_1sigma"], cal["rotation_3d"]["share_1sigma"]) == (0.5, 0.5)
    assert cal["pose_6d"]["share_2sigma"] == 0.5  # 6D NEES 0.5, 4.5, 15.25, 2.29
    assert cal["translation_3d"]["expected_share_1sigma"] == pytest.approx(CHI2_3DOF[0], abs=1e-6)
    assert cal["horizontal_xy"]["expected_share_2sigma"] == pytest.approx(CHI2_2DOF[1], abs=1e-12)
    assert cal["mean_std_t_m"] == pytest.approx(math.sqrt(5.25))
    assert cal["mean_std_r_deg"] == pytest.approx(math.degrees(math.sqrt(0.0525)))

    # files: evaluate's predictions (hypotheses as t_hyp, the published pose in extra), JSON and markdown
    out = tmp_path / "out"
    back = Predictions.load_npz(out / "predictions" / "truth.npz")
    np.testing.assert_array_equal(back.t_hyp, p.t_hyp)
    np.testing.assert_array_equal(back.extra["t_published"], p.extra["t_published"])
    lines = (out / "predictions" / "truth.csv").read_text().splitlines()
    assert len(lines) == N_SCORED + 1 and float(lines[1].split(",")[-2]) == pytest.approx(1.0, abs=1e-6)  # hyp 0
    est_rows = (out / "predictions" / "truth_estimates.csv").read_text().splitlines()
    head = est_rows[0].split(",")
    first = dict(zip(head, est_rows[2].split(","), strict=True))  # estimate 1: the y offset
    assert float(first["err_t_m"]) == pytest.approx(3.0) and float(first["var_y"]) == 4.0
    assert float(first["nees_translation_3d"]) == pytest.approx(2.25)
    res = json.loads((out / "results.json").read_text())
    assert res["info"]["hypotheses"] == 3 and res["info"]["counts"]["scored"] == N_SCORED
    assert res["calibration"]["rotation_3d"]["mean_nees"] == pytest.approx(NEES_R.mean())
    md = (out / "results.md").read_text()
    assert "**20 scored**" in md and "| published pose |" in md and "| rotation (3D) | 20 | 2.88 (3) |" in md


def test_cli_with_training_bags_baselines_and_passes(drive: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    truth, est = drive
    # train_a drives the truth's route (Scan Context finds each query's own cloud: zero error), train_b starts at
    # x = 10 m: within the 5 m seen radius of the truth's clouds 13..19 (x >= 5.2 m), not of 0..12
    write_drive(tmp_path / "train_a", 24)
    write_drive(tmp_path / "train_b", 24, x0=10.0)
    out = tmp_path / "cli"
    argv = ["score", "--estimates", str(est), "--truth", str(truth), "--out", str(out)]
    assert main([*argv, "--train-bags", str(tmp_path / "train_a"), str(tmp_path / "train_b")]) == 0
    printed = capsys.readouterr().out
    assert "20 of 23 estimates scored (0 in other frames, 1 repeated stamps, 2 outside the truth's range" in printed
    assert (out / "plots" / "trajectory_truth.png").stat().st_size > 0
    assert (out / "plots" / "error_cdf.png").stat().st_size > 0
    res = json.loads((out / "results.json").read_text())
    rows = {k: v["sequences"]["truth"] for k, v in res["rows"].items()}
    assert list(rows)[:4] == ["published pose", "hypothesis 0", "mean training pose", "Scan Context retrieval"]
    assert rows["Scan Context retrieval"]["mean_t_m"] == pytest.approx(0.0, abs=1e-9)
    assert rows["Scan Context retrieval"]["mean_r_deg"] == pytest.approx(0.0, abs=1e-5)
    # the mean training pose from the generator's poses at the 48 training clouds
    poses = [truth_pose(k / 10, x0) for x0 in (0.0, 10.0) for k in range(24)]
    tm, qm = mean_pose(np.stack([t for t, _ in poses]), np.stack([q for _, q in poses]))
    gt = [truth_pose(k / 10) for k in range(N_SCORED)]
    exp_mean = np.mean([np.linalg.norm(tm - t) for t, _ in gt])
    assert rows["mean training pose"]["mean_t_m"] == pytest.approx(exp_mean, abs=1e-9)
    one, two = np.arange(13), np.arange(13, 20)
    assert rows["published pose, seen"]["n"] == 20 and rows["published pose, novel"]["n"] == 0
    r1 = rows["published pose, passed by 1 training sequence"]
    r2 = rows["published pose, passed by 2 training sequences"]
    assert (r1["n"], r2["n"]) == (13, 7)
    assert r1["mean_t_m"] == pytest.approx(expected_over(one, ERR_T).mean(), abs=1e-9)
    assert r2["mean_t_m"] == pytest.approx(expected_over(two, ERR_T).mean(), abs=1e-9)
    assert rows["Scan Context retrieval, passed by 2 training sequences"]["n"] == 7
    p = Predictions.load_npz(out / "predictions" / "truth.npz")
    np.testing.assert_array_equal(p.passes, np.r_[np.ones(13, int), np.full(7, 2)])
    np.testing.assert_allclose(p.extra["retrieval_distance"], 0.0, atol=1e-9)


def test_pose_stamped_estimates_from_a_ros1_bag_are_interpolated(tmp_path: Path) -> None:
    """PoseStamped in a ROS 1 bag, stamped between ground-truth samples: the truth is interpolated (50 Hz samples,
    the estimates at the midpoints are the midpoints' linear / slerp poses), no covariance, no calibration."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    write_drive(tmp_path / "truth", 24)
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    types = ts1.types
    path = tmp_path / "est.bag"
    stamps = [T0 + (20 * j + 10) * S // 1000 for j in range(5, 15)]  # 0.11 s, 0.13 s, ...: between samples
    with Writer(path) as w:
        conn = w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=ts1)
        for i, stamp in enumerate(stamps):
            # the bracketing samples 10 ms either side; slerp of two yaw rotations at 0.5 = the mean yaw
            before, after = (stamp - T0 - S // 100) / S, (stamp - T0 + S // 100) / S
            (t0, _), (t1, _) = truth_pose(before), truth_pose(after)
            yaw = 0.5 * (0.2 * np.sin(before) + 0.2 * np.sin(after))
            t, q = 0.5 * (t0 + t1) + [0.0, 0.0, 0.1 * i], quat_from_euler(0.0, 0.0, yaw)
            sec, nsec = divmod(stamp, S)
            msg = types["geometry_msgs/msg/PoseStamped"](
                header=types["std_msgs/msg/Header"](
                    seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="map"
                ),
                pose=types["geometry_msgs/msg/Pose"](
                    position=types["geometry_msgs/msg/Point"](x=t[0], y=t[1], z=t[2]),
                    orientation=types["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
                ),
            )
            w.write(conn, stamp, ts1.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped"))
    sc = score_estimates(path, tmp_path / "truth", tmp_path / "out", hypotheses_topic=None)
    assert sc.info["counts"]["scored"] == 10 and sc.info["msgtype"] == "geometry_msgs/msg/PoseStamped"
    np.testing.assert_allclose(sc.predictions.extra["error"][:, 2], -0.1 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(sc.predictions.extra["error"][:, [0, 1, 3, 4, 5]], 0.0, atol=1e-9)
    assert sc.predictions.t_hyp.shape == (10, 1, 3) and sc.calibration == {}
    # truth samples 20 ms apart: with a 15 ms gap limit every midpoint lies across a gap
    with pytest.raises(PoseError, match=r"0 outside its range, 10 across gaps"):
        score_estimates(path, tmp_path / "truth", max_gap_s=0.015)
    assert sc.rows["published pose"]["sequences"]["truth"]["mean_t_m"] == pytest.approx(0.45, abs=1e-9)
    assert (
        "No calibration: geometry_msgs/msg/PoseStamped carries no covariance."
        in (tmp_path / "out" / "results.md").read_text()
    )


def test_clear_errors(drive: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    truth, est = drive
    with pytest.raises(TopicError, match=r"estimates bag .*a_first: topic '/nope' not in bag; the bag has: /pose "):
        score_estimates(est, truth, topic="/nope")
    with pytest.raises(TopicError, match=r"'/pose_hypotheses' has type geometry_msgs/msg/PoseArray"):
        score_estimates(est, truth, topic="/pose_hypotheses")
    with pytest.raises(TopicError, match=r"truth bag .*: no ground-truth pose topic.*the bag has: /velodyne_points"):
        clouds_only = tmp_path / "clouds_only"
        with BagWriter(clouds_only) as w:
            w.write_cloud("/velodyne_points", T0, "velodyne", np.ones((4, 3), np.float32))
        score_estimates(est, clouds_only)
    late = tmp_path / "late"
    write_estimates(late, [], extra=[(T0 + 100 * S, np.zeros(3))])
    with pytest.raises(PoseError, match=r"no estimate overlaps the ground truth: 1 estimates on /pose"):
        score_estimates(late, truth)
    odom = tmp_path / "odom_frame"
    write_estimates(odom, [0, 1], frame="odom")
    with pytest.raises(PoseError, match=r"no poses map -> base_link on /pose; found frame pairs \[\('odom'"):
        score_estimates(odom, truth)
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no bags in"):
        score_estimates(tmp_path / "empty", truth)
    # the CLI maps them to exit code 2 with the message
    assert main(["score", "--estimates", str(est), "--truth", str(truth), "--topic", "/nope", "--out", "x"]) == 2
    assert "biloc score: error: estimates bag" in capsys.readouterr().err


def test_error_vector_is_in_the_parent_frame() -> None:
    """q_true = exp(r) q_est with r about the MAP's X axis while the estimate is yawed 90 deg: e_r = r, not r seen
    from the body (which would lie along -Y)."""
    q_est = quat_from_euler(0.0, 0.0, np.pi / 2)
    r = np.array([0.2, 0.0, 0.0])
    q_true = quat_mul(quat_exp(r / 2), q_est)
    e = pose_error_vector(np.array([0.5, 2.0, 2.0]), q_est, np.array([1.0, 2.0, 3.0]), q_true)
    np.testing.assert_allclose(e, [0.5, 0.0, 1.0, 0.2, 0.0, 0.0], atol=1e-12)


def test_nees_with_correlations_and_invalid_covariances() -> None:
    rho = 0.6
    cov = np.array([[1.0, rho], [rho, 1.0]])
    err = np.array([[1.0, 0.0], [1.0, 1.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    covs = np.stack([cov, cov, np.zeros((2, 2)), -np.eye(2), np.full((2, 2), np.nan)])
    values, valid = nees(err, covs)
    # [[1, r], [r, 1]]^-1 = [[1, -r], [-r, 1]] / (1 - r^2): (1, 0) -> 1 / 0.64, (1, 1) -> 2 (1 - r) / 0.64
    np.testing.assert_allclose(values[:2], [1.0 / 0.64, 0.8 / 0.64])
    assert valid.tolist() == [True, True, False, False, False] and np.isnan(values[2:]).all()
    summary, _ = covariance_calibration(np.zeros((3, 6)), np.stack([np.eye(6), np.zeros((6, 6)), np.eye(6)]))
    assert summary["pose_6d"]["n"] == 2 and summary["pose_6d"]["without_covariance"] == 1


def test_chi2_cdf_closed_forms() -> None:
    assert chi2_cdf(1.0, 3) == pytest.approx(CHI2_3DOF[0], abs=1e-6)
    assert chi2_cdf(4.0, 3) == pytest.approx(CHI2_3DOF[1], abs=1e-6)
    assert chi2_cdf(1.0, 2) == pytest.approx(CHI2_2DOF[0], abs=1e-15)
    assert chi2_cdf(4.0, 6) == pytest.approx(1.0 - math.exp(-2.0) * (1.0 + 2.0 + 2.0), abs=1e-15)
    assert chi2_cdf(1.0, 1) == pytest.approx(math.erf(math.sqrt(0.5)), abs=1e-15)  # 0.6827: one sigma
    assert chi2_cdf(2.0, 5) == pytest.approx(0.150855, abs=1e-6)
    assert chi2_cdf(0.0, 4) == 0.0


def test_odometry_estimates_with_covariance_and_other_frames(tmp_path: Path) -> None:
    """nav_msgs/Odometry estimates are read with their pose covariance; one in another frame is dropped, counted."""
    write_drive(tmp_path / "truth", 24)
    cov = np.diag(COV_DIAG)
    with BagWriter(tmp_path / "odom_est") as w:
        for k, frame in ((3, "map"), (4, "odom"), (6, "map")):
            t, q = truth_pose(k / 10)
            te, qe = offset(t, q, PATTERN_T[k % 4], PATTERN_R[k % 4])
            stamp = T0 + k * S // 10
            w.write_raw(
                "/odom", m.ODOMETRY, stamp, m.make_odometry(stamp, frame, "base_link", te, qe, pose_covariance=cov)
            )
    sc = score_estimates(tmp_path / "odom_est", tmp_path / "truth", topic="odom")  # the leading slash may be left out
    assert sc.info["counts"]["other_frames"] == 1 and sc.info["counts"]["scored"] == 2
    np.testing.assert_array_equal(sc.predictions.frame, [0, 1])
    # clouds 3 and 6: pattern rows 3 and 2
    np.testing.assert_allclose(sc.predictions.extra["nees_translation_3d"], NEES_T[[3, 2]], atol=1e-9)
    assert sc.calibration["rotation_3d"]["mean_nees"] == pytest.approx(NEES_R[[3, 2]].mean(), abs=1e-9)
