"""``replay`` (issue 20), started exactly as ``ros2 run biloc_ros replay`` resolves it from the colcon-built prefix,
into a pytest subscriber over DDS: bytes, order, /clock, topic selection, remapping, time window, rate, loop, errors."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from ros_harness import Proc, assert_same_payloads, same_payload

from biloc_core.bags.writer import BagWriter

S = 1_000_000_000
T0 = 1_700_000_000 * S


def _write_ros2_bag(path: Path, storage: str = "mcap") -> None:
    """1 s of a small drive: 10 clouds at 10 Hz (/velodyne_points), odometry at 50 Hz (/odom), one /tf_static."""
    rng = np.random.default_rng(0)
    with BagWriter(path, storage=storage) as w:
        w.write_tf_static(T0, [("base_link", "velodyne", np.array([0.3, 0.0, 1.8]), np.array([1.0, 0, 0, 0]))])
        for k in range(50):
            w.write_odometry(
                "/odom", T0 + k * S // 50, "map", "base_link", np.array([0.1 * k, 0, 0]), np.array([1.0, 0, 0, 0])
            )
        for k in range(10):
            xyz = rng.normal(size=(200, 3)).astype(np.float32)
            w.write_cloud("/velodyne_points", T0 + k * S // 10 + 5_000_000, "velodyne", xyz, np.full(200, 7.0))


def _bag_messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


@pytest.fixture(scope="module")
def ros2_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "drive_mcap"
    _write_ros2_bag(path)
    return path


def _types():
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    return PointCloud2, Odometry, Clock


def _stamp_ns(clock_msg) -> int:
    return clock_msg.clock.sec * S + clock_msg.clock.nanosec


def test_replay_ros2_bag_bytes_order_clock(ros_prefix, ros_client, ros2_bag: Path) -> None:
    PointCloud2, Odometry, Clock = _types()
    clouds = ros_client.collect("/velodyne_points", PointCloud2, raw=True)
    odom = ros_client.collect("/odom", Odometry, raw=True)
    clock = ros_client.collect("/clock", Clock, qos=ros_client.qos(reliable=False, depth=1000))
    proc = Proc(
        [ros_prefix.executable("replay"), ros2_bag, "--clock", "--rate", "2", "--wait-for-subscribers", "20"],
        ros_prefix.env,
    )
    with proc:
        ros_client.spin_until(
            lambda: proc.popen.poll() is not None and len(clouds) == 10 and len(odom) == 50,
            what="the replay to finish and every message to arrive",
        )
        assert proc.wait() == 0, proc.tail()
    want = _bag_messages(ros2_bag)
    assert_same_payloads([m for _t, m in clouds], [raw for _t, raw in want["/velodyne_points"]])  # identical, in order
    assert_same_payloads([m for _t, m in odom], [raw for _t, raw in want["/odom"]])
    # /tf_static's package (tf2_msgs) is not importable in this environment: named, skipped, the rest played
    assert "skipping /tf_static" in proc.output and "'tf2_msgs' is not installed" in proc.output
    # /clock: never backwards within a bag, within the bag's span, and exactly each message's time was published
    ticks = [_stamp_ns(m) for _t, m in clock]
    assert ticks == sorted(ticks)
    times = sorted(t for topic in ("/velodyne_points", "/odom") for t, _raw in want[topic])
    assert ticks[0] >= T0 and ticks[-1] == times[-1]
    assert set(times) <= set(ticks)


def _received_span(ros_prefix, ros_client, bag: Path, rate: float) -> float:
    """Seconds between the first and the last /odom message of ``replay --rate rate`` (0.6 s of the bag)."""
    _PointCloud2, Odometry, _Clock = _types()
    odom = ros_client.collect("/odom", Odometry, raw=True)
    cmd = [ros_prefix.executable("replay"), bag, "--topics", "/odom", "--duration", "0.6", "--rate", str(rate)]
    with Proc([*cmd, "--wait-for-subscribers", "20"], ros_prefix.env) as proc:
        ros_client.spin_until(lambda: proc.popen.poll() is not None and len(odom) == 31, what="31 odometry messages")
        assert proc.wait() == 0, proc.tail()
    return odom[-1][0] - odom[0][0]


def test_replay_rate_scales_the_schedule(ros_prefix, ros_client, ros2_bag: Path) -> None:
    # An invariant, not a timing bound: 8x the rate plays the same 31 messages over a much shorter span (expected
    # 0.6 s against 0.075 s; a factor 2 leaves room for delivery jitter on a loaded machine).
    slow = _received_span(ros_prefix, ros_client, ros2_bag, 1.0)
    fast = _received_span(ros_prefix, ros_client, ros2_bag, 8.0)
    assert slow > 2.0 * fast


def test_replay_ros1_bag_is_reserialised(ros_prefix, ros_client, tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.typesys import Stores, get_typestore

    ts1, ts2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_JAZZY)
    Odometry1 = ts1.types["nav_msgs/msg/Odometry"]
    bag = tmp_path / "drive.bag"
    sent = []
    with Writer1(bag) as w:
        conn = w.add_connection("/ground_truth", "nav_msgs/msg/Odometry", typestore=ts1)
        for k in range(20):
            msg = Odometry1(
                header=ts1.types["std_msgs/msg/Header"](
                    seq=k,
                    stamp=ts1.types["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=k * 25_000_000),
                    frame_id="map",
                ),
                child_frame_id="base_link",
                pose=ts1.types["geometry_msgs/msg/PoseWithCovariance"](
                    pose=ts1.types["geometry_msgs/msg/Pose"](
                        position=ts1.types["geometry_msgs/msg/Point"](x=1.5 * k, y=-2.0, z=0.25),
                        orientation=ts1.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                    covariance=np.arange(36, dtype=np.float64) * k,
                ),
                twist=ts1.types["geometry_msgs/msg/TwistWithCovariance"](
                    twist=ts1.types["geometry_msgs/msg/Twist"](
                        linear=ts1.types["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0),
                        angular=ts1.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.1),
                    ),
                    covariance=np.zeros(36),
                ),
            )
            sent.append(msg)
            w.write(conn, 1_700_000_000 * S + k * 25_000_000, ts1.serialize_ros1(msg, "nav_msgs/msg/Odometry"))
    _PointCloud2, Odometry, _Clock = _types()
    got = ros_client.collect("/ground_truth", Odometry, raw=True)
    proc = Proc([ros_prefix.executable("replay"), bag, "--rate", "4", "--wait-for-subscribers", "20"], ros_prefix.env)
    with proc:
        ros_client.spin_until(lambda: proc.popen.poll() is not None and len(got) == 20, what="20 odometry messages")
        assert proc.wait() == 0, proc.tail()
    for (_t, raw), msg in zip(got, sent, strict=True):
        assert same_payload(raw, bytes(ts2.serialize_cdr(msg, "nav_msgs/msg/Odometry")))  # ROS 2 CDR of the message
        back = ts2.deserialize_cdr(raw, "nav_msgs/msg/Odometry")
        assert back.header.stamp.nanosec == msg.header.stamp.nanosec and back.header.frame_id == "map"
        assert back.pose.pose.position.x == msg.pose.pose.position.x
        np.testing.assert_array_equal(back.pose.covariance, msg.pose.covariance)


def test_replay_topics_remap_window(ros_prefix, ros_client, ros2_bag: Path) -> None:
    PointCloud2, Odometry, _Clock = _types()
    odom2 = ros_client.collect("/odom2", Odometry, raw=True)
    clouds = ros_client.collect("/velodyne_points", PointCloud2, raw=True)
    odom = ros_client.collect("/odom", Odometry, raw=True)
    cmd = [
        ros_prefix.executable("replay"),
        ros2_bag,
        "--topics",
        "/odom",
        "--remap",
        "/odom:=/odom2",
        "--start",
        "0.2",
        "--duration",
        "0.3",
        "--rate",
        "2",
        "--wait-for-subscribers",
        "20",
    ]
    want = [raw for t, raw in _bag_messages(ros2_bag)["/odom"] if T0 + 0.2 * S <= t <= T0 + 0.5 * S]
    assert len(want) == 16  # odometry at 50 Hz over [0.2, 0.5] s, both ends included
    proc = Proc(cmd, ros_prefix.env)
    with proc:
        ros_client.spin_until(lambda: proc.popen.poll() is not None and len(odom2) == len(want), what="/odom2")
        assert proc.wait() == 0, proc.tail()
    assert_same_payloads([m for _t, m in odom2], want)
    ros_client.spin_for_quiet(lambda: len(odom2) + len(clouds) + len(odom), quiet_s=0.3)
    assert len(odom2) == len(want) and clouds == [] and odom == []
    assert "skipping" not in proc.output  # /tf_static was not requested, so not even looked at


def test_replay_loop_starts_over(ros_prefix, ros_client, ros2_bag: Path) -> None:
    _PointCloud2, Odometry, Clock = _types()
    odom = ros_client.collect("/odom", Odometry, raw=True)
    clock = ros_client.collect("/clock", Clock, qos=ros_client.qos(reliable=False, depth=1000))
    cmd = [
        ros_prefix.executable("replay"),
        ros2_bag,
        "--loop",
        "--topics",
        "/odom",
        "--clock",
        "--rate",
        "4",
        "--wait-for-subscribers",
        "20",
    ]
    with Proc(cmd, ros_prefix.env) as proc:
        ros_client.spin_until(lambda: len(odom) >= 100, what="two passes of /odom")
        assert proc.stop(signal.SIGINT) == 0 and proc.signals_sent == [signal.SIGINT], proc.tail()
    first = [m for _t, m in odom[:50]]
    assert [m for _t, m in odom[50:100]] == first  # the second pass repeats the first
    ticks = [_stamp_ns(m) for _t, m in clock]
    jumps = [b - a for a, b in zip(ticks, ticks[1:], strict=False) if b < a]
    assert jumps and all(-j == pytest.approx(0.98 * S, abs=0.03 * S) for j in jumps)  # back to the start: a jump


@pytest.mark.parametrize("run", range(3))
def test_replay_sigterm_mid_playback_exits_0(ros_prefix, ros_client, ros2_bag: Path, run: int) -> None:
    # one SIGTERM while the playback thread is between messages ends it: exit 0, no second signal, no traceback
    _PointCloud2, Odometry, _Clock = _types()
    odom = ros_client.collect("/odom", Odometry, raw=True)
    cmd = [ros_prefix.executable("replay"), ros2_bag, "--loop", "--topics", "/odom", "--wait-for-subscribers", "20"]
    with Proc(cmd, ros_prefix.env) as proc:
        ros_client.spin_until(lambda: len(odom) >= 3 + run, what="the playback to be under way")
        assert proc.stop(signal.SIGTERM) == 0, proc.tail()
    assert proc.signals_sent == [signal.SIGTERM] and "Traceback" not in proc.output


def test_replay_errors_exit_2(ros_prefix, ros2_bag: Path, tmp_path: Path) -> None:
    exe = ros_prefix.executable("replay")
    with Proc([exe, ros2_bag, "--topics", "/odom", "/nope"], ros_prefix.env) as proc:
        assert proc.wait() == 2
    lines = [ln for ln in proc.lines if "error" in ln]
    assert len(lines) == 1 and lines[0].startswith("replay: error: topic(s) /nope not in")
    assert "/odom, /tf_static, /velodyne_points" in lines[0]
    bad = tmp_path / "broken.bag"
    bad.write_bytes(b"#ROSBAG V2.0\nnot a bag")
    with Proc([exe, bad], ros_prefix.env) as proc:
        assert proc.wait() == 2
    assert proc.lines[-1].startswith(f"replay: error: bag {bad}: cannot be read") and "Traceback" not in proc.output
    # only a topic whose message package is missing: named, and nothing left to play
    with Proc([exe, ros2_bag, "--topics", "/tf_static"], ros_prefix.env) as proc:
        assert proc.wait() == 2
    assert "replay: error: nothing to play: skipping /tf_static" in proc.output and "tf2_msgs" in proc.output


def test_qos_from_bag() -> None:
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    from biloc_ros.rawmsg import qos_from_bag

    def rec(rel, dur, depth):
        z = QosTime(0, 0)
        return Qos(QosHistory.KEEP_LAST, depth, rel, dur, z, z, QosLiveliness.AUTOMATIC, z, False)

    default = qos_from_bag([])
    assert (default.reliability, default.durability, default.depth) == (
        ReliabilityPolicy.RELIABLE,
        DurabilityPolicy.VOLATILE,
        10,
    )
    mixed = qos_from_bag(
        [
            rec(QosReliability.RELIABLE, QosDurability.VOLATILE, 5),
            rec(QosReliability.BEST_EFFORT, QosDurability.VOLATILE, 2),
        ]
    )
    assert (mixed.reliability, mixed.durability, mixed.depth) == (
        ReliabilityPolicy.BEST_EFFORT,
        DurabilityPolicy.VOLATILE,
        5,
    )
    latched = qos_from_bag([rec(QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, 1)])
    assert (latched.reliability, latched.durability, latched.depth) == (
        ReliabilityPolicy.RELIABLE,
        DurabilityPolicy.TRANSIENT_LOCAL,
        1,
    )


def test_split_ros_args_keeps_own_remap_flags() -> None:
    from biloc_ros.signals import split_ros_args

    argv = ["replay", "b", "--remap", "/a:=/b", "--ros-args", "-p", "use_sim_time:=true", "--", "--rate", "2"]
    own, ros = split_ros_args(argv)
    assert own == ["replay", "b", "--remap", "/a:=/b", "--rate", "2"]
    assert ros == ["replay", "--ros-args", "-p", "use_sim_time:=true", "--"]
    assert split_ros_args(["x", "--ros-args", "-r", "c:=d"]) == (["x"], ["x", "--ros-args", "-r", "c:=d"])


def test_replay_tf_static_with_the_tf2_msgs_stand_in(ros_prefix, ros_client, tf2_msgs_env, ros2_bag: Path) -> None:
    # With tf2_msgs importable (the stand-in built from TFMessage's definition), /tf_static is played too, latched
    # (a ROS 2 bag without recorded QoS plays it reliable + volatile, so the subscriber is up first)
    from tf2_msgs.msg import TFMessage

    tf = ros_client.collect("/tf_static", TFMessage)
    cmd = [ros_prefix.executable("replay"), ros2_bag, "--topics", "/tf_static", "--wait-for-subscribers", "20"]
    with Proc(cmd, tf2_msgs_env.with_env(ros_prefix.env)) as proc:
        ros_client.spin_until(lambda: proc.popen.poll() is not None and len(tf) == 1, what="/tf_static")
        assert proc.wait() == 0, proc.tail()
    assert "skipping" not in proc.output
    (t,) = tf[0][1].transforms
    assert (t.header.frame_id, t.child_frame_id) == ("base_link", "velodyne")
    assert (t.transform.translation.x, t.transform.translation.z, t.transform.rotation.w) == (
        pytest.approx(0.3),
        pytest.approx(1.8),
        1.0,
    )
    assert t.header.stamp.sec * S + t.header.stamp.nanosec == T0


def test_replay_real_bags_in_order_with_clock_jumps(ros_prefix, ros_client, real_bags: list[Path]) -> None:
    # The real bags of shared/data/real one after another (VLP-32C, then three Ouster bags, their topic remapped):
    # every cloud byte-identical and in the order given; /clock runs within each bag's span and jumps between bags
    # (backwards twice, forwards once: the recordings are years apart), never mixing two bags.
    PointCloud2, _Odometry, Clock = _types()
    clouds = ros_client.collect("/velodyne_points", PointCloud2, raw=True)
    clock = ros_client.collect("/clock", Clock, qos=ros_client.qos(reliable=False, depth=1000))
    cmd = [ros_prefix.executable("replay"), *real_bags, "--remap", "/ouster/points:=/velodyne_points", "--clock"]
    want = [_bag_messages(b) for b in real_bags]
    sent = [(t, raw) for msgs in want for topic in msgs for t, raw in msgs[topic]]
    assert len(sent) == 8
    with Proc([*cmd, "--rate", "4", "--wait-for-subscribers", "20"], ros_prefix.env) as proc:
        ros_client.spin_until(lambda: proc.popen.poll() is not None and len(clouds) == 8, what="8 real clouds")
        assert proc.wait() == 0, proc.tail()
    assert_same_payloads([m for _t, m in clouds], [raw for _t, raw in sent])
    spans = [(min(t for t, _r in m[k]), max(t for t, _r in m[k])) for m in want for k in m]
    ticks = [_stamp_ns(m) for _t, m in clock]
    owner = [next(i for i, (a, b) in enumerate(spans) if a <= v <= b) for v in ticks]  # StopIteration: off-span tick
    assert owner == sorted(owner) and set(owner) == {0, 1, 2, 3}
    for i in range(4):
        mine = [v for v, o in zip(ticks, owner, strict=True) if o == i]
        assert mine == sorted(mine) and mine[0] == spans[i][0] and mine[-1] == spans[i][1]


def test_replay_progress_line_on_a_terminal(ros_prefix, real_bags: list[Path]) -> None:
    import os
    import pty
    import subprocess

    main, sub = pty.openpty()
    cmd = [str(ros_prefix.executable("replay")), str(real_bags[0]), "--rate", "4"]
    with subprocess.Popen(cmd, env=ros_prefix.env, stdout=subprocess.DEVNULL, stderr=sub) as p:
        os.close(sub)
        text = b""
        while True:
            try:
                chunk = os.read(main, 4096)
            except OSError:  # EIO: the child closed the terminal
                break
            if not chunk:
                break
            text += chunk
        assert p.wait(timeout=20) == 0
    os.close(main)
    out = text.decode(errors="replace")
    assert "\r[bag 1/1] vlp32c_garage" in out and "msgs published" in out
    # and never on a pipe (the other tests' output has no carriage return)
    with Proc(cmd, ros_prefix.env) as proc:
        assert proc.wait() == 0
    assert "\r" not in proc.output and "msgs published" not in proc.output


def test_replay_loads_the_shm_profile_unless_one_is_chosen(monkeypatch: pytest.MonkeyPatch) -> None:
    from biloc_ros import rawmsg

    for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION"):
        monkeypatch.delenv(var, raising=False)
    path = rawmsg.use_shm_profile_by_default()
    assert path is not None and path.name == "fastdds_shm.xml" and "<segment_size>33554432<" in path.read_text()
    assert rawmsg.os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(path)
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/elsewhere/mine.xml")  # the user's choice stays
    assert rawmsg.use_shm_profile_by_default() is None
    assert rawmsg.os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/elsewhere/mine.xml"
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE")
    monkeypatch.setenv("RMW_IMPLEMENTATION", "rmw_cyclonedds_cpp")  # another middleware: not Fast DDS's file
    assert rawmsg.use_shm_profile_by_default() is None and "FASTRTPS_DEFAULT_PROFILES_FILE" not in rawmsg.os.environ
