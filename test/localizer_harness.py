"""Helpers of the localizer node's process tests, on top of ros_harness: the tiny drive's clouds as CDR restamped at
will, bad clouds, starting the installed ``localizer``, and clients for /diagnostics, lifecycle and parameters."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from ros_harness import Proc

from biloc_core.bags.messages import POINTCLOUD2, make_pointcloud2, make_time, typestore
from biloc_core.pointcloud import Field, encode_xyzirt

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
S = 1_000_000_000
PERIOD_NS = 400_000_000  # the committed model's scan period (0.4 s)


@dataclasses.dataclass(frozen=True)
class Drive:
    """The tiny drive: ``clouds`` raw CDR (sensor_msgs/PointCloud2) in stamp order, ``stamps_ns`` as recorded."""

    bag: Path
    clouds: list[bytes]
    stamps_ns: list[int]


def make_drive(root: Path, n: int = 10) -> Drive:
    """sim-town tiny's test drive at the model's scan period (0.4 s), ``n`` scans, as the bag's CDR bytes."""
    from rosbags.highlevel import AnyReader

    from biloc_core.sim.generate import generate
    from biloc_core.sim.presets import get_sim_preset

    preset = dataclasses.replace(get_sim_preset("tiny"), sweep_stride=4)
    generate(preset, root / "sim", drives=["test_00"], max_scans=n)
    bag = root / "sim" / "test_00"
    clouds, stamps = [], []
    with AnyReader([bag], default_typestore=typestore()) as r:
        conns = [c for c in r.connections if c.topic == "/velodyne_points"]
        for _, _, raw in r.messages(connections=conns):
            msg = typestore().deserialize_cdr(bytes(raw), POINTCLOUD2)
            clouds.append(bytes(raw))
            stamps.append(msg.header.stamp.sec * S + msg.header.stamp.nanosec)
    return Drive(bag, clouds, stamps)


def restamp(raw: bytes, stamp_ns: int, frame_id: str | None = None) -> bytes:
    """The same cloud with another header stamp (and frame_id)."""
    ts = typestore()
    msg = ts.deserialize_cdr(raw, POINTCLOUD2)
    header = dataclasses.replace(msg.header, stamp=make_time(stamp_ns), frame_id=frame_id or msg.header.frame_id)
    return bytes(ts.serialize_cdr(dataclasses.replace(msg, header=header), POINTCLOUD2))


def cloud_cdr(
    stamp_ns: int,
    xyz: np.ndarray,
    fields: Any = None,
    point_step: int | None = None,
    data: np.ndarray | None = None,
    height: int = 1,
    width: int | None = None,
    row_step: int | None = None,
    frame_id: str = "velodyne",
) -> bytes:
    """A PointCloud2 as CDR, with any field list / steps / data (for bad clouds); defaults: XYZIRT of ``xyz``."""
    n = len(xyz)
    if fields is None:
        fields, point_step, data = encode_xyzirt(xyz, np.ones(n), np.arange(n) % 32, np.zeros(n))
    msg = make_pointcloud2(stamp_ns, frame_id, fields, int(point_step), np.asarray(data, np.uint8), height, width)
    if row_step is not None:
        msg = dataclasses.replace(msg, row_step=int(row_step))
    return bytes(typestore().serialize_cdr(msg, POINTCLOUD2))


