"""SIGINT and SIGTERM end the installed ``localizer`` with exit code 0 and no traceback, every time (the usual
``rclpy.spin`` pattern loses a SIGTERM about 1 run in 6): 12 runs per signal, several nodes at once in their own
namespaces, each signalled after it answered a cloud (its worker is running). The same runs check the cloud QoS
choice (``auto`` follows a best-effort publisher) and /diagnostics under ``use_sim_time`` with no /clock at all
(the steady-clock timer)."""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import time
from typing import Any

import pytest
from localizer_harness import DEPLOY, Diagnostics, make_drive, restamp, start_localizer

RUNS_PER_SIGNAL = 12
AT_ONCE = 12  # nodes started together (their start is mostly importing torch: CPU-bound)


@dataclasses.dataclass
class _Run:
    sig: int
    index: int
    best_effort: bool
    pub: Any
    poses: list
    diag: Diagnostics | None
    proc: Any


@pytest.fixture(scope="module")
def cloud(tmp_path_factory) -> bytes:
    return make_drive(tmp_path_factory.mktemp("signals_drive"), n=1).clouds[0]


def test_sigint_and_sigterm_exit_0_every_time(ros_prefix, ros_client, cloud):
    plan = [(signal.SIGINT if i % 2 == 0 else signal.SIGTERM, i) for i in range(2 * RUNS_PER_SIGNAL)]
    codes: dict[str, list[int]] = {"SIGINT": [], "SIGTERM": []}
    with contextlib.ExitStack() as stack:  # a failed run must not leave nodes behind
        _run_batches(ros_prefix, ros_client, cloud, plan, codes, stack)
    assert codes == {"SIGINT": [0] * RUNS_PER_SIGNAL, "SIGTERM": [0] * RUNS_PER_SIGNAL}


def _run_batches(ros_prefix, ros_client, cloud, plan, codes, stack) -> None:
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2

    for start in range(0, len(plan), AT_ONCE):
        batch = plan[start : start + AT_ONCE]
        runs = []
        for sig, i in batch:
            ns = f"/sig{i}"
            best_effort = i % 4 in (2, 3)  # every other pair: a best-effort publisher (auto must follow it)
            sim_time = i % 3 == 0
            pub = ros_client.publisher(f"{ns}/velodyne_points", PointCloud2, ros_client.qos(reliable=not best_effort))
            poses = ros_client.collect(f"{ns}/pose", PoseWithCovarianceStamped)
            diag = Diagnostics(ros_client, f"{ns}/biloc_localizer") if sim_time else None
            args = ["-p", f"model:={DEPLOY}", "-p", "max_scan_age_s:=0.0", "-p", "hypotheses:=2", "-r", f"__ns:={ns}"]
            if sim_time:
                args += ["-p", "use_sim_time:=true"]
            proc = stack.enter_context(start_localizer(ros_prefix, *args))
            runs.append(_Run(sig, i, best_effort, pub, poses, diag, proc))
        for r in runs:
            r.proc.wait_for("active: localizing", timeout=120)
            if r.best_effort:
                r.proc.wait_for(r"best effort \(auto: 1 of 1 publisher\(s\) best effort\)", timeout=30)
            ros_client.wait_for_subscribers(r.pub)
        for r in runs:
            r.pub.publish(restamp(cloud, time.time_ns()))
            try:
                ros_client.spin_until(lambda r=r: r.poses, timeout=60, what=f"the pose of run {r.index}")
                if r.diag is not None:  # sim time without /clock: the diagnostics timer still fires
                    _, _, values = r.diag.wait(lambda lv, m, v: v.get("scans localized") == "1")
                    assert values["lifecycle state"] == "active"
            except AssertionError as err:
                raise AssertionError(f"{err}\n{r.proc.tail()}") from None
        for r in runs:
            r.proc.popen.send_signal(r.sig)
        for r in runs:
            code = r.proc.wait(timeout=30)
            assert not r.proc.killed
            assert "Traceback" not in r.proc.output, r.proc.tail()
            codes[signal.Signals(r.sig).name].append(code)
            ros_client.node.destroy_publisher(r.pub)
