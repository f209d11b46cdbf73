"""What a user runs, end to end (issue 20): ``replay --clock`` of a sim-town drive -> the installed ``localizer``
(``use_sim_time``) -> ``record`` -> ``biloc score``, against ``biloc localize`` and ``biloc evaluate`` on the same
drive; and the same graph with the replay faster than the node sustains.

The model is the tests' tiny real-valued one (test/synthetic_drives.tiny_recipe), trained here for one epoch on the
drive train_00 of sim-town ``tiny`` at sweep_stride 4 (0.4 s) and exported with ``biloc export`` to a deploy file
(test/integration_data.py; ~10 s), the drive localized is test_00 (30 scans). Every executable is the colcon-installed
one, resolved as ``ros2 run`` does (test/ros_harness.py). No timed assertion: the overload run checks invariants (the
counters add up, the age of a scan at processing start is bounded by the node's queues, not growing with the run).
"""

from __future__ import annotations

import json
import signal
from pathlib import Path

import integration_data
import numpy as np
import pytest
from localizer_harness import Diagnostics, params_file, pose_stamp_ns, start_localizer
from ros_harness import Proc

from biloc_core.bags.messages import POSE_ARRAY, POSE_COV_STAMPED, typestore
from biloc_core.bags.reader import iter_clouds, open_bag
from biloc_core.cli import main
from biloc_core.evaluate import Predictions, evaluate_model
from biloc_core.geometry import pose_errors
from biloc_core.inference import Estimate, LocalizerSettings, OnlineLocalizer

K, SEED = 4, 5  # not the defaults (8, 0): the parameters must reach the node
PERIOD_NS = integration_data.SIM_STRIDE * 100_000_000
PACED_RATE = 0.5  # a scan every 0.8 s: the node answers each before the next even on a loaded machine
NODE = "/biloc_localizer"
# online vs biloc evaluate: test_cli_localize.py's 1e-3 m plus a relative term, and 0.1 deg. evaluate decodes windows
# in batches, and with this one-epoch real-valued model (poses ~100 m off) the batch-dependent float32 rounding is
# amplified (measured: 24 of 30 stamps bit-identical, the others up to 4.6 cm apart at |t| ~ 860 m, i.e. 5e-5
# relative, and 0.05 deg); the committed binary model stays within test_inference.py's 1e-4 m.
EVAL_ATOL_M, EVAL_RTOL, EVAL_ATOL_DEG = 1e-3, 2e-4, 0.1


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    return integration_data.sim_dataset(tmp_path_factory) / "test_00"


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return integration_data.sim_deploy_model(tmp_path_factory)


def _clouds(bag: Path) -> list[tuple[int, str, object]]:
    with open_bag(bag) as reader:
        return list(iter_clouds(reader, "/velodyne_points"))


def _recorded(bag: Path) -> dict[str, tuple[str, list[object]]]:
    """topic -> (message type, deserialised messages in bag order)."""
    from rosbags.highlevel import AnyReader

    ts = typestore()
    out: dict[str, tuple[str, list[object]]] = {}
    with AnyReader([bag], default_typestore=ts) as r:
        for conn, _t, raw in r.messages():
            out.setdefault(conn.topic, (conn.msgtype, []))[1].append(ts.deserialize_cdr(bytes(raw), conn.msgtype))
    return out


def _start_graph(ros_prefix, ros_client, tmp_path: Path, model: Path, topics: list[str], **params):
    """record (``topics``) and the localizer (params file + use_sim_time), both running and matched."""
    values = {"model": str(model), "hypotheses": K, "seed": SEED, "use_sim_time": True, "diagnostics_period_s": 0.1}
    values.update(params)
    record = Proc(
        [ros_prefix.executable("record"), tmp_path / "recorded", "--topics", *topics],
        ros_prefix.env,
    )
    node = start_localizer(ros_prefix, "--params-file", str(params_file(tmp_path / "params.yaml", values)))
    node.wait_for(r"active: localizing clouds on /velodyne_points")
    for topic in topics:  # record subscribes each topic once its publisher is in the graph
        ros_client.spin_until(
            lambda t=topic: ros_client.node.count_subscribers(t) >= 1, what=f"record's subscription on {topic}"
        )
    return record, node


def _replay(ros_prefix, drive: Path, rate: float) -> Proc:
    cmd = [ros_prefix.executable("replay"), drive, "--clock", "--topics", "/velodyne_points", "--rate", str(rate)]
    return Proc([*cmd, "--wait-for-subscribers", "20"], ros_prefix.env)


