"""TF of the installed ``localizer`` with the tf2_msgs stand-in: the base -> sensor extrinsic from /tf_static (the
pose then equals the pipeline's with that extrinsic), ``tf_mode: map_to_base`` (the pose itself on /tf) and
``map_to_odom`` (map -> odom composed with odom -> base from /tf at the cloud's stamp gives the pose)."""

from __future__ import annotations

import signal
import time

import numpy as np
from localizer_harness import (
    DEPLOY,
    PERIOD_NS,
    S,
    change_state,
    make_drive,
    pose_stamp_ns,
    restamp,
    set_parameters,
    start_localizer,
)

from biloc_core.geometry import compose, quat_from_euler
from biloc_core.inference import Estimate, LocalizerSettings, OnlineLocalizer
from biloc_ros.cloud_input import decode_points, read_header
from biloc_ros.transforms import transform_stamped

EXT_T = np.array([0.5, -0.2, 1.6])
EXT_Q = quat_from_euler(np.array(0.0), np.array(0.02), np.array(0.1))


def _stamp(ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=ns // S, nanosec=ns % S)


def _tf_pose(tr) -> tuple[np.ndarray, np.ndarray]:
    t, r = tr.transform.translation, tr.transform.rotation
    return np.array([t.x, t.y, t.z]), np.array([r.w, r.x, r.y, r.z])


def _pose(msg) -> tuple[np.ndarray, np.ndarray]:
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([o.w, o.x, o.y, o.z])


def test_tf_static_extrinsic_and_both_tf_modes(ros_prefix, ros_client, tf2_msgs_env, tmp_path):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2
    from tf2_msgs.msg import TFMessage

    drive = make_drive(tmp_path, n=3)
    node = "/biloc_localizer"
    poses = ros_client.collect("/pose", PoseWithCovarianceStamped)
    tf = ros_client.collect("/tf", TFMessage, qos=ros_client.qos(depth=1000))
    static = ros_client.publisher("/tf_static", TFMessage, ros_client.qos(depth=1, transient_local=True))
    odom_pub = ros_client.publisher("/tf", TFMessage, ros_client.qos(depth=100))
    clouds = ros_client.publisher("/velodyne_points", PointCloud2)
    static.publish(TFMessage(transforms=[transform_stamped(_stamp(0), "base_link", "velodyne", EXT_T, EXT_Q)]))
    args = ["-p", f"model:={DEPLOY}", "-p", "max_scan_age_s:=0.0", "-p", "hypotheses:=2", "-p", "publish_tf:=true"]
    proc = start_localizer(ros_prefix, *args, env=tf2_msgs_env.with_env(ros_prefix.env))
    t0 = time.time_ns()
    sent: list[bytes] = []
    with proc:
        proc.wait_for("active: localizing")
        ros_client.wait_for_subscribers(clouds)
        ros_client.wait_for_subscribers(static)
        # map_to_base: two scans
        for k in range(2):
            sent.append(restamp(drive.clouds[k], t0 + k * PERIOD_NS))
            clouds.publish(sent[-1])
            ros_client.spin_until(lambda k=k: len(poses) > k, what=f"pose {k}")
        proc.wait_for(r"sensor extrinsic base_link -> sensor from /tf_static base_link -> velodyne")
        ros_client.spin_until(
            lambda: len([m for _, m in tf if m.transforms[0].child_frame_id == "base_link"]) >= 2, what="2 TFs"
        )
        map_base = [m.transforms[0] for _, m in tf if m.transforms[0].child_frame_id == "base_link"]

        # map_to_odom: reconfigure, feed odom -> base_link around the next scan's stamp
        tf_subscribers = odom_pub.get_subscription_count()
        assert change_state(ros_client, node, "deactivate") and change_state(ros_client, node, "cleanup")
        assert all(set_parameters(ros_client, node, {"tf_mode": "map_to_odom"}))
        assert change_state(ros_client, node, "configure") and change_state(ros_client, node, "activate")
        ros_client.wait_for_subscribers(odom_pub, tf_subscribers + 1)  # the node now listens to /tf
        stamp2 = t0 + 2 * PERIOD_NS
        odom_t = [np.array([10.0, 2.0, 0.0]), np.array([10.4, 2.2, 0.0])]
        odom_q = [quat_from_euler(np.array(0.0), np.array(0.0), np.array(y)) for y in (0.30, 0.34)]
        odom_stamps = [stamp2 - 100_000_000, stamp2 + 100_000_000]
        odom_pub.publish(
            TFMessage(
                transforms=[
                    transform_stamped(_stamp(s), "odom", "base_link", t, q)
                    for s, t, q in zip(odom_stamps, odom_t, odom_q, strict=True)
                ]
            )
        )
        ros_client.spin_until(lambda: len([m for _, m in tf if m.transforms[0].child_frame_id == "base_link"]) >= 3)
        time.sleep(0.5)  # delivery to the node's own /tf subscription (matched above; the node shows no event)
        sent.append(restamp(drive.clouds[2], stamp2))
        clouds.publish(sent[-1])
        ros_client.spin_until(lambda: len(poses) > 2, what="pose 2")
        ros_client.spin_until(lambda: any(m.transforms[0].child_frame_id == "odom" for _, m in tf), what="map->odom")
        map_odom = next(m.transforms[0] for _, m in tf if m.transforms[0].child_frame_id == "odom")
        assert proc.stop(signal.SIGINT) == 0, proc.tail()

    # the pipeline with the /tf_static extrinsic gives the node's poses
    ref = OnlineLocalizer.from_file(DEPLOY, LocalizerSettings(hypotheses=2))
    ref.set_extrinsic(EXT_T, EXT_Q, "test")
    ests = []
    for raw in sent[:2]:
        h = read_header(raw)
        est = ref.push(decode_points(h, 10**7), h.stamp_ns)
        assert isinstance(est, Estimate)
        ests.append(est)
    for (_, msg), est, tr in zip(poses[:2], ests, map_base, strict=True):
        np.testing.assert_allclose(_pose(msg)[0], est.t, atol=1e-9)
        assert tr.header.frame_id == "map" and pose_stamp_ns(tr) == est.stamp_ns
        np.testing.assert_allclose(_tf_pose(tr)[0], est.t, atol=1e-9)
        np.testing.assert_allclose(_tf_pose(tr)[1], est.q, atol=1e-12)
    # map -> odom o odom -> base(stamp) == map -> base (odom interpolated halfway: the mean of the two samples)
    assert map_odom.header.frame_id == "map" and pose_stamp_ns(map_odom) == stamp2
    odom_mid_t = (odom_t[0] + odom_t[1]) / 2
    odom_mid_q = quat_from_euler(np.array(0.0), np.array(0.0), np.array(0.32))
    t, q = compose(*_tf_pose(map_odom), odom_mid_t, odom_mid_q)
    pt, pq = _pose(poses[2][1])
    np.testing.assert_allclose(t, pt, atol=1e-6)
    assert abs(abs(float(np.dot(q, pq))) - 1.0) < 1e-9
