from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from biloc_core.bags.writer import BagWriter
from biloc_core.cli import main
from biloc_core.geometry import quat_from_euler

from conftest import OUSTER, VLP32C


def info_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert main(["info", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.real_bags
def test_info_on_the_real_velodyne_bag(capsys: pytest.CaptureFixture[str]) -> None:
    r = info_json(capsys, str(VLP32C))
    assert r["topics"] == [{"name": "/velodyne_points", "type": "sensor_msgs/msg/PointCloud2", "count": 5}]
    c = r["clouds"]["/velodyne_points"]
    assert c["points_per_scan"] == {"min": 25960, "median": 26330.0, "max": 26367}
    assert c["rings"] == 32 and c["nonfinite_points"] == 0
    assert [f["name"] for f in c["fields"]] == ["x", "y", "z", "intensity", "ring", "time"]
    assert c["ring_elevations_deg"]["0"] == pytest.approx(-25.0, abs=1e-3)
    assert c["ring_elevations_deg"]["31"] == pytest.approx(15.0, abs=1e-3)
    assert 0.0 <= c["point_time_s"]["min"] and c["point_time_s"]["max"] == pytest.approx(0.1001, abs=2e-4)
    # only the front half of the sweep is recorded (FOV filter): about half the pixels can be valid
    assert 0.3 < c["valid_pixel_fraction"]["median"] < 0.5
    assert r["duration_s"] == pytest.approx(0.376987098)


@pytest.mark.real_bags
@pytest.mark.parametrize(
    "name,valid,nonfinite", [("os1_32_g", 27310, 5458), ("os2_32_u0", 28541, 4227), ("os0_32_u1", 21631, 11137)]
)
def test_info_on_the_real_ouster_bags(
    capsys: pytest.CaptureFixture[str], name: str, valid: int, nonfinite: int
) -> None:
    r = info_json(capsys, str(OUSTER[name]), "--sensor", name)
    c = r["clouds"]["/ouster/points"]
    assert c["points_per_scan"] == {"min": valid, "median": float(valid), "max": valid}
    assert c["nonfinite_points"] == nonfinite and c["rings"] == 32
    assert c["projection"]["row_mode"] == "ring" and c["projection"]["sensor"] == name
    assert c["valid_pixel_fraction"]["median"] > 0.6


def test_info_text_and_pose_topics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "drive"
    with BagWriter(bag) as w:
        w.write_tf_static(0, [("base_link", "velodyne", np.zeros(3), quat_from_euler(0, 0, 0))])
        for k in range(101):
            w.write_odometry(
                "/ground_truth", 10**9 + k * 10**7, "map", "base_link", np.array([k, 0, 0.0]), quat_from_euler(0, 0, 0)
            )
        w.write_cloud("/velodyne_points", 10**9, "velodyne", np.array([[1.0, 2, 3]], np.float32))
    r = info_json(capsys, str(bag))
    gt = r["poses"]["/ground_truth"]
    assert gt["rate_hz"] == pytest.approx(100.0) and gt["coverage_s"] == pytest.approx(1.0) and gt["poses"] == 101
    assert r["poses"]["/tf_static"]["transforms"] == {"base_link -> velodyne": 1}
    # a cloud without a ring field projects with the FOV formula
    assert r["clouds"]["/velodyne_points"]["projection"]["row_mode"] == "fov"
    assert r["clouds"]["/velodyne_points"]["rings"] == 0
    assert main(["info", str(bag)]) == 0
    text = capsys.readouterr().out
    assert "poses /ground_truth (map -> base_link): 101 at 100.00 Hz" in text
    assert main(["info", str(tmp_path / "missing")]) == 2
    assert "bag not found" in capsys.readouterr().err
