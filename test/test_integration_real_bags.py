"""The real bags of ../shared/data/real through the ``replay`` executable into the installed ``localizer`` (issue
20), with /clock and ``use_sim_time``, the Ouster topic remapped on the wire. test_ros_localizer.py publishes the same
clouds from pytest and switches sensors over the lifecycle; here the recorded timing, the bag-to-bag clock jumps
(2021 -> 2020 -> ... : ``replay`` keeps each bag's stamps) and the remap of a real user's command line are in the path.

The model is the committed standard deploy model (HDL-32E, docs/results/standard/models/biloc_s0.deploy.safetensors).
"""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from localizer_harness import DEPLOY, Diagnostics, pose_stamp_ns, start_localizer
from ros_harness import Proc

from biloc_core.bags.reader import default_cloud_topic, iter_clouds, open_bag
from biloc_core.inference import Estimate, LocalizerSettings, OnlineLocalizer

NODE = "/biloc_localizer"
OUSTER_REMAP = ["--remap", "/ouster/points:=/velodyne_points"]
RATE = 0.2  # the VLP-32C's 10 Hz scans 0.5 s apart: the node answers each before the next (none superseded)


def _clouds(bag: Path) -> list[tuple[int, str, object]]:
    with open_bag(bag) as reader:
        return list(iter_clouds(reader, default_cloud_topic(reader)))


def _run(ros_prefix, ros_client, bags: list[Path], *node_args: str):
    """The node (use_sim_time, the committed model, ``node_args``) and one ``replay --clock`` of ``bags``; returns
    (last diagnostics report, poses received, node Proc, scans) once every scan is processed and the node ended on
    SIGTERM. max_scan_age_s is off: the bags' clocks jump by years between bags (2024 -> 2021 -> 2020 -> 2021), so
    on a loaded machine a scan still queued at a forward jump would be dropped as stale, nondeterministically."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    n = sum(len(_clouds(b)) for b in bags)
    poses = ros_client.collect("/pose", PoseWithCovarianceStamped)
    diag = Diagnostics(ros_client, NODE)
    node = start_localizer(
        ros_prefix, "-p", f"model:={DEPLOY}", "-p", "use_sim_time:=true", "-p", "diagnostics_period_s:=0.1",
        "-p", "max_scan_age_s:=0.0", *node_args,
    )  # fmt: skip
    with node:
        node.wait_for(r"active: localizing clouds on /velodyne_points")
        ros_client.wait_for_publishers("/pose")  # our /pose subscription knows the node's before a pose goes out
        cmd = [ros_prefix.executable("replay"), *bags, "--clock", *OUSTER_REMAP, "--rate", str(RATE)]
        cmd += ["--wait-for-subscribers", "20"]
        with Proc(cmd, ros_prefix.env) as replay:
            assert replay.wait(timeout=120) == 0, replay.tail()
        report = diag.wait(
            lambda lv, m, v: v.get("scans received") == str(n) and v.get("scans in flight") == "0",
            timeout=60,
            what=f"the {n} scans processed",
        )
        assert node.stop(signal.SIGTERM) == 0 and node.signals_sent == [signal.SIGTERM], node.tail()
    assert "Traceback" not in node.output + replay.output, node.tail()
    return report, poses, node, n


def test_every_real_bag_against_the_hdl32e_model_is_one_sensor_mismatch(ros_prefix, ros_client, real_bags):
    """VLP-32C, OS-1, OS-2 and OS-0 one after another: the model's HDL-32E fits none; one ERROR, status ERROR with
    the reason, every scan counted as sensor_mismatch, no pose."""
    (level, message, values), poses, node, n = _run(ros_prefix, ros_client, real_bags)
    assert n == 8
    assert level == 2 and message.startswith("sensor mismatch"), (level, message)
    drops = {k: v for k, v in values.items() if k.startswith("dropped") and v != "0"}
    # the one-message Ouster bags arrive back to back: on a loaded machine one may be pushed out of the worker's
    # queue (overload) before it reaches the pipeline; every scan that reached it is a sensor mismatch
    mismatched, overload = int(values["dropped sensor_mismatch"]), int(values["dropped overload"])
    assert values["scans received"] == str(n) and mismatched >= n - 3 and mismatched + overload == n, drops
    assert values["scans localized"] == "0" and poses == []
    assert node.output.count("the clouds do not fit the model's sensor") == 1


@pytest.mark.parametrize("which", ["vlp32c", "os1_32_g"])
def test_a_real_bag_with_its_sensor_preset_is_localized(ros_prefix, ros_client, real_bags, which):
    """With the sensor's own ring table (``-p sensor:=...``; a warning that it is not the model's): a pose per scan
    (the 10 Hz VLP-32C's five scans clamp to the stream's first frame, as the seam's rule says), stamped with the
    cloud's recorded stamp, equal to the pipeline's; status OK."""
    vlp, os1 = real_bags[0], real_bags[1]
    bag = vlp if which == "vlp32c" else os1
    (level, message, values), poses, node, n = _run(ros_prefix, ros_client, [bag], "-p", f"sensor:={which}")
    ref = OnlineLocalizer.from_file(DEPLOY, LocalizerSettings(sensor=which))
    expected = [ref.push(cloud, stamp) for stamp, _, cloud in _clouds(bag)]
    assert all(isinstance(e, Estimate) for e in expected) and len(expected) == n == (5 if bag == vlp else 1)
    assert (level, message) == (0, "localizing"), (message, values)
    assert values["scans localized"] == str(n) and values["ring mapping"] == which
    assert "maps rings to rows instead of the model's 'hdl32e'" in node.output
    assert [pose_stamp_ns(m) for _, m in poses] == [e.stamp_ns for e in expected]
    got = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for _, m in poses])
    np.testing.assert_allclose(got, np.stack([e.t for e in expected]), rtol=0, atol=1e-9)
