"""The raw Oxford Radar RobotCar layout end to end (issue 20): two sim-town drives written as raw Oxford sequences
(png scans, velodyne_left.timestamps, gps/ins.csv at a UTM offset of 5.7e6 m northing; test/integration_data.py)
-> ``biloc convert oxford`` -> a tiny model trained on one sequence (one epoch) -> ``biloc export`` -> ``replay
--clock`` of the other into the installed ``localizer`` (``use_sim_time``): ``/pose`` equals the OnlineLocalizer's
float64 output within 1e-6 m, which a float32 anywhere on that path would miss by up to 0.25 m at that offset."""

from __future__ import annotations

import signal
from pathlib import Path

import integration_data
import numpy as np
import pytest
from localizer_harness import Diagnostics, pose_stamp_ns, start_localizer
from ros_harness import Proc

from biloc_core.bags.poses import read_pose_track
from biloc_core.bags.reader import iter_clouds, open_bag
from biloc_core.cli import main
from biloc_core.inference import Estimate, LocalizerSettings, OnlineLocalizer

SEQ_TRAIN, SEQ_TEST = "2019-01-10-11-46-21", "2019-01-10-12-32-52"  # Oxford sequence names (any would do)
K = 4


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> Path:
    """The sim dataset's train_00 / test_00 as raw Oxford sequences, converted with ``biloc convert oxford``."""
    sim = integration_data.sim_dataset(tmp_path_factory)
    root = tmp_path_factory.mktemp("oxford")
    for drive, seq in (("train_00", SEQ_TRAIN), ("test_00", SEQ_TEST)):
        integration_data.write_oxford_sequence(sim / drive, root / "raw", seq)
    ext = integration_data.write_oxford_extrinsics(sim / "train_00", root / "extrinsics")
    argv = ["convert", "oxford", "--root", str(root / "raw"), "--out", str(root / "bags"), "--format", "png"]
    argv += ["--sequence", SEQ_TRAIN, "--sequence", SEQ_TEST, "--extrinsics", str(ext)]
    assert main(argv) == 0
    return root / "bags"


def test_converted_ground_truth_keeps_the_utm_offset(converted, tmp_path_factory) -> None:
    """The converted truth is the sim's plus the offset, in float64 (ins.csv written with repr): to 1e-6 m."""
    sim = integration_data.sim_dataset(tmp_path_factory)
    with open_bag(sim / "test_00") as reader:
        want = read_pose_track(reader, "/ground_truth")
    with open_bag(converted / SEQ_TEST) as reader:
        got = read_pose_track(reader, "/ground_truth")
        stamps = [s for s, _, _ in iter_clouds(reader, "/velodyne_points")]
    assert got.t.dtype == np.float64 and len(stamps) == integration_data.SIM_SCANS
    t_want, _, ok_want = want.interpolate(np.asarray(stamps))
    t_got, _, ok_got = got.interpolate(np.asarray(stamps))
    assert ok_want.all() and ok_got.all()
    offset = [integration_data.UTM_EASTING_M, integration_data.UTM_NORTHING_M, 0.0]
    np.testing.assert_allclose(t_got, t_want + offset, rtol=0, atol=1e-6)
    assert (t_got[:, 1] > 5.7e6).all()


def test_node_pose_equals_the_float64_pipeline_at_utm_scale(
    ros_prefix, ros_client, converted, tmp_path_factory, tmp_path
) -> None:
    from geometry_msgs.msg import PoseWithCovarianceStamped

    model = integration_data.train_tiny_deploy(converted / SEQ_TRAIN, tmp_path_factory.mktemp("oxford_model"))
    bag = converted / SEQ_TEST
    with open_bag(bag) as reader:
        clouds = list(iter_clouds(reader, "/velodyne_points"))
    poses = ros_client.collect("/pose", PoseWithCovarianceStamped)
    diag = Diagnostics(ros_client, "/biloc_localizer")
    node = start_localizer(
        ros_prefix, "-p", f"model:={model}", "-p", f"hypotheses:={K}", "-p", "use_sim_time:=true",
        "-p", "diagnostics_period_s:=0.1",
    )  # fmt: skip
    with node:
        node.wait_for(r"active: localizing clouds on /velodyne_points")
        ros_client.wait_for_publishers("/pose")  # our /pose subscription knows the node's before a pose goes out
        cmd = [ros_prefix.executable("replay"), bag, "--clock", "--topics", "/velodyne_points"]
        with Proc([*cmd, "--wait-for-subscribers", "20"], ros_prefix.env) as replay:
            assert replay.wait(timeout=120) == 0, replay.tail()
        _, _, values = diag.wait(
            lambda lv, m, v: v.get("scans received") == str(len(clouds)) and v.get("scans in flight") == "0",
            timeout=60,
            what="every scan processed",
        )
        ros_client.spin_until(lambda: len(poses) == int(values["scans localized"]), what="every pose published")
        assert node.stop(signal.SIGINT) == 0, node.tail()
    assert "Traceback" not in node.output + replay.output

    # a scan the worker only encoded (superseded by a newer one on a loaded machine) changes no later estimate
    assert int(values["scans localized"]) + int(values["dropped superseded"]) == len(clouds), values
    assert len(poses) >= len(clouds) // 2
    ref = OnlineLocalizer.from_file(model, LocalizerSettings(hypotheses=K))
    by_stamp = {stamp: ref.push(cloud, stamp) for stamp, _, cloud in clouds}
    assert all(isinstance(e, Estimate) for e in by_stamp.values())
    expected = [by_stamp[pose_stamp_ns(m)] for _, m in poses]
    got = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for _, m in poses])
    want = np.stack([e.t for e in expected])
    assert (want[:, 1] > 5.7e6).all(), "the model's poses are at the UTM offset"
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # the check discriminates: these positions are not float32 numbers (float32 steps by 0.5 m at 5.7e6)
    assert np.abs(want.astype(np.float32).astype(np.float64) - want).max() > 1e-3
