"""biloc_core decodes rclpy's own message objects (the node's input) exactly like rosbags' dataclasses."""

from __future__ import annotations

import numpy as np

from biloc_core.pointcloud import decode_message, encode_xyzirt


def test_rclpy_pointcloud2_decodes() -> None:
    from sensor_msgs.msg import PointCloud2, PointField

    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(64, 3)).astype(np.float32)
    xyz[5] = np.nan
    fields, step, data = encode_xyzirt(xyz, np.arange(64.0), np.arange(64) % 32, np.linspace(-0.1, 0.0, 64))
    msg = PointCloud2()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 500
    msg.header.frame_id = "velodyne"
    msg.height, msg.width, msg.point_step, msg.row_step = 1, 64, step, step * 64
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in fields]
    msg.data = data.tobytes()
    cloud = decode_message(msg)
    keep = np.arange(64) != 5
    assert cloud.n_nonfinite == 1
    np.testing.assert_array_equal(cloud.xyz, xyz[keep])
    np.testing.assert_array_equal(cloud.ring, (np.arange(64) % 32)[keep])
    np.testing.assert_allclose(cloud.time, np.linspace(-0.1, 0.0, 64).astype(np.float32)[keep])