def test_replay_node_record_score_equals_localize_and_evaluate(ros_prefix, ros_client, drive, model, tmp_path):
    """One pose per scan (the seam's rule answers every scan of a fresh stream), stamped with the cloud's stamp, in
    map / base_link, equal to the pipeline's; ``biloc score`` of the recording equals ``biloc localize``'s
    predictions and ``biloc evaluate``'s rows for the same K and seed on every frame both scored."""
    clouds = _clouds(drive)
    stamps = [s for s, _, _ in clouds]
    diag = Diagnostics(ros_client, NODE)
    record, node = _start_graph(ros_prefix, ros_client, tmp_path, model, ["/pose", "/pose_hypotheses"])
    with record, node:
        replay = _replay(ros_prefix, drive, PACED_RATE)
        with replay:
            assert replay.wait(timeout=120) == 0, replay.tail()
        _, _, values = diag.wait(
            lambda lv, m, v: v.get("scans received") == str(len(clouds)) and v.get("scans in flight") == "0",
            timeout=60,
            what="every scan processed",
        )
        assert node.stop(signal.SIGINT) == 0, node.tail()
        assert record.stop(signal.SIGINT) == 0, record.tail()
    for proc in (node, record, replay):
        assert "Traceback" not in proc.output, proc.tail()
    assert values["scans localized"] == str(len(clouds)) and values["scans dropped"] == "0", values

    # the recording: one pose and one hypothesis set per scan, the cloud's stamp, the global frame
    rec = _recorded(tmp_path / "recorded")
    assert (rec["/pose"][0], rec["/pose_hypotheses"][0]) == (POSE_COV_STAMPED, POSE_ARRAY)
    poses, hyps = rec["/pose"][1], rec["/pose_hypotheses"][1]
    assert [pose_stamp_ns(m) for m in poses] == stamps
    assert [pose_stamp_ns(m) for m in hyps] == stamps
    assert {m.header.frame_id for m in poses} == {m.header.frame_id for m in hyps} == {"map"}
    assert {len(m.poses) for m in hyps} == {K}

    # the seam's answer per scan, in float64: the node publishes exactly it
    ref = OnlineLocalizer.from_file(model, LocalizerSettings(hypotheses=K, seed=SEED))
    expected = [ref.push(cloud, stamp) for stamp, _, cloud in clouds]
    assert all(isinstance(e, Estimate) for e in expected)
    for msg, arr, est in zip(poses, hyps, expected, strict=True):
        p = msg.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], est.t, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(msg.pose.covariance).reshape(6, 6), est.covariance, rtol=1e-12)
        np.testing.assert_allclose(
            [[h.position.x, h.position.y, h.position.z] for h in arr.poses], est.t_hyp, atol=1e-9
        )

    # biloc score of the recording, biloc localize and biloc evaluate of the drive
    score_out, loc_out = tmp_path / "score", tmp_path / "localize"
    argv = ["score", "--estimates", str(tmp_path / "recorded"), "--truth", str(drive), "--no-plots"]
    assert main([*argv, "--out", str(score_out)]) == 0
    argv = ["localize", "--model", str(model), "--bags", str(drive), "--out", str(loc_out), "--no-progress"]
    assert main([*argv, "--hypotheses", str(K), "--seed", str(SEED)]) == 0
    ev = evaluate_model(str(model), [str(drive)], tmp_path / "eval", train_bags=[], hypotheses=K, seed=SEED)
    sc = Predictions.load_npz(score_out / "predictions" / "test_00.npz")
    lo = Predictions.load_npz(loc_out / "predictions" / "test_00.npz")
    p_ev = ev.predictions[0]
    both = np.intersect1d(np.intersect1d(sc.stamp_ns, lo.stamp_ns), p_ev.stamp_ns)
    assert both.tolist() == stamps, "every scan is scored by all three"

    def at(p: Predictions, key: str | None = None):
        i = np.searchsorted(p.stamp_ns, both)
        return i if key is None else p.extra[key][i]

    i_sc, i_lo, i_ev = at(sc), at(lo), at(p_ev)
    np.testing.assert_allclose(sc.t_gt[i_sc], p_ev.t_gt[i_ev], atol=1e-9)
    te_sc, re_sc = pose_errors(at(sc, "t_published"), at(sc, "q_published"), sc.t_gt[i_sc], sc.q_gt[i_sc])
    te_lo, re_lo = pose_errors(at(lo, "t_published"), at(lo, "q_published"), lo.t_gt[i_lo], lo.q_gt[i_lo])
    np.testing.assert_allclose(te_sc, te_lo, rtol=0, atol=1e-9)  # the same pipeline on the same clouds
    np.testing.assert_allclose(re_sc, re_lo, rtol=0, atol=1e-6)
    np.testing.assert_allclose(sc.t_hyp[i_sc], lo.t_hyp[i_lo], rtol=0, atol=1e-9)
    tm, qm = p_ev.kmean()
    scale = float(np.abs(sc.t_hyp).max())
    assert scale > 1.0, "the comparison is over real poses, not zeros"
    atol_m, atol_deg = EVAL_ATOL_M + EVAL_RTOL * scale, EVAL_ATOL_DEG
    te_km, re_km = pose_errors(tm[i_ev], qm[i_ev], p_ev.t_gt[i_ev], p_ev.q_gt[i_ev])
    np.testing.assert_allclose(te_sc, te_km, atol=atol_m)
    np.testing.assert_allclose(re_sc, re_km, atol=atol_deg)
    te_h0, re_h0 = pose_errors(sc.t_hyp[i_sc, 0], sc.q_hyp[i_sc, 0], sc.t_gt[i_sc], sc.q_gt[i_sc])
    te_k1, re_k1 = pose_errors(p_ev.t_pred[i_ev], p_ev.q_pred[i_ev], p_ev.t_gt[i_ev], p_ev.q_gt[i_ev])
    np.testing.assert_allclose(te_h0, te_k1, atol=atol_m)
    np.testing.assert_allclose(re_h0, re_k1, atol=atol_deg)
    rows = json.loads((score_out / "results.json").read_text())["rows"]
    for row, ev_row in (("published pose", "model (K-mean)"), ("hypothesis 0", "model (K=1)")):
        got, want = rows[row]["sequences"]["test_00"], ev.rows[ev_row]["sequences"]["test_00"]
        assert got["mean_t_m"] == pytest.approx(want["mean_t_m"], abs=atol_m), row
        assert got["median_t_m"] == pytest.approx(want["median_t_m"], abs=atol_m), row


