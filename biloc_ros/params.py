"""The localizer node's ROS parameters: every field of :class:`~biloc_core.inference.LocalizerSettings` under its
own name (description and range from :func:`~biloc_core.inference.setting_specs`), plus the node's own
(:data:`NODE_PARAMS`).

All are declared with a ``ParameterDescriptor`` (description, integer / floating-point range, the accepted choices in
``additional_constraints``) and read at ``configure``: a change takes effect at the next configure. The values are
checked where they are used: the settings by ``LocalizerSettings`` itself, the node's choices here
(:func:`read_node_options`); both raise ``ConfigError``. ``config/localizer.yaml`` lists every parameter with its
default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from biloc_core.errors import ConfigError
from biloc_core.inference import LocalizerSettings, SettingSpec, setting_specs

TF_MODES = ("map_to_base", "map_to_odom")
RELIABILITIES = ("auto", "reliable", "best_effort")


@dataclass(frozen=True)
class NodeParam:
    """One node-only parameter (not part of the pipeline's settings)."""

    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] = ()


NODE_PARAMS: tuple[NodeParam, ...] = (
    NodeParam(
        "model",
        "",
        "model file: a deploy file, model file, training checkpoint or run folder (empty = the package's default "
        "model, where one ships)",
    ),
    NodeParam("global_frame", "map", "frame of the published pose (the model's map frame)"),
    NodeParam("base_frame", "base_link", "frame whose pose is published (REP 105 base_link)"),
    NodeParam("odom_frame", "odom", "odometry frame; tf_mode map_to_odom publishes global_frame -> odom_frame"),
    NodeParam("sensor_frame_id", "", "only clouds with this header.frame_id are used (empty = accept any)"),
    NodeParam("publish_tf", False, "publish the estimate on /tf (needs tf2_msgs)"),
    NodeParam(
        "tf_mode",
        "map_to_base",
        "map_to_base: global_frame -> base_frame; map_to_odom: global_frame -> odom_frame, composed with "
        "odom_frame -> base_frame from /tf at the cloud's stamp, so that an odometry source keeps owning odom -> base",
        choices=TF_MODES,
    ),
    NodeParam("publish_odom", False, "also publish the estimate as nav_msgs/Odometry on 'odom' (zero twist, unknown)"),
    NodeParam(
        "cloud_reliability",
        "auto",
        "QoS reliability of the cloud subscription: auto = reliable while every matched publisher is reliable, best "
        "effort otherwise (a reliable subscription never matches a best-effort publisher)",
        choices=RELIABILITIES,
    ),
    NodeParam("autostart", True, "configure and activate at start (false: wait for lifecycle transitions)"),
    NodeParam(
        "max_cloud_points",
        4_000_000,
        "clouds with more points (height x width) are dropped as malformed (huge) before they are decoded",
        1,
        1_000_000_000,
    ),
    NodeParam("diagnostics_period_s", 1.0, "period of /diagnostics on the steady clock (s)", 0.05, 3600.0),
)


@dataclass(frozen=True)
class NodeOptions:
    """The node's own parameters, checked (see :data:`NODE_PARAMS` for their meaning)."""

    model: str
    global_frame: str
    base_frame: str
    odom_frame: str
    sensor_frame_id: str
    publish_tf: bool
    tf_mode: str
    publish_odom: bool
    cloud_reliability: str
    autostart: bool
    max_cloud_points: int
    diagnostics_period_s: float

    def __post_init__(self) -> None:
        for p in NODE_PARAMS:
            v = getattr(self, p.name)
            if p.choices and v not in p.choices:
                raise ConfigError(f"parameter {p.name} must be one of {list(p.choices)}; found {v!r}")
            if p.min is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and p.min <= v <= p.max):
                raise ConfigError(f"parameter {p.name} must be in [{p.min}, {p.max}]; found {v!r}")
        for name in ("global_frame", "base_frame", "odom_frame"):
            if not getattr(self, name):
                raise ConfigError(f"parameter {name} must name a frame; found an empty string")


def _descriptor(description: str, lo: float | None, hi: float | None, choices: tuple[str, ...], kind: str) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    d = ParameterDescriptor(description=description)
    if choices:
        d.additional_constraints = "one of: " + ", ".join(choices)
    if lo is not None and hi is not None:
        if kind == "int":
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif kind == "float":
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


def _kind_of(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    return "int" if isinstance(value, int) else "float" if isinstance(value, float) else "str"


def declare_parameters(node: Any) -> None:
    """Declare every settings field and node parameter on ``node`` (an rclpy Node) with its descriptor."""
    from rclpy.parameter import Parameter

    for s in setting_specs():
        desc = _descriptor(s.description, s.min, s.max, s.choices, s.kind)
        if s.kind == "float_list":  # an empty default has no type of its own: declare the type
            node.declare_parameter(s.name, Parameter.Type.DOUBLE_ARRAY, desc)
        else:
            node.declare_parameter(s.name, s.default, desc)
    for p in NODE_PARAMS:
        node.declare_parameter(
            p.name, p.default, _descriptor(p.description, p.min, p.max, p.choices, _kind_of(p.default))
        )


def _value(node: Any, spec: SettingSpec) -> Any:
    from rclpy.exceptions import ParameterUninitializedException

    try:
        v = node.get_parameter(spec.name).value
    except ParameterUninitializedException:  # a typed parameter declared without a value (extrinsic)
        v = None
    if spec.kind == "float_list":
        return tuple(float(x) for x in (v or ()))
    return v


def read_settings(node: Any) -> LocalizerSettings:
    """The pipeline's settings from the node's parameters (``ConfigError`` for values out of their range)."""
    return LocalizerSettings.from_mapping({s.name: _value(node, s) for s in setting_specs()})


def read_node_options(node: Any) -> NodeOptions:
    """The node's own parameters (``ConfigError`` for a value outside its choices or range)."""
    return NodeOptions(**{p.name: node.get_parameter(p.name).value for p in NODE_PARAMS})


def yaml_defaults(node_name: str = "/**") -> str:
    """The text of ``config/localizer.yaml``: every parameter with its default and its description as a comment."""
    lines = [
        "# Parameters of the biloc_localizer node (ros2 run biloc_ros localizer --ros-args --params-file THIS).",
        "# Written by biloc_ros.params.yaml_defaults(); every value here is the default. '/**' applies it to the",
        "# node whatever its name or namespace (-r __node:=... / -r __ns:=...).",
        f'"{node_name}":' if node_name.startswith("/") else f"{node_name}:",
        "  ros__parameters:",
    ]

    def emit(name: str, value: Any, description: str, choices: tuple[str, ...], lo: Any, hi: Any) -> None:
        note = description + (f" [{', '.join(choices)}]" if choices else "")
        if lo is not None and hi is not None:
            note += f" [{lo} .. {hi}]"
        lines.append(f"    # {note}")
        if isinstance(value, (tuple, list)):
            if not value:
                lines.append(f"    # {name}: [x, y, z, qw, qx, qy, qz]")
                return
            text = "[" + ", ".join(repr(float(v)) for v in value) + "]"
        elif isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, str):
            text = f'"{value}"'
        else:
            text = repr(value)
        lines.append(f"    {name}: {text}")

    for s in setting_specs():
        emit(s.name, s.default, s.description, s.choices, s.min, s.max)
    for p in NODE_PARAMS:
        emit(p.name, p.default, p.description, p.choices, p.min, p.max)
    return "\n".join(lines) + "\n"
