"""results/demo from a score folder and a recorded /diagnostics: known errors, passes, NEES and latency in, the
exact summary.json schema and figures out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from biloc_core.bags.messages import make_header, typestore
from biloc_core.bags.writer import BagWriter
from biloc_core.demo_report import (
    COVERED_PASSES,
    accuracy,
    covered_and_all,
    latency_from_diagnostics,
    write_demo_results,
)
from biloc_core.errors import TopicError
from biloc_core.evaluate import Predictions
from biloc_core.geometry import quat_from_euler

DIAG = "diagnostic_msgs/msg/DiagnosticArray"


def _diagnostics_bag(path, statuses: list[list[tuple[str, str]]]) -> None:
    ts = typestore()
    arr, st, kv = (
        ts.types[DIAG],
        ts.types["diagnostic_msgs/msg/DiagnosticStatus"],
        ts.types["diagnostic_msgs/msg/KeyValue"],
    )
    with BagWriter(path) as w:
        for i, values in enumerate(statuses):
            stamp = (i + 1) * 1_000_000_000
            status = st(
                level=0,
                name="biloc_localizer: localizer",
                message="ok",
                hardware_id="",
                values=[kv(key=k, value=v) for k, v in values],
            )
            w.write_raw("/diagnostics", DIAG, stamp, arr(header=make_header(stamp, ""), status=[status]))


def test_accuracy_of_known_errors():
    n = 10
    t_gt = np.zeros((n, 3))
    t_est = np.zeros((n, 3))
    t_est[:, 0] = np.arange(n, dtype=float)  # errors 0..9 m
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    q_est = quat_from_euler(np.zeros(n), np.zeros(n), np.radians(np.full(n, 2.0)))  # 2 deg yaw everywhere
    nees = np.array([0.5, 1, 2, 3, 4, 5, 6, 7, np.nan, 9.0])
    a = accuracy(t_est, q_est, t_gt, q, nees)
    assert a["frames"] == 10
    assert a["median_position_m"] == pytest.approx(4.5)
    assert a["p90_position_m"] == pytest.approx(8.1)
    assert a["median_orientation_deg"] == pytest.approx(2.0, abs=1e-6)
    assert a["coverage_2sigma"] == pytest.approx(5 / 9)  # NaN rows (no covariance) left out
    assert accuracy(t_est, q_est, t_gt, q)["coverage_2sigma"] is None
    passes = np.array([0, 1, 2, 3, 4, 5, 6, 7, 7, 7])
    both = covered_and_all(passes, t_est, q_est, t_gt, q, nees)
    assert both["covered"]["frames"] == int((passes >= COVERED_PASSES).sum()) == 6
    assert both["covered"]["median_position_m"] == pytest.approx(6.5)  # errors 4..9 m
    assert both["all"] == a
    with pytest.raises(ValueError, match="training passes"):
        covered_and_all(None, t_est, q_est, t_gt, q)


def test_latency_from_the_last_status_that_states_it(tmp_path):
    bag = tmp_path / "rec"
    _diagnostics_bag(
        bag,
        [
            [("latency_p50_ms", "40.0"), ("latency_p99_ms", "90.5")],
            [("scans received", "12")],  # no latency: skipped
            [("receive_to_publish_p50_s", "0.031"), ("receive_to_publish_p99_s", "0.062"), ("kernel_path", "avx2")],
            [("latency p50 (ms)", "nan"), ("latency p99 (ms)", "nan")],  # no sample in the window: skipped
        ],
    )
    lat = latency_from_diagnostics(bag)
    assert lat == {"p50": pytest.approx(31.0), "p99": pytest.approx(62.0)}
    empty = tmp_path / "none"
    _diagnostics_bag(empty, [[("scans_received", "3")]])
    with pytest.raises(TopicError, match="latency"):
        latency_from_diagnostics(empty)
    with pytest.raises(TopicError, match="/other"):
        latency_from_diagnostics(bag, "/other")


def test_write_demo_results_schema_and_files(tmp_path):
    n = 30
    rng = np.random.default_rng(0)
    t_gt = np.stack([np.linspace(0, 60, n), np.zeros(n), np.zeros(n)], 1)
    t_pub = t_gt + rng.normal(0, 1.0, (n, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    cov = np.tile(np.eye(6), (n, 1, 1))
    passes = np.where(np.arange(n) < 20, 5, 1)
    pred = Predictions(
        name="demo",
        frame=np.arange(n),
        stamp_ns=np.arange(n, dtype=np.int64) * 400_000_000,
        t_gt=t_gt,
        q_gt=q,
        t_hyp=np.repeat(t_pub[:, None], 2, 1),
        q_hyp=np.repeat(q[:, None], 2, 1),
        extra={
            "t_published": t_pub,
            "q_published": q,
            "covariance": cov,
            "nees_translation_3d": np.sum((t_pub - t_gt) ** 2, 1),
            "t_meanpose": np.tile(t_gt.mean(0), (n, 1)),
            "q_meanpose": q,
        },
        passes=passes,
        seen=passes > 0,
    )
    score = tmp_path / "score"
    (score / "predictions").mkdir(parents=True)
    pred.save_npz(score / "predictions" / "demo.npz")
    (score / "results.md").write_text("# Scores of `/pose`\n\n| Method | demo |\n", encoding="utf-8")
    rec = tmp_path / "rec"
    _diagnostics_bag(rec, [[("latency p50 (ms)", "12.5"), ("latency p99 (ms)", "20.0")]])  # the node's keys
    out = tmp_path / "results"
    summary = write_demo_results(out, score, rec, "biloc-t-demo.deploy.safetensors", [("biloc score ...", 3.25)])
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    keys = {"frames", "median_position_m", "median_orientation_deg", "p90_position_m", "coverage_2sigma"}
    assert set(on_disk) == {"covered", "all", "latency_ms", "model", "cpu"}
    assert set(on_disk["covered"]) == keys and set(on_disk["all"]) == keys
    assert on_disk["covered"]["frames"] == 20 and on_disk["all"]["frames"] == n
    err = np.linalg.norm(t_pub - t_gt, axis=1)
    assert on_disk["all"]["median_position_m"] == pytest.approx(np.median(err))
    assert on_disk["covered"]["p90_position_m"] == pytest.approx(np.percentile(err[:20], 90))
    assert on_disk["all"]["coverage_2sigma"] == pytest.approx(np.mean(err**2 <= 4.0))
    assert on_disk["latency_ms"] == {"p50": 12.5, "p99": 20.0}
    assert on_disk["cpu"]
    for name in ("trajectory.png", "error_cdf.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "p50 12.5 ms" in md and "`biloc score ...`" in md and "### Scores of `/pose`" in md
