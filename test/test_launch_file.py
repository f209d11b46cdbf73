"""launch/localizer.launch.xml (installed to share/biloc_ros/launch): every parameter it sets, from its own
arguments and from the params file it loads, is one the node declares, with a value of the declared type; its
remapping renames the node's cloud topic; its node is the package's executable under the node's name."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch" / "localizer.launch.xml"
VAR = re.compile(r"^\$\(var (\w+)\)$")


@pytest.fixture(scope="module")
def declared():
    """{name: value} of every parameter a constructed (not configured) localizer node declares."""
    import rclpy
    from rclpy.context import Context

    from biloc_ros.localizer import LocalizerNode

    ctx = Context()
    rclpy.init(context=ctx, domain_id=36)
    try:
        node = LocalizerNode(None, context=ctx)
        try:
            values = {name: p.value for name, p in node.get_parameters_by_prefix("").items()}
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    return values


def _launch() -> tuple[dict[str, str], ET.Element]:
    root = ET.parse(LAUNCH).getroot()
    assert root.tag == "launch"
    args = {a.get("name"): a.get("default") for a in root.findall("arg")}
    (node,) = root.findall("node")
    return args, node


def test_launch_node_is_the_packages_localizer():
    from biloc_ros.localizer import NODE_NAME

    _, node = _launch()
    assert node.get("pkg") == "biloc_ros" and node.get("exec") == "localizer" and node.get("name") == NODE_NAME
    assert '"localizer = biloc_ros.localizer:main"' in (REPO / "setup.py").read_text()
    assert 'glob("launch/*.launch.xml")' in (REPO / "setup.py").read_text()  # installed to share/biloc_ros/launch


def test_every_parameter_set_is_declared_with_its_type(declared):
    args, node = _launch()
    assert "model" in declared and "hypotheses" in declared and "use_sim_time" in declared
    named = [p for p in node.findall("param") if p.get("name")]
    assert named, "the launch file sets no parameter by name"
    for p in named:
        name, value = p.get("name"), p.get("value")
        assert name in declared, f"launch sets {name!r}, which the node does not declare"
        m = VAR.match(value)
        assert m and m.group(1) in args, f"{name}: value {value!r} is not one of the launch arguments"
        default = args[m.group(1)]
        parsed = yaml.safe_load(default) if default != "" else ""
        want = type(declared[name])
        assert isinstance(parsed, want) or (want is float and isinstance(parsed, int)), (name, default, want)
        assert parsed == declared[name], f"{name}: the argument's default {default!r} differs from the node's"


def test_the_params_file_it_loads_holds_only_declared_parameters(declared):
    from biloc_ros.localizer import NODE_NAME

    args, node = _launch()
    (from_file,) = [p.get("from") for p in node.findall("param") if p.get("from")]
    assert VAR.match(from_file).group(1) == "params_file"
    assert args["params_file"] == "$(find-pkg-share biloc_ros)/config/localizer.yaml"
    doc = yaml.safe_load((REPO / "config" / "localizer.yaml").read_text())
    (key,) = doc  # one entry, and it applies to the node: its name or every node ('/**')
    assert key in ("/**", NODE_NAME, f"/{NODE_NAME}"), key
    params = doc[key]["ros__parameters"]
    assert params and set(params) <= set(declared), set(params) - set(declared)
    for name, value in params.items():
        assert value == declared[name], name


def test_remap_renames_the_nodes_cloud_topic():
    from biloc_ros.localizer import CLOUD_TOPIC

    args, node = _launch()
    (remap,) = node.findall("remap")
    assert remap.get("from") == CLOUD_TOPIC
    assert VAR.match(remap.get("to")).group(1) == "cloud_topic" and args["cloud_topic"] == CLOUD_TOPIC
