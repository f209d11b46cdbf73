"""Community bags: a ROS 1 bag in nclt2ros's layout (fields x y z i l, all FLOAT32), converted with rosbags-convert
and with ``biloc convert bag``, read back through the foundation's reader."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from biloc_core.bags.poses import read_pose_track
from biloc_core.bags.reader import iter_clouds, open_bag, topics
from biloc_core.cli import main
from biloc_core.errors import DatasetError

STAMP = 1326031000_123456000


def write_nclt2ros_bag(path: Path, xyz: np.ndarray, inten: np.ndarray, laser: np.ndarray) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    sec, nsec = divmod(STAMP, 1_000_000_000)
    header = T["std_msgs/msg/Header"](
        seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="velodyne"
    )
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate("xyzil")]
    data = np.c_[xyz, inten, laser].astype("<f4").reshape(-1).view(np.uint8)
    cloud = T["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=1,
        width=len(xyz),
        fields=fields,
        is_bigendian=False,
        point_step=20,
        row_step=20 * len(xyz),
        data=data,
        is_dense=True,
    )
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    cov = np.zeros(36)
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](
            linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        ),
        covariance=cov,
    )
    odom = T["nav_msgs/msg/Odometry"](
        header=T["std_msgs/msg/Header"](seq=0, stamp=header.stamp, frame_id="world"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=twist,
    )
    with Writer(path) as w:
        c1 = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        c2 = w.add_connection("/ground_truth", "nav_msgs/msg/Odometry", typestore=ts)
        w.write(c1, STAMP, ts.serialize_ros1(cloud, "sensor_msgs/msg/PointCloud2"))
        w.write(c2, STAMP, ts.serialize_ros1(odom, "nav_msgs/msg/Odometry"))


@pytest.fixture()
def ros1_bag(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray, np.ndarray]:
    xyz = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, -1.0], [10.0, -3.0, 0.5]], np.float32)
    inten = np.array([5.0, 100.0, 255.0], np.float32)
    laser = np.array([0.0, 1.0, 31.0], np.float32)
    bag = tmp_path / "nclt2ros.bag"
    write_nclt2ros_bag(bag, xyz, inten, laser)
    return bag, xyz, inten, laser


def test_rosbags_convert_then_reader_keeps_i_and_ignores_l(ros1_bag: tuple, tmp_path: Path) -> None:
    bag, xyz, inten, _ = ros1_bag
    dst = tmp_path / "ros2"
    exe = Path(sys.executable).with_name("rosbags-convert")
    subprocess.run([str(exe), "--src", str(bag), "--dst", str(dst)], check=True, capture_output=True)
    with open_bag(dst) as reader:
        ((stamp, frame, cloud),) = list(iter_clouds(reader, "/velodyne_points"))
        track = read_pose_track(reader, "/ground_truth")
    assert stamp == STAMP and frame == "velodyne"
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.intensity, inten)  # 'i' is read as intensity
    assert cloud.ring is None  # 'l' is a laser id, never taken for a ring
    np.testing.assert_allclose(track.t[0], [1.0, 2.0, 3.0])


@pytest.mark.parametrize("through_ros2", [False, True])
def test_convert_bag_maps_laser_ids_to_rings(ros1_bag: tuple, tmp_path: Path, through_ros2: bool) -> None:
    bag, xyz, inten, _ = ros1_bag
    src = bag
    if through_ros2:
        src = tmp_path / "ros2"
        exe = Path(sys.executable).with_name("rosbags-convert")
        subprocess.run([str(exe), "--src", str(bag), "--dst", str(src)], check=True, capture_output=True)
    out = tmp_path / "norm"
    assert main(["convert", "bag", "--src", str(src), "--out", str(out)]) == 0
    with open_bag(out) as reader:
        ((stamp, frame, cloud),) = list(iter_clouds(reader, "/velodyne_points"))
        track = read_pose_track(reader, "/ground_truth")
        names = {t.name: t.msgtype for t in topics(reader)}
    assert names == {"/velodyne_points": "sensor_msgs/msg/PointCloud2", "/ground_truth": "nav_msgs/msg/Odometry"}
    assert stamp == STAMP and frame == "velodyne"
    assert cloud.field_names == ("x", "y", "z", "intensity", "ring")
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.intensity, inten)
    # laser 0 (-30.67 deg) -> ring 0, laser 1 (-9.33 deg) -> ring 16, laser 31 (+10.67 deg) -> ring 31
    assert cloud.ring.tolist() == [0, 16, 31]
    np.testing.assert_allclose(track.t[0], [1.0, 2.0, 3.0])
    assert track.frame_id == "world"
    with pytest.raises(DatasetError, match="exists"):
        from biloc_core.datasets.community import normalise_bag

        normalise_bag(src, out)
