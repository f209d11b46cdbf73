"""Evaluation metrics: error summaries, the paper's table, seen/novel, covariance calibration, stored predictions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from biloc_core.errors import ConfigError
from biloc_core.evaluate import (
    CHI2_2DOF,
    CHI2_3DOF,
    SHUFFLED_ROW,
    Predictions,
    calibration,
    markdown_table,
    passes_label,
    quat_mean,
    report,
    seen_mask,
    shuffled_windows,
    summarize,
    table,
    training_passes,
)
from biloc_core.geometry import quat_from_euler, quat_mul


def test_summary_and_table_by_hand() -> None:
    s = summarize(np.array([1.0, 2.0, 6.0]), np.array([3.0, 1.0, 2.0]))
    assert s == {"mean_t_m": 3.0, "mean_r_deg": 2.0, "median_t_m": 2.0, "median_r_deg": 2.0, "n": 3}
    tab = table({"a": s, "b": summarize(np.array([5.0]), np.array([4.0]))})
    assert tab["average"]["mean_t_m"] == 4.0 and tab["average"]["mean_r_deg"] == 3.0
    assert tab["average"]["n"] == 4
    assert math.isnan(summarize(np.array([]), np.array([]))["mean_t_m"])
    md = markdown_table({"model": tab})
    assert "| model | 3.00 m / 2.00 deg | 5.00 m / 4.00 deg | 4.00 m / 3.00 deg |" in md


def test_quat_mean_is_sign_invariant_and_exact_for_symmetric_spread() -> None:
    base = quat_from_euler(0.1, -0.2, 1.0)
    qs = np.stack(
        [quat_mul(base, quat_from_euler(0, 0, a)) for a in (-0.2, 0.2)] + [-quat_mul(base, quat_from_euler(0, 0, 0.0))]
    )
    m = quat_mean(qs[None])[0]
    assert abs(np.dot(m, base)) == pytest.approx(1.0, abs=1e-12)


def test_seen_mask_radius_and_heading() -> None:
    t_train = np.array([[0.0, 0.0, 0.0]])
    q_train = quat_from_euler(0.0, 0.0, 0.0)[None]
    t = np.array([[3.0, 4.0, 0.0], [3.0, 4.1, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    q = quat_from_euler(np.zeros(4), np.zeros(4), np.radians([10.0, 0.0, 30.0, 31.0]))
    np.testing.assert_array_equal(seen_mask(t, q, t_train, q_train, 5.0, 30.0), [True, False, True, False])
    # heading wraps: 179 vs -179 deg differ by 2 deg
    q1 = quat_from_euler(0.0, 0.0, np.radians(179.0))[None]
    q2 = quat_from_euler(0.0, 0.0, np.radians(-179.0))[None]
    assert seen_mask(np.zeros((1, 3)), q1, np.zeros((1, 3)), q2, 5.0, 3.0)[0]


def test_calibration_of_a_calibrated_gaussian() -> None:
    # Hypotheses and truth drawn from the same Gaussian -> NEES ~ chi-square(3) (with K = 400 a small excess).
    rng = np.random.default_rng(0)
    n, k = 1500, 400
    centre = rng.normal(0, 50, size=(n, 3))
    scale = np.array([2.0, 1.0, 0.3])
    t_hyp = centre[:, None, :] + rng.normal(size=(n, k, 3)) * scale
    t_gt = centre + rng.normal(size=(n, 3)) * scale
    rv_h = rng.normal(size=(n, k, 3)) * 0.02
    rv_g = rng.normal(size=(n, 3)) * 0.02
    base = quat_from_euler(0.0, 0.0, 0.7)

    def rv_to_q(rv: np.ndarray) -> np.ndarray:
        ang = np.linalg.norm(rv, axis=-1, keepdims=True)
        return np.concatenate([np.cos(ang / 2), np.sin(ang / 2) * rv / ang], -1)

    q_hyp = quat_mul(base, rv_to_q(rv_h))
    q_gt = quat_mul(base, rv_to_q(rv_g))
    c = calibration(t_hyp, q_hyp, t_gt, q_gt)
    assert c["mean_nees_t"] == pytest.approx(3.0, rel=0.08)
    assert c["share_1sigma_t"] == pytest.approx(CHI2_3DOF[0], abs=0.03)
    assert c["share_2sigma_t"] == pytest.approx(CHI2_3DOF[1], abs=0.03)
    assert c["share_1sigma_xy"] == pytest.approx(CHI2_2DOF[0], abs=0.03)
    assert c["mean_nees_r"] == pytest.approx(3.0, rel=0.08)
    # Over-confident hypotheses (10x too tight) show up as NEES ~ 300.
    tight = centre[:, None, :] + rng.normal(size=(n, k, 3)) * scale * 0.1
    assert calibration(tight, q_hyp, t_gt, q_gt)["mean_nees_t"] > 200
    with pytest.raises(ConfigError, match="K >= 2"):
        calibration(t_hyp[:, :1], q_hyp[:, :1], t_gt, q_gt)


def _preds(name: str, n: int = 5, k: int = 3) -> Predictions:
    rng = np.random.default_rng(1)
    t_gt = rng.normal(size=(n, 3))
    q_gt = quat_from_euler(np.zeros(n), np.zeros(n), rng.uniform(-1, 1, n))
    t_hyp = t_gt[:, None] + np.array([1.0, 0.0, 0.0]) + rng.normal(0, 0.1, size=(n, k, 3))
    q_hyp = np.repeat(q_gt[:, None], k, axis=1)
    return Predictions(
        name=name,
        frame=np.arange(n) + 4,
        stamp_ns=np.arange(n, dtype=np.int64) * 100_000_000,
        t_gt=t_gt,
        q_gt=q_gt,
        t_hyp=t_hyp,
        q_hyp=q_hyp,
        extra={"t_meanpose": np.zeros((n, 3)), "q_meanpose": np.tile([1.0, 0, 0, 0], (n, 1))},
        seen=np.array([True, False, True, True, False]),
    )


def test_predictions_round_trip_and_report(tmp_path) -> None:
    p = _preds("drive_a")
    p.save_npz(tmp_path / "p.npz")
    p.save_csv(tmp_path / "p.csv")
    back = Predictions.load_npz(tmp_path / "p.npz")
    assert back.name == "drive_a"
    np.testing.assert_array_equal(back.t_hyp, p.t_hyp)
    np.testing.assert_array_equal(back.seen, p.seen)
    np.testing.assert_array_equal(back.extra["t_meanpose"], p.extra["t_meanpose"])
    lines = (tmp_path / "p.csv").read_text().splitlines()
    assert len(lines) == 6 and lines[0].startswith("frame,stamp_ns,tx")
    rows = report([back])
    k1 = rows["model (K=1)"]["sequences"]["drive_a"]
    err = np.linalg.norm(p.t_hyp[:, 0] - p.t_gt, axis=1)
    assert k1["mean_t_m"] == pytest.approx(err.mean())
    assert rows["model (K=1), seen"]["sequences"]["drive_a"]["n"] == 3
    assert rows["model (K=1), novel"]["sequences"]["drive_a"]["n"] == 2
    assert "Scan Context retrieval" not in rows
    assert rows["mean training pose"]["average"]["mean_t_m"] == pytest.approx(np.linalg.norm(p.t_gt, axis=1).mean())
    assert SHUFFLED_ROW not in rows
    p.extra["t_shuffled"], p.extra["q_shuffled"] = p.t_gt + 7.0, p.q_gt
    assert report([p])[SHUFFLED_ROW]["average"]["mean_t_m"] == pytest.approx(7.0 * math.sqrt(3))
    # retrieval split like the model: 0.5 m off on the seen frames, 40 m on the novel ones
    off = np.where(p.seen, 0.5, 40.0)
    p.extra["t_retrieval"] = p.t_gt + np.column_stack([off, np.zeros((5, 2))])
    p.extra["q_retrieval"] = p.q_gt
    got = report([p])
    assert got["Scan Context retrieval"]["average"]["mean_t_m"] == pytest.approx(off.mean())
    assert got["Scan Context retrieval, seen"]["sequences"]["drive_a"] == pytest.approx(
        {"mean_t_m": 0.5, "mean_r_deg": 0.0, "median_t_m": 0.5, "median_r_deg": 0.0, "n": 3}, abs=1e-4
    )
    assert got["Scan Context retrieval, novel"]["average"]["mean_t_m"] == pytest.approx(40.0)
    # by training passes: frames 0 and 2 passed by one sequence, frame 3 by two; rows only for the counts present
    p.passes = np.array([1, 0, 1, 2, 0])
    p.save_npz(tmp_path / "p.npz")
    p.save_csv(tmp_path / "p.csv")
    np.testing.assert_array_equal(Predictions.load_npz(tmp_path / "p.npz").passes, p.passes)
    assert (tmp_path / "p.csv").read_text().splitlines()[0].endswith(",seen,passes")
    got = report([p])
    one, two = got["model (K=1), passed by 1 training sequence"], got["model (K=1), passed by 2 training sequences"]
    assert one["sequences"]["drive_a"]["n"] == 2 and two["sequences"]["drive_a"]["n"] == 1
    assert one["average"]["mean_t_m"] == pytest.approx(err[[0, 2]].mean())
    assert two["average"]["mean_t_m"] == pytest.approx(err[3])
    assert got["Scan Context retrieval, passed by 2 training sequences"]["average"]["mean_t_m"] == pytest.approx(0.5)
    assert not any("passed by 0" in r or "passed by 3" in r for r in got)


def test_training_passes_counts_sequences_not_frames() -> None:
    """A place two frames of ONE sequence passed counts once; each sequence with a frame in the seen rule counts."""
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    t = np.array([[0.0, 0, 0], [50.0, 0, 0], [100.0, 0, 0]])
    seq_a = (np.array([[1.0, 0, 0], [2.0, 0, 0], [51.0, 0, 0]]), np.tile([1.0, 0, 0, 0], (3, 1)))
    seq_b = (np.array([[0.5, 0, 0], [80.0, 0, 0]]), np.tile([1.0, 0, 0, 0], (2, 1)))
    back = quat_from_euler(np.zeros(1), np.zeros(1), np.array([math.pi]))  # driven the other way
    seq_c = (np.array([[0.0, 0, 0]]), back)
    np.testing.assert_array_equal(training_passes(t, q, [seq_a, seq_b, seq_c]), [2, 1, 0])
    np.testing.assert_array_equal(training_passes(t, q, []), [0, 0, 0])
    assert passes_label(1) == "passed by 1 training sequence" and passes_label(3) == "passed by 3 training sequences"


@pytest.mark.parametrize("n", [2, 3, 10, 101])
def test_shuffled_windows_is_a_seeded_derangement(n: int) -> None:
    for seed in range(5):
        perm = shuffled_windows(n, seed)
        assert sorted(perm.tolist()) == list(range(n)) and not np.any(perm == np.arange(n))
        np.testing.assert_array_equal(perm, shuffled_windows(n, seed))
    assert n < 10 or not np.array_equal(shuffled_windows(n, 0), shuffled_windows(n, 1))
    assert shuffled_windows(1, 0).tolist() == [0]


def test_frame_conversion_maps_base_poses_to_sensor_poses() -> None:
    from biloc_core.evaluate import _convert_frame
    from biloc_core.geometry import compose

    rng = np.random.default_rng(4)
    n = 6
    t_base = rng.normal(0, 100, (n, 3))
    q_base = quat_from_euler(rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.uniform(-3, 3, n))
    t_ext, q_ext = np.array([1.1, 0.0, 1.85]), quat_from_euler(-0.007, 0.014, 0.021)
    t_sens, q_sens = compose(t_base, q_base, t_ext, q_ext)
    # a prediction 2 m off in base x: converted, it is the sensor pose of that (wrong) base pose
    t_pred = t_base + np.array([2.0, 0.0, 0.0])
    t_conv, q_conv = _convert_frame(t_pred[:, None], q_base[:, None], t_base, q_base, t_sens, q_sens)
    t_exp, q_exp = compose(t_pred, q_base, t_ext, q_ext)
    np.testing.assert_allclose(t_conv[:, 0], t_exp, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(q_conv[:, 0] * q_exp, -1)), 1.0, atol=1e-12)
