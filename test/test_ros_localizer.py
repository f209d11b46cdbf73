"""The installed ``localizer`` (issue 19) as a process of its own, driven over DDS from pytest: a pose per scan equal
to the pipeline's, parameters from a params file and remapping, bad input interleaved with good clouds and the
counters in /diagnostics, the reset service, lifecycle transitions, the real bags, TF in both modes."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
from localizer_harness import (
    DEPLOY,
    PERIOD_NS,
    Diagnostics,
    S,
    bad_clouds,
    call,
    change_state,
    end_stamped,
    get_state,
    make_drive,
    params_file,
    pose_stamp_ns,
    restamp,
    set_parameters,
    start_localizer,
)

from biloc_core.inference import FLOOR_M2, Estimate, LocalizerSettings, OnlineLocalizer
from biloc_ros.cloud_input import decode_points, read_header

N_GOOD = 14


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return make_drive(tmp_path_factory.mktemp("node_drive"), n=N_GOOD)


def _msgs():
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2

    return PointCloud2, PoseWithCovarianceStamped, PoseArray


def _pipeline_estimate(loc: OnlineLocalizer, raw: bytes) -> Estimate:
    h = read_header(raw)
    out = loc.push(decode_points(h, 10**7), h.stamp_ns)
    assert isinstance(out, Estimate), out
    return out


def _assert_pose_equals(msg, est: Estimate, frame: str = "map") -> None:
    assert pose_stamp_ns(msg) == est.stamp_ns and msg.header.frame_id == frame
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    np.testing.assert_allclose([p.x, p.y, p.z], est.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose([o.w, o.x, o.y, o.z], est.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(msg.pose.covariance).reshape(6, 6), est.covariance, rtol=1e-12, atol=0)


def test_poses_equal_the_pipeline_and_bad_input_is_dropped_and_counted(ros_prefix, ros_client, drive, tmp_path):
    """Params file + remapping; a pose per good scan with the pipeline's pose, covariance and hypotheses; every bad
    variant between two good clouds dropped, never answered, counted by cause; ~/reset empties the window."""
    PointCloud2, PoseCov, PoseArray = _msgs()
    from std_srvs.srv import Trigger

    values = {
        "model": str(DEPLOY),
        "hypotheses": 4,
        "seed": 7,
        "sensor_frame_id": "velodyne",
        "max_scan_age_s": 5.0,
        "diagnostics_period_s": 0.2,
        "global_frame": "world",
        # the committed model's K = 4 spread on this drive is near the default 5 m threshold (5.7 m on AMD EPYC
        # avx512): this test checks counters and an OK status; the ambiguity gate has its own test below
        "ambiguity_threshold_m": 1000.0,
    }
    pfile = params_file(tmp_path / "params.yaml", values)
    poses = ros_client.collect("/robot/pose", PoseCov)
    hyps = ros_client.collect("/robot/pose_hypotheses", PoseArray)
    diag = Diagnostics(ros_client, "/robot/biloc_localizer")
    pub = ros_client.publisher("/lidar/points", PointCloud2)
    proc = start_localizer(
        ros_prefix, "--params-file", str(pfile), "-r", "__ns:=/robot", "-r", "velodyne_points:=/lidar/points"
    )
    with proc:
        proc.wait_for(r"active: localizing clouds on /lidar/points")
        ros_client.wait_for_subscribers(pub)
        ros_client.wait_for_publishers("/robot/pose")
        t0 = time.time_ns()  # stamps near now: max_scan_age_s 5 s is measured on the node's (wall) clock
        stamps = [t0 + k * PERIOD_NS for k in range(N_GOOD)]
        good = [restamp(raw, st) for raw, st in zip(drive.clouds, stamps, strict=True)]
        reset_after = 7
        bad: list[tuple[str, bytes]] = []
        for k in range(1, N_GOOD):
            variants = bad_clouds(good[0], stamps[k - 1] + PERIOD_NS // 2)
            variants["duplicate_stamp"] = good[k - 1]
            variants["out_of_order"] = restamp(good[k - 1], stamps[k - 1] - PERIOD_NS // 2)
            variants["stale"] = restamp(good[k - 1], time.time_ns() - 30 * S)
            bad.append(sorted(variants.items())[k - 1])
        assert len(bad) == N_GOOD - 1 == len(variants)
        for k in range(N_GOOD):
            if k == reset_after:
                resp = call(ros_client, Trigger, "/robot/biloc_localizer/reset", Trigger.Request())
                assert resp.success, resp.message
            if k > 0:
                pub.publish(bad[k - 1][1])  # never answered: the next pose is the next good cloud's
            pub.publish(good[k])
            try:
                ros_client.spin_until(lambda k=k: len(poses) > k and len(hyps) > k, what=f"the pose of scan {k}")
            except AssertionError as err:
                raise AssertionError(f"{err}\n{proc.tail()}") from None
        level, message, values = diag.wait(
            lambda lv, m, v: v.get("scans received") == str(2 * N_GOOD - 1) and v.get("scans in flight") == "0",
            what="every scan counted",
        )
        assert proc.stop(signal.SIGINT) == 0, proc.tail()
    assert "Traceback" not in proc.output

    ref = OnlineLocalizer.from_file(DEPLOY, LocalizerSettings(hypotheses=4, seed=7, max_scan_age_s=5.0))
    expected = []
    for k, raw in enumerate(good):
        if k == reset_after:
            ref.reset()
        expected.append(_pipeline_estimate(ref, raw))
    assert len(poses) == N_GOOD and len(hyps) == N_GOOD
    for (_, msg), (_, arr), est in zip(poses, hyps, expected, strict=True):
        _assert_pose_equals(msg, est, frame="world")
        assert pose_stamp_ns(arr) == est.stamp_ns and arr.header.frame_id == "world" and len(arr.poses) == 4
        np.testing.assert_allclose(
            [[p.position.x, p.position.y, p.position.z] for p in arr.poses], est.t_hyp, atol=1e-9
        )
    assert expected[reset_after].window_stamps_ns.tolist() == [stamps[reset_after]] * 3  # the reset took effect

    # the counters add up, by cause
    causes = [name.split("/")[0] for name, _ in bad]
    assert values["scans localized"] == str(N_GOOD)
    assert int(values["scans dropped"]) == len(bad)
    for cause in set(causes):
        assert values[f"dropped {cause}"] == str(causes.count(cause)), cause
    defects = [name.split("/")[1] for name, _ in bad if name.startswith("malformed")]
    for d in set(defects):
        assert values[f"malformed {d}"] == str(defects.count(d)), d
    assert values["dropped superseded"] == "0" and values["dropped overload"] == "0"
    assert level == 0 and message == "localizing", (level, message)
    assert values["model file"] == str(DEPLOY) and values["kernel path"]
    assert values["extrinsic source"] == "the model file" and values["stamp convention (clouds)"] == "start"
    assert float(values["latency p50 (ms)"]) > 0
    out = proc.output
    for cause in (
        "malformed cloud dropped (layout)",
        "malformed cloud dropped (cdr)",
        "malformed cloud dropped (huge)",
        "sensor_frame_id is 'velodyne'",
        "stale scan",
        "(duplicate_stamp)",
        "(out_of_order)",
        "(too_few_points)",
    ):
        assert cause in out, cause


def _first_point_time(raw: bytes) -> float:
    h = read_header(raw)
    return float(decode_points(h, 10**7).time.min())


def test_lifecycle_real_bags_sensor_check_and_stamp_convention(ros_prefix, ros_client, real_bags, drive):
    """autostart false: a model that does not load fails configure; then each real bag with its expected status:
    the model's HDL-32E against a VLP-32C and three Ouster sensors is a sensor mismatch (one ERROR), and with the
    sensor's own preset the scans are localized (the Ouster topic remapped); sweep-end stamps are moved to the
    model's sweep-start convention."""
    from rosbags.highlevel import AnyReader

    PointCloud2, PoseCov, _ = _msgs()
    vlp, *ousters = real_bags
    node = "/biloc_localizer"
    poses = ros_client.collect("/pose", PoseCov)
    diag = Diagnostics(ros_client, node)
    pub = ros_client.publisher("/ouster/points", PointCloud2)

    def bag_clouds(bag: Path) -> list[bytes]:
        with AnyReader([bag]) as r:
            return [bytes(raw) for c, _, raw in r.messages() if c.msgtype == "sensor_msgs/msg/PointCloud2"]

    proc = start_localizer(
        ros_prefix,
        "-p",
        "autostart:=false",
        "-p",
        "model:=/nonexistent/model.safetensors",
        "-p",
        "max_scan_age_s:=0.0",
        "-p",
        "diagnostics_period_s:=0.2",
        "-r",
        "velodyne_points:=/ouster/points",
    )
    with proc:
        proc.wait_for("autostart is false")
        assert get_state(ros_client, node) == "unconfigured"
        assert not change_state(ros_client, node, "configure")
        proc.wait_for(r"configure failed: model file '/nonexistent/model.safetensors' does not exist")
        diag.wait(lambda lv, m, v: lv == 2 and "does not exist" in m, what="ERROR after the failed configure")
        assert get_state(ros_client, node) == "unconfigured"

        def run(bag: Path, sensor: str, answered: bool) -> tuple[int, str, dict[str, str], int]:
            """Configure with ``sensor``, publish the bag's clouds (one at a time, waiting for its pose, when
            ``answered``); the report once all are counted, and the number of poses that came."""
            if get_state(ros_client, node) == "active":
                assert change_state(ros_client, node, "deactivate")
                assert change_state(ros_client, node, "cleanup")
            assert all(set_parameters(ros_client, node, {"model": str(DEPLOY), "sensor": sensor}))
            assert change_state(ros_client, node, "configure") and change_state(ros_client, node, "activate")
            assert get_state(ros_client, node) == "active"
            ros_client.wait_for_subscribers(pub)
            before, mark = len(poses), diag.mark()
            clouds = bag_clouds(bag)
            for i, raw in enumerate(clouds):
                pub.publish(raw)
                if answered:
                    ros_client.spin_until(lambda i=i: len(poses) > before + i, what=f"pose {i} of {bag.name}")
            return diag.wait(
                lambda lv, m, v: v.get("scans received") == str(len(clouds)) and v.get("scans in flight") == "0",
                what=f"{bag.name} processed",
                since=mark,
            ) + (len(poses) - before,)

        for bag in (vlp, ousters[0]):
            level, message, values, n = run(bag, "", answered=False)
            assert level == 2 and message.startswith("sensor mismatch") and n == 0, (bag, message)
            # published back to back: a scan may be pushed out of the worker's queue (overload) before it reaches
            # the pipeline; every scan that reached it is a sensor mismatch, and none is localized
            mismatched, overload = int(values["dropped sensor_mismatch"]), int(values["dropped overload"])
            assert mismatched >= 1 and mismatched + overload == int(values["scans received"]), values
            assert values["scans localized"] == "0", values
        assert proc.output.count("the clouds do not fit the model's sensor") == 2  # one ERROR per configure

        for bag, sensor in ((vlp, "vlp32c"), *zip(ousters, ("os1_32_g", "os2_32_u0", "os0_32_u1"), strict=True)):
            level, message, values, n = run(bag, sensor, answered=True)
            expected = 5 if bag == vlp else 1
            assert (level, message, n) == (0, "localizing", expected), (bag, message, values)
            assert values["ring mapping"] == sensor and values["model sensor"] == "hdl32e"
        assert "maps rings to rows instead of the model's 'hdl32e'" in proc.output

        # the stamp convention: sweep-END-stamped clouds (velodyne driver style) for a model trained on sweep-start
        # stamps: each pose is stamped at its sweep's start (header stamp + the first point's time)
        assert change_state(ros_client, node, "deactivate") and change_state(ros_client, node, "cleanup")
        assert all(set_parameters(ros_client, node, {"sensor": ""}))
        assert change_state(ros_client, node, "configure") and change_state(ros_client, node, "activate")
        before, t0 = len(poses), time.time_ns()
        starts = [t0 + k * PERIOD_NS for k in range(3)]
        for k, st in enumerate(starts):
            raw, end_ns = end_stamped(drive.clouds[k], st)
            assert end_ns > st + 50_000_000  # a sweep of ~0.1 s
            pub.publish(raw)
            ros_client.spin_until(lambda k=k: len(poses) > before + k, what=f"end-stamped pose {k}")
        # the sweep's start: the original stamp plus its first point's time (float32 times: ~10 ns resolution)
        want = [st + round(_first_point_time(drive.clouds[k]) * 1e9) for k, st in enumerate(starts)]
        got = [pose_stamp_ns(m) for _, m in poses[before:]]
        assert all(abs(g - w) <= 100 for g, w in zip(got, want, strict=True)), (got, want)
        proc.wait_for(r"the clouds are stamped at the sweep end .* the model was trained on sweep-start stamps")

        # ambiguity: with a 0 m threshold every K = 8 estimate is ambiguous: published with its (large) covariance,
        # status WARN
        assert change_state(ros_client, node, "deactivate") and change_state(ros_client, node, "cleanup")
        assert all(set_parameters(ros_client, node, {"ambiguity_threshold_m": 0.0}))
        assert change_state(ros_client, node, "configure") and change_state(ros_client, node, "activate")
        before, mark = len(poses), diag.mark()
        pub.publish(restamp(drive.clouds[0], time.time_ns()))
        ros_client.spin_until(lambda: len(poses) > before, what="the ambiguous pose")
        level, message, values = diag.wait(lambda lv, m, v: v.get("scans localized") == "1", since=mark)
        spread = float(values["hypothesis spread (m)"])
        assert level == 1 and message.startswith(f"ambiguous: hypotheses spread {spread:.2f} m"), message
        assert values["ambiguous estimates"] == "1" and spread > 0
        cov = np.asarray(poses[-1][1].pose.covariance).reshape(6, 6)
        assert cov[0, 0] + cov[1, 1] + cov[2, 2] == pytest.approx(spread**2 * 8 / 7 + 3 * FLOOR_M2, rel=1e-2)

        # inactive: clouds are counted, not localized
        assert change_state(ros_client, node, "deactivate")
        before = len(poses)
        pub.publish(bag_clouds(ousters[0])[0])
        level, message, values = diag.wait(lambda lv, m, v: v.get("dropped inactive") == "1", what="inactive drop")
        assert level == 1 and "inactive" in message and len(poses) == before
        assert proc.stop(signal.SIGTERM) == 0, proc.tail()
    assert "Traceback" not in proc.output


def test_a_model_that_does_not_load_ends_the_node_with_exit_2(ros_prefix, tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\0" * 64)
    proc = start_localizer(ros_prefix, "-p", f"model:={junk}")
    with proc:
        assert proc.wait(timeout=120) == 2
    assert f"localizer: error: configure failed: {str(junk)!r} is not a readable safetensors file" in proc.output
    assert "Traceback" not in proc.output
