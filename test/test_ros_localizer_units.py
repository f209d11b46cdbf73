"""The localizer node's ROS-free pieces: the shipped params file, the QoS choice, the stamp convention, the cloud
input's defect kinds, the odom history, and the seam's sensor check not used up by empty clouds."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from biloc_core.bags.messages import POINTCLOUD2, make_pointcloud2, typestore
from biloc_core.errors import ConfigError, ModelFileError
from biloc_core.inference import DropReason, Estimate, LocalizerSettings, OnlineLocalizer, setting_specs
from biloc_core.inference.stamps import StampCorrection
from biloc_core.pointcloud import Cloud, encode_xyzirt, sweep_convention
from biloc_ros import params
from biloc_ros.cloud_input import MalformedCloud, decode_points, read_header
from biloc_ros.localizer import choose_reliability, resolve_model

REPO = Path(__file__).resolve().parents[1]


def test_shipped_params_file_lists_every_parameter_with_its_default():
    import yaml

    text = (REPO / "config" / "localizer.yaml").read_text()
    assert text == params.yaml_defaults(), "config/localizer.yaml is written by biloc_ros.params.yaml_defaults()"
    values = yaml.safe_load(text)["/**"]["ros__parameters"]
    names = [s.name for s in setting_specs() if s.kind != "float_list"] + [p.name for p in params.NODE_PARAMS]
    assert sorted(values) == sorted(names)
    assert values["hypotheses"] == LocalizerSettings().hypotheses and values["tf_mode"] == "map_to_base"
    assert "# extrinsic: [x, y, z, qw, qx, qy, qz]" in text  # typed, no value: the model file's


def test_node_options_are_checked():
    base = {p.name: p.default for p in params.NODE_PARAMS}
    assert params.NodeOptions(**base).cloud_reliability == "auto"
    for bad, match in (
        ({"tf_mode": "map_to_sensor"}, "tf_mode"),
        ({"cloud_reliability": "sometimes"}, "cloud_reliability"),
        ({"max_cloud_points": 0}, "max_cloud_points"),
        ({"base_frame": ""}, "base_frame"),
    ):
        with pytest.raises(ConfigError, match=match):
            params.NodeOptions(**{**base, **bad})


def test_reliability_follows_the_publishers():
    assert choose_reliability("auto", [])[0] == "reliable"
    assert choose_reliability("auto", ["RELIABLE", "RELIABLE"])[0] == "reliable"
    assert choose_reliability("auto", ["RELIABLE", "BEST_EFFORT"]) == (
        "best_effort",
        "auto: 1 of 2 publisher(s) best effort",
    )
    assert choose_reliability("reliable", ["BEST_EFFORT"])[0] == "reliable"
    assert choose_reliability("best_effort", ["RELIABLE"])[0] == "best_effort"


def test_empty_model_parameter_is_a_typed_error_or_the_shipped_default():
    try:
        from biloc_core.default_model import default_model_path
    except ImportError:
        with pytest.raises(ModelFileError, match="ships no default model"):
            resolve_model("")
    else:
        try:
            expected = default_model_path()
        except ModelFileError:
            with pytest.raises(ModelFileError):
                resolve_model("")
        else:
            assert resolve_model("") == expected
    assert resolve_model("/some/model.safetensors") == "/some/model.safetensors"


def test_stamp_correction_moves_stamps_to_the_models_convention():
    end_times = np.linspace(-0.1, 0.0, 50)
    assert sweep_convention(end_times) == "end" and sweep_convention(end_times + 0.1) == "start"
    assert sweep_convention(np.array([np.nan])) == "unknown"
    c = StampCorrection("start")
    assert c.offset_ns(end_times) == 0 and not c.observe(None)
    assert c.observe(end_times) and c.measured == "end" and c.mismatch
    assert not c.observe(end_times + 0.1), "decided once"
    assert c.offset_ns(end_times) == -100_000_000  # the first point's time: the sweep start
    c2 = StampCorrection("end")
    assert c2.observe(end_times + 0.1) and c2.offset_ns(end_times + 0.1) == 100_000_000
    same = StampCorrection("start")
    assert same.observe(end_times + 0.1) and not same.mismatch and same.offset_ns(end_times + 0.1) == 0
    with pytest.raises(ConfigError):
        StampCorrection("middle")


def _cdr(msg) -> bytes:
    return bytes(typestore().serialize_cdr(msg, POINTCLOUD2))


def test_cloud_input_names_each_defect():
    xyz = np.random.default_rng(0).normal(size=(40, 3)).astype(np.float32)
    fields, step, data = encode_xyzirt(xyz, np.ones(40), np.arange(40) % 32, np.zeros(40))
    good = make_pointcloud2(123 * 10**9 + 5, "velodyne", fields, step, data)
    h = read_header(_cdr(good))
    assert (h.stamp_ns, h.frame_id) == (123 * 10**9 + 5, "velodyne")
    np.testing.assert_array_equal(decode_points(h, 40).xyz, xyz)
    with pytest.raises(MalformedCloud) as err:
        decode_points(h, 39)
    assert err.value.kind == "huge" and err.value.stamp_ns == h.stamp_ns
    with pytest.raises(MalformedCloud) as err:
        read_header(_cdr(good)[:50])
    assert err.value.kind == "cdr"
    short = dataclasses.replace(good, data=data[: step * 10])
    with pytest.raises(MalformedCloud, match="data has") as err:
        decode_points(read_header(_cdr(short)), 100)
    assert err.value.kind == "layout"


def test_odom_history_interpolates_and_restarts_after_a_jump_back():
    from geometry_msgs.msg import TransformStamped

    from biloc_ros.transforms import OdomHistory, map_to_odom

    def msg(stamp_s: float, x: float, parent: str = "odom"):
        tr = TransformStamped()
        tr.header.frame_id, tr.child_frame_id = parent, "base_link"
        tr.header.stamp.sec, tr.header.stamp.nanosec = int(stamp_s), int(round((stamp_s % 1) * 1e9))
        tr.transform.translation.x, tr.transform.rotation.w = x, 1.0
        return type("TF", (), {"transforms": [tr]})()

    h = OdomHistory("odom", "base_link")
    h.add(msg(100.0, 1.0))
    h.add(msg(100.2, 2.0))
    h.add(msg(100.1, 9.0, parent="map"))  # another pair: ignored
    t, q = h.at(100_100_000_000)
    np.testing.assert_allclose(t, [1.5, 0.0, 0.0])
    np.testing.assert_allclose(q, [1, 0, 0, 0])
    assert h.at(100_300_000_000) is None  # beyond the history: no extrapolation
    h.add(msg(50.0, 7.0))  # the clock jumped back (a bag loop)
    assert h.at(100_100_000_000) is None
    tm, _ = map_to_odom(
        np.array([5.0, 0, 0]), np.array([1.0, 0, 0, 0]), np.array([1.5, 0, 0]), np.array([1.0, 0, 0, 0])
    )
    np.testing.assert_allclose(tm, [3.5, 0, 0])


def test_empty_clouds_do_not_use_up_the_sensor_check(one_thread):
    """Three empty (or all-NaN) clouds first, then a cloud without rings: still a sensor mismatch."""
    loc = OnlineLocalizer.from_file(REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors")
    empty = Cloud(
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.float32),
        np.zeros(0, np.int32),
        None,
        np.zeros(0, np.int32),
        0,
        1,
        0,
        ("x", "y", "z", "intensity", "ring"),
    )
    for k in range(4):
        assert loc.push(empty, k * 400_000_000).reason is DropReason.TOO_FEW_POINTS
    rng = np.random.default_rng(1)
    no_ring = Cloud(
        rng.normal(size=(5000, 3)).astype(np.float32),
        np.ones(5000, np.float32),
        None,
        None,
        np.zeros(5000, np.int32),
        0,
        1,
        5000,
        ("x", "y", "z", "intensity"),
    )
    out = loc.push(no_ring, 4 * 400_000_000)
    assert not isinstance(out, Estimate) and out.reason is DropReason.SENSOR_MISMATCH and "ring" in out.detail


def test_help_exits_0_without_starting(capsys):
    from biloc_ros.localizer import main

    with pytest.raises(SystemExit) as err:
        main(["localizer", "--help"])
    assert err.value.code == 0 and "cloud_reliability" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        main(["localizer", "--bogus", "--ros-args", "-p", "hypotheses:=2"])
    assert err.value.code == 2


def test_parameters_are_declared_with_ranges_and_read_into_settings():
    import rclpy
    from rclpy.parameter import Parameter

    from biloc_ros.localizer import LocalizerNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        ext = [0.1, 0.2, 1.5, 1.0, 0.0, 0.0, 0.0]
        node = LocalizerNode(
            context=ctx,
            parameter_overrides=[Parameter("extrinsic", value=ext), Parameter("hypotheses", value=3)],
        )
        try:
            s = params.read_settings(node)
            assert s.extrinsic == tuple(ext) and s.hypotheses == 3 and s.image_dtype == "float16"
            d = node.describe_parameter("hypotheses")
            assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (1, 256)
            assert "K diffusion samples" in d.description
            assert node.describe_parameter("tf_mode").additional_constraints == "one of: map_to_base, map_to_odom"
            assert node.describe_parameter("max_gap_s").floating_point_range[0].to_value == 86400.0
            ok = node.set_parameters([Parameter("hypotheses", value=0)])[0]
            assert not ok.successful, "out of its declared range"
            assert params.read_node_options(node).tf_mode == "map_to_base"
            assert node.status().level == 1 and "unconfigured" in node.status().message
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
