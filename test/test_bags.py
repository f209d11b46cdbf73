from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from biloc_core.bags.messages import typestore
from biloc_core.bags.poses import lookup_transform, read_pose_track, read_static_transforms
from biloc_core.bags.reader import iter_clouds, open_bag, topics
from biloc_core.bags.writer import BagWriter
from biloc_core.errors import BagError, PoseError, TopicError
from biloc_core.geometry import quat_from_euler, rotation_error_deg

S = 1_000_000_000
T0 = 1_600_000_000 * S


def write_drive(path: Path, storage: str = "sqlite3") -> None:
    """Two clouds, odometry at 10 Hz, PoseStamped, TF and tf_static."""
    rng = np.random.default_rng(0)
    with BagWriter(path, storage=storage) as w:
        w.write_tf_static(
            T0,
            [
                ("base_link", "mount", np.array([0.5, 0, 1.5]), quat_from_euler(0, 0, 0)),
                ("mount", "velodyne", np.array([0, 0.1, 0.2]), quat_from_euler(0, 0, np.pi / 2)),
            ],
        )
        for k in range(11):
            stamp = T0 + k * S // 10
            t = np.array([5_735_480.25 + k, 620_014.5, -110.0])  # UTM-sized: float64 end to end
            q = quat_from_euler(0.0, 0.0, 0.1 * k)
            w.write_odometry("/ground_truth", stamp, "map", "base_link", t, q)
            w.write_pose_stamped("/pose", stamp, "map", t, q)
            w.write_tf(stamp, [("map", "base_link", t, q)])
        for k in (2, 7):
            xyz = rng.normal(size=(50, 3)).astype(np.float32)
            w.write_cloud(
                "/velodyne_points",
                T0 + k * S // 10 + S // 20,
                "velodyne",
                xyz,
                np.arange(50.0),
                np.arange(50) % 32,
                np.linspace(0, 0.1, 50),
            )


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_write_read_roundtrip(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "drive"
    write_drive(bag, storage)
    with open_bag(bag) as r:
        tops = {t.name: (t.msgtype, t.count) for t in topics(r)}
        assert tops == {
            "/ground_truth": ("nav_msgs/msg/Odometry", 11),
            "/pose": ("geometry_msgs/msg/PoseStamped", 11),
            "/tf": ("tf2_msgs/msg/TFMessage", 11),
            "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
            "/velodyne_points": ("sensor_msgs/msg/PointCloud2", 2),
        }
        clouds = list(iter_clouds(r, "/velodyne_points"))
        assert [s for s, _, _ in clouds] == [T0 + 250_000_000, T0 + 750_000_000]
        assert clouds[0][2].ring.tolist() == (np.arange(50) % 32).tolist()
        for topic, kw in (("/ground_truth", {}), ("/pose", {}), ("/tf", {"parent": "map", "child": "base_link"})):
            track = read_pose_track(r, topic, **kw)
            assert len(track) == 11 and track.frame_id == "map" and track.child_frame_id == "base_link"
            assert track.t.dtype == np.float64 and track.t[3, 0] == 5_735_483.25  # no float32 rounding
            assert track.rate_hz == pytest.approx(10.0)


def test_interpolation_linear_and_slerp_with_gaps(tmp_path: Path) -> None:
    bag = tmp_path / "drive"
    write_drive(bag)
    with open_bag(bag) as r:
        track = read_pose_track(r, "/ground_truth")
    stamps = np.array([T0 + 250_000_000, T0 - 1, T0 + 10 * S // 10 + 1, T0 + 300_000_000])
    t, q, valid = track.interpolate(stamps)
    assert valid.tolist() == [True, False, False, True]
    np.testing.assert_allclose(t[0], [5_735_482.75, 620_014.5, -110.0], rtol=0, atol=1e-6)
    assert rotation_error_deg(q[0], quat_from_euler(0, 0, 0.25)) < 1e-6
    np.testing.assert_array_equal(t[3], track.t[3])
    assert np.isnan(t[1]).all()
    # a gap wider than max_gap_s invalidates the stamps inside it
    _, _, valid = track.interpolate(stamps, max_gap_s=0.05)
    assert valid.tolist() == [False, False, False, True]


def test_static_transform_chain(tmp_path: Path) -> None:
    bag = tmp_path / "drive"
    write_drive(bag)
    with open_bag(bag) as r:
        static = read_static_transforms(r)
    t, q = lookup_transform(static, "base_link", "velodyne")
    np.testing.assert_allclose(t, [0.5, 0.1, 1.7])
    assert rotation_error_deg(q, quat_from_euler(0, 0, np.pi / 2)) < 1e-6
    t_inv, _ = lookup_transform(static, "velodyne", "base_link")
    np.testing.assert_allclose(t_inv, [-0.1, 0.5, -1.7], atol=1e-12)
    with pytest.raises(PoseError, match=r"no static transform base_link -> os_sensor"):
        lookup_transform(static, "base_link", "os_sensor")


def test_missing_or_wrong_topic_lists_what_the_bag_has(tmp_path: Path) -> None:
    bag = tmp_path / "drive"
    write_drive(bag)
    with open_bag(bag) as r:
        with pytest.raises(
            TopicError, match=r"'/points' not in bag; the bag has: /ground_truth \[nav_msgs/msg/Odometry\] x11"
        ):
            list(iter_clouds(r, "/points"))
        with pytest.raises(TopicError, match=r"'/ground_truth' has type nav_msgs/msg/Odometry; expected one of"):
            list(iter_clouds(r, "/ground_truth"))
        with pytest.raises(PoseError, match=r"found frame pairs \[\('map', 'base_link'\)\]"):
            read_pose_track(r, "/tf", parent="map", child="velodyne")
    with pytest.raises(BagError, match="bag not found"):
        with open_bag(tmp_path / "nope"):
            pass
    with pytest.raises(BagError, match="already exists"):
        BagWriter(bag)


def test_reads_ros1_bags(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts1 = get_typestore(Stores.ROS1_NOETIC)
    ros2 = typestore()
    path = tmp_path / "drive.bag"
    pf = ts1.types["sensor_msgs/msg/PointField"]
    hdr = ts1.types["std_msgs/msg/Header"]
    tm = ts1.types["builtin_interfaces/msg/Time"]
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    with Writer(path) as w:
        conn = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts1)
        # NCLT converters' community layout: x y z i l
        data = np.zeros(
            4,
            np.dtype(
                {
                    "names": ["x", "y", "z", "i", "l"],
                    "formats": ["<f4"] * 4 + ["u1"],
                    "offsets": [0, 4, 8, 12, 16],
                    "itemsize": 17,
                }
            ),
        )
        data["x"], data["y"], data["z"], data["i"], data["l"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], 7.0, 3
        msg = ts1.types["sensor_msgs/msg/PointCloud2"](
            header=hdr(seq=0, stamp=tm(sec=5, nanosec=0), frame_id="velodyne"),
            height=1,
            width=4,
            fields=[
                pf(name=n, offset=o, datatype=d, count=1)
                for n, o, d in [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("i", 12, 7), ("l", 16, 2)]
            ],
            is_bigendian=False,
            point_step=17,
            row_step=68,
            data=data.view(np.uint8),
            is_dense=True,
        )
        w.write(conn, 5 * S, ts1.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    assert ros2 is not ts1
    with open_bag(path) as r:
        ((stamp, frame, cloud),) = list(iter_clouds(r, "/velodyne_points"))
    assert stamp == 5 * S and frame == "velodyne"
    np.testing.assert_array_equal(cloud.xyz, xyz)
    assert cloud.intensity.tolist() == [7.0] * 4 and cloud.ring is None
