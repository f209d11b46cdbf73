"""``record`` (issue 20), started as ``ros2 run biloc_ros record`` resolves it from the colcon-built prefix: what a
pytest publisher sends is in the bag after SIGINT or SIGTERM (byte-identical, in order, nothing received lost), the
subscription follows the publishers' QoS, and bad arguments give one clear error."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from ros_harness import Proc, cloud_cdr, same_payload

S = 1_000_000_000
T0 = 1_700_000_000 * S


def _clouds(n: int) -> list[bytes]:
    rng = np.random.default_rng(7)
    return [
        cloud_cdr(T0 + k * S // 10, "velodyne", rng.normal(size=(300, 3)).astype(np.float32), np.full(300, 3.0))
        for k in range(n)
    ]


def _read(bag: Path) -> dict[str, tuple[list[bytes], list]]:
    """topic -> (payloads in bag order, the offered QoS profiles recorded for it)."""
    from rosbags.rosbag2 import Reader

    out: dict[str, tuple[list[bytes], list]] = {}
    with Reader(bag) as r:
        for c in r.connections:
            out[c.topic] = ([], list(c.ext.offered_qos_profiles))
        stamps = []
        for conn, t, raw in r.messages():
            out[conn.topic][0].append(bytes(raw))
            stamps.append(t)
    assert stamps == sorted(stamps)  # receive stamps on the node's clock, in order
    return out


def _start(ros_prefix, out: Path, *topics: str, storage: str = "mcap", env=None) -> Proc:
    exe = ros_prefix.executable("record")
    proc = Proc([exe, out, "--topics", *topics, "--storage", storage], env or ros_prefix.env)
    proc.wait_for(r"recording .* into")
    return proc


@pytest.mark.parametrize("run", range(3))
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_record_signal_closes_the_bag_with_everything_received(
    ros_prefix, ros_client, tmp_path: Path, sig: int, run: int
) -> None:
    from rclpy.duration import Duration
    from sensor_msgs.msg import PointCloud2

    bag = tmp_path / f"rec_{run}"
    proc = _start(ros_prefix, bag, "/velodyne_points", storage="mcap" if run % 2 == 0 else "sqlite3")
    # the publisher appears after record started: record finds it in the graph and subscribes (reliable: the
    # publisher is reliable)
    pub = ros_client.publisher("/velodyne_points", PointCloud2, ros_client.qos(depth=100))
    clouds = _clouds(30)
    ros_client.publish_when_matched(pub, clouds[:20])
    assert pub.wait_for_all_acked(Duration(seconds=20))  # record's reader has all 20
    for raw in clouds[20:]:  # 10 more in flight as the signal arrives
        pub.publish(raw)
    code = proc.stop(sig)
    assert code == 0 and proc.signals_sent == [sig], proc.tail()
    assert "Traceback" not in proc.output
    payloads, qos = _read(bag)["/velodyne_points"]
    # a prefix of what was sent (reliable, in order), at least everything acknowledged before the signal
    assert 20 <= len(payloads) <= 30
    assert all(same_payload(got, sent) for got, sent in zip(payloads, clouds, strict=False))
    assert [q.reliability.name for q in qos] == ["RELIABLE"]
    assert f"record: wrote {len(payloads)} messages to {bag} (/velodyne_points {len(payloads)})" in proc.output


def test_record_best_effort_publisher_and_several_topics(ros_prefix, ros_client, tmp_path: Path) -> None:
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2

    from biloc_core.bags.messages import make_odometry, typestore

    bag = tmp_path / "rec"
    proc = _start(ros_prefix, bag, "/velodyne_points", "odom", "/never_published")
    clouds = ros_client.publisher("/velodyne_points", PointCloud2, ros_client.qos(reliable=False, depth=10))
    odom = ros_client.publisher("/odom", Odometry, ros_client.qos(depth=100))
    ros_client.wait_for_subscribers(clouds)
    ros_client.wait_for_subscribers(odom)
    proc.wait_for("subscribed /velodyne_points .*best_effort")
    sent_odom = [
        bytes(
            typestore().serialize_cdr(
                make_odometry(T0 + k, "map", "base_link", np.array([k, 0.0, 0.0]), np.array([1.0, 0, 0, 0])),
                "nav_msgs/msg/Odometry",
            )
        )
        for k in range(5)
    ]
    for raw in sent_odom:
        odom.publish(raw)
    cloud = _clouds(1)[0]
    clouds.publish(cloud)
    from rclpy.duration import Duration

    assert odom.wait_for_all_acked(Duration(seconds=20))
    proc.wait_for(r"subscribed /odom")
    assert proc.stop(signal.SIGINT) == 0, proc.tail()
    got = _read(bag)
    assert set(got) == {"/velodyne_points", "/odom"}  # a topic that never appeared has no connection
    assert all(same_payload(a, b) for a, b in zip(got["/odom"][0], sent_odom, strict=True))
    assert [q.reliability.name for q in got["/velodyne_points"][1]] == ["BEST_EFFORT"]
    # best effort over loopback with the large-SHM profile: the one small cloud arrives (at most once)
    assert len(got["/velodyne_points"][0]) <= 1
    assert all(same_payload(a, cloud) for a in got["/velodyne_points"][0])


def test_record_skips_a_type_it_cannot_import(ros_prefix, ros_client, tf2_msgs_env, tmp_path: Path) -> None:
    # the test process publishes tf2_msgs/TFMessage (the stand-in); record runs without it: named and skipped
    from tf2_msgs.msg import TFMessage

    bag = tmp_path / "rec"
    proc = _start(ros_prefix, bag, "/tf")
    pub = ros_client.publisher("/tf", TFMessage)
    proc.wait_for(r"not recording /tf: message type tf2_msgs/msg/TFMessage: its package 'tf2_msgs' is not installed")
    assert pub.get_subscription_count() == 0
    assert proc.stop(signal.SIGTERM) == 0
    assert _read(bag) == {}
    # with tf2_msgs in its environment it records the topic
    bag2 = tmp_path / "rec2"
    proc = _start(ros_prefix, bag2, "/tf", env=tf2_msgs_env.with_env(ros_prefix.env))
    msg = TFMessage()
    ros_client.publish_when_matched(pub, [msg])
    from rclpy.duration import Duration

    assert pub.wait_for_all_acked(Duration(seconds=20))
    assert proc.stop(signal.SIGINT) == 0, proc.tail()
    (payload,) = _read(bag2)["/tf"][0]
    from rclpy.serialization import serialize_message

    assert same_payload(payload, serialize_message(msg))


def test_record_errors(ros_prefix, tmp_path: Path) -> None:
    exe = ros_prefix.executable("record")
    with Proc([exe, tmp_path, "--topics", "/a"], ros_prefix.env) as proc:
        assert proc.wait() == 2
    assert proc.lines == [f"record: error: output {tmp_path} already exists; expected a new path"]
    with Proc([exe, tmp_path / "x", "--topics", "/a", "--storage", "bagfile"], ros_prefix.env) as proc:
        assert proc.wait() == 2
    assert "invalid choice: 'bagfile'" in proc.output and not (tmp_path / "x").exists()
    with Proc([exe, tmp_path / "y"], ros_prefix.env) as proc:
        assert proc.wait() == 2
    assert "the following arguments are required: --topics" in proc.output