def bad_clouds(good: bytes, stamp_ns: int) -> dict[str, bytes]:
    """Malformed variants (key = expected drop cause) built from a good cloud's points, stamped ``stamp_ns``."""
    ts = typestore()
    msg = ts.deserialize_cdr(good, POINTCLOUD2)
    fields = [Field(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    step, data, w = int(msg.point_step), np.asarray(msg.data, np.uint8), int(msg.width)
    no_x = [f for f in fields if f.name != "x"]
    bad_type = [dataclasses.replace(f, datatype=13) if f.name == "y" else f for f in fields]
    xyz_nan = np.full((500, 3), np.nan, np.float32)
    return {
        "malformed/layout/missing_x": cloud_cdr(stamp_ns, xyz_nan, no_x, step, data, width=w),
        "malformed/layout/datatype": cloud_cdr(stamp_ns, xyz_nan, bad_type, step, data, width=w),
        "malformed/layout/truncated": cloud_cdr(stamp_ns, xyz_nan, fields, step, data[: len(data) // 2], width=w),
        "malformed/layout/point_step": cloud_cdr(stamp_ns, xyz_nan, fields, 8, data, width=w, row_step=8 * w),
        "malformed/layout/row_step": cloud_cdr(stamp_ns, xyz_nan, fields, step, data, width=w, row_step=step * w // 2),
        "malformed/huge": cloud_cdr(stamp_ns, xyz_nan, fields, step, data[:step], width=10_000_000, height=1),
        "malformed/cdr": good[: len(good) // 3],
        "too_few_points/empty": cloud_cdr(stamp_ns, np.zeros((0, 3), np.float32)),
        "too_few_points/nan": cloud_cdr(stamp_ns, xyz_nan),
        "wrong_frame": restamp(good, stamp_ns, frame_id="os_sensor"),
    }


def start_localizer(ros_prefix: Any, *ros_args: str, env: dict[str, str] | None = None) -> Proc:
    """``ros2 run biloc_ros localizer --ros-args ...`` from the colcon prefix."""
    cmd = [str(ros_prefix.executable("localizer")), "--ros-args", *ros_args]
    return Proc(cmd, env or ros_prefix.env)


def params_file(path: Path, values: dict[str, Any], node: str = "/**") -> Path:
    """A ROS params YAML setting ``values`` for ``node`` (default: any node, whatever its namespace)."""
    import yaml

    path.write_text(yaml.safe_dump({node: {"ros__parameters": values}}))
    return path


class Diagnostics:
    """The /diagnostics statuses of one node (by status name) as they arrive."""

    def __init__(self, client: Any, node_fqn: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self.name = f"{node_fqn}: localization"
        self.client = client
        self._all = client.collect("/diagnostics", DiagnosticArray)

    def mark(self) -> int:
        """A position in the stream of reports: ``wait(..., since=mark)`` looks only at later ones."""
        return len(self._all)

    def reports(self, since: int = 0) -> list[tuple[int, str, dict[str, str]]]:
        """(level, message, values) of every report of this node so far (after position ``since``)."""
        out = []
        for _, arr in self._all[since:]:
            for st in arr.status:
                if st.name == self.name:
                    out.append(
                        (
                            st.level[0] if isinstance(st.level, bytes) else int(st.level),
                            st.message,
                            {kv.key: kv.value for kv in st.values},
                        )
                    )
        return out

    def wait(
        self, predicate: Any, timeout: float = 30.0, what: str = "", since: int = 0
    ) -> tuple[int, str, dict[str, str]]:
        """Spin until a report (after position ``since``) satisfies ``predicate(level, message, values)``."""

        def found() -> Any:
            for rep in reversed(self.reports(since)):
                if predicate(*rep):
                    return rep
            return None

        return self.client.spin_until(found, timeout, what or f"a diagnostics report of {self.name}")


def call(client: Any, srv_type: Any, name: str, request: Any, timeout: float = 30.0) -> Any:
    """Call a service and spin until its response arrives."""
    cli = client.node.create_client(srv_type, name)
    client.wait_for_service(cli, timeout)
    fut = cli.call_async(request)
    client.spin_until(fut.done, timeout, f"the response of {name}")
    client.node.destroy_client(cli)
    return fut.result()


def change_state(client: Any, node_fqn: str, transition: str) -> bool:
    """Trigger a lifecycle transition by label (configure, activate, deactivate, cleanup); its success."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    ids = {
        "configure": Transition.TRANSITION_CONFIGURE,
        "activate": Transition.TRANSITION_ACTIVATE,
        "deactivate": Transition.TRANSITION_DEACTIVATE,
        "cleanup": Transition.TRANSITION_CLEANUP,
    }
    req = ChangeState.Request()
    req.transition.id = ids[transition]
    return bool(call(client, ChangeState, f"{node_fqn}/change_state", req).success)


def get_state(client: Any, node_fqn: str) -> str:
    from lifecycle_msgs.srv import GetState

    return str(call(client, GetState, f"{node_fqn}/get_state", GetState.Request()).current_state.label)


def set_parameters(client: Any, node_fqn: str, values: dict[str, Any]) -> list[bool]:
    """Set parameters over the node's set_parameters service; per-parameter success."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    req = SetParameters.Request()
    req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
    return [bool(r.successful) for r in call(client, SetParameters, f"{node_fqn}/set_parameters", req).results]


def pose_stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * S + msg.header.stamp.nanosec


def end_stamped(raw: bytes, stamp_ns: int) -> tuple[bytes, int]:
    """The cloud re-stamped at its sweep's END, as the ROS velodyne driver stamps: per-point ``time`` shifted to run
    up to 0, the header stamp moved by the last point's time. ``stamp_ns`` is the sweep start; returns (CDR, the new
    header stamp)."""
    from biloc_core.pointcloud import Field, structured_dtype

    ts = typestore()
    msg = ts.deserialize_cdr(raw, POINTCLOUD2)
    fields = [Field(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    pts = np.array(msg.data, np.uint8).view(structured_dtype(fields, int(msg.point_step), bool(msg.is_bigendian)))
    t_max = float(pts["time"].max())
    pts["time"] = pts["time"] - np.float32(t_max)
    end_ns = stamp_ns + int(round(t_max * 1e9))
    header = dataclasses.replace(msg.header, stamp=make_time(end_ns))
    out = dataclasses.replace(msg, header=header, data=pts.view(np.uint8).reshape(-1))
    return bytes(ts.serialize_cdr(out, POINTCLOUD2)), end_ns