def _int(values: dict[str, str], key: str) -> int:
    return int(values[key])


def test_replay_faster_than_the_node_sustains(ros_prefix, ros_client, drive, tmp_path):
    """The committed standard deploy model at K = 64 (a decode takes a few scan periods of ``replay --rate 20``, a
    scan every 20 ms): scans are dropped by cause, every counter adds up (received = localized + dropped by cause),
    every pose is recorded, the backlog stays within the node's bounded queue and the time a scan waits for the
    worker shows no growing trend over the drive."""
    from localizer_harness import DEPLOY

    from biloc_ros.localizer import PENDING_SCANS

    diag = Diagnostics(ros_client, NODE)
    params = {"hypotheses": 64, "max_scan_age_s": 0.0, "diagnostics_period_s": 0.05}
    record, node = _start_graph(ros_prefix, ros_client, tmp_path, DEPLOY, ["/pose"], **params)
    n = integration_data.SIM_SCANS
    with record, node:
        with _replay(ros_prefix, drive, 20) as replay:
            assert replay.wait(timeout=120) == 0, replay.tail()

        def quiet() -> bool:
            """1 s of reports (20) with the same count and nothing in flight: the replay is done and the node has
            taken every cloud the DDS reader still held (a shorter quiet once missed one taken late)."""
            reps = [v for _, _, v in diag.reports()[-20:]]
            return (
                len(reps) == 20
                and len({v["scans received"] for v in reps}) == 1
                and reps[-1]["scans received"] != "0"  # reports queued before the replay are drained first
                and all(v["scans in flight"] == "0" for v in reps)
            )

        ros_client.spin_until(quiet, timeout=120, what="the node done with every scan received")
        _, _, values = diag.reports()[-1]
        assert node.stop(signal.SIGINT) == 0, node.tail()
        assert record.stop(signal.SIGINT) == 0, record.tail()
    for proc in (node, record, replay):
        assert "Traceback" not in proc.output, proc.tail()

    received, localized = _int(values, "scans received"), _int(values, "scans localized")
    causes = {k[len("dropped ") :]: int(v) for k, v in values.items() if k.startswith("dropped ")}
    assert n // 2 < received <= n, values  # the DDS reader (KEEP_LAST 5) may drop some before the node sees them
    assert received == localized + _int(values, "scans dropped") == localized + sum(causes.values()), values
    assert causes["superseded"] + causes["overload"] > 0, "the replay did not outrun the node"
    assert {k for k, v in causes.items() if v} <= {"superseded", "overload", "window_incomplete"}, causes
    assert 0 < localized < received
    assert len(_recorded(tmp_path / "recorded")["/pose"][1]) == localized

    # the backlog is bounded: a scan waits in the worker's queue of PENDING_SCANS or is in its hands (counted from
    # the subscription callback on), in every report (an unbounded queue would hold most of the drive); and the time
    # a scan waits (receive -> processing start, the node's "queue wait") does not grow over the drive: the later
    # reports' median stays within twice the earlier maxima (a factor for a machine shared with other work)
    reps = [v for _, _, v in diag.reports()]
    in_flight = [int(v["scans in flight"]) for v in reps]
    assert max(in_flight) <= PENDING_SCANS + 1, in_flight
    assert max(in_flight) >= 2, "the queue was used"
    waits = [float(v["queue wait max (ms)"]) for v in reps if v["queue wait samples"] != "0"]
    assert len(waits) >= 4, waits
    half = len(waits) // 2
    assert float(np.median(waits[half:])) <= 2 * max(waits[:half]), waits
