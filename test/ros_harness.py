"""Test harness for the ROS executables: build the package with colcon once per run, resolve executables as
``ros2 run`` does, run them as processes, and talk to them over DDS from pytest.

Fixtures built on it live in conftest.py (``ros_prefix``, ``ros_client``, ``tf2_msgs_env``). Pieces:

- :func:`colcon_build` / :class:`RosPrefix`: ``python -m colcon build`` of the repository into a temporary prefix
  (nothing written to the repository), the environment children need (``RosPrefix.env``), and
  :meth:`RosPrefix.executable` (``ros2 run`` resolution: ``ament_index get_package_prefix(pkg)/lib/pkg/exe``).
- :func:`configure_dds_env` + :func:`loopback_shm_profile`: ROS_DOMAIN_ID unique per run (BILOC_TEST_DOMAIN_ID
  overrides), localhost-only discovery and the shipped large-SHM Fast DDS profile limited to loopback, in
  ``os.environ`` before any ``rclpy.init``.
- :class:`Proc`: a started executable whose output is collected line by line; ``wait_for(regex)``, ``wait()``,
  ``stop(sig)`` (then SIGTERM, then SIGKILL + ``fastdds shm clean``; ``signals_sent`` shows an escalation), ``tail()``.
- :class:`RosClient`: a per-test rclpy Context, node and executor; ``spin_until(predicate)``, ``collect`` (messages
  or raw bytes with their receive times), ``publisher`` / ``publish_when_matched``, ``call`` (services), and waits on
  matches (never fixed sleeps). :func:`cloud_cdr` builds PointCloud2 CDR bytes; :func:`same_payload` /
  :func:`assert_same_payloads` compare what arrived with what was sent.
- :func:`build_tf2_msgs`: the tf2_msgs stand-in interface package (TFMessage only) built from the pip build wheels;
  :meth:`Tf2Msgs.activate` (this process) and :meth:`Tf2Msgs.with_env` (children) make it importable.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from biloc_ros.rawmsg import cloud_cdr  # noqa: F401  (re-exported: the tests' cloud builder)

REPO = Path(__file__).resolve().parents[1]
PKG = "biloc_ros"
MATCH_TIMEOUT_S = 20.0  # discovery takes 0.3-3.6 s here; the bound only ends a broken test


def site_packages(prefix: Path) -> Path:
    """``<prefix>/lib/python3.X/site-packages`` for this interpreter."""
    return prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"


def _prepend(value: str, old: str | None) -> str:
    return value if not old else value + os.pathsep + old


@dataclass
class RosPrefix:
    """A colcon install of the package. ``env``: os.environ plus what ``source install/setup.bash`` would add (the
    package prefix on AMENT_PREFIX_PATH, its site-packages on PYTHONPATH); pass it to child processes."""

    install_base: Path
    prefix: Path
    env: dict[str, str] = field(default_factory=dict)

    def executable(self, exe: str, pkg: str = PKG) -> Path:
        """Resolve ``ros2 run PKG EXE``: the prefix from the ament index on the env's AMENT_PREFIX_PATH, then
        ``<prefix>/lib/<pkg>/<exe>`` (which must be an executable file)."""
        from ament_index_python.packages import get_package_prefix

        old = os.environ.get("AMENT_PREFIX_PATH")
        os.environ["AMENT_PREFIX_PATH"] = self.env["AMENT_PREFIX_PATH"]
        try:
            path = Path(get_package_prefix(pkg)) / "lib" / pkg / exe
        finally:
            if old is None:
                os.environ.pop("AMENT_PREFIX_PATH", None)
            else:
                os.environ["AMENT_PREFIX_PATH"] = old
        if not (path.is_file() and os.access(path, os.X_OK)):
            raise FileNotFoundError(f"ros2 run {pkg} {exe}: no executable {path}")
        return path

    def share(self, pkg: str = PKG) -> Path:
        return self.prefix / "share" / pkg


def colcon_build(
    work: Path,
    base_paths: Sequence[Path] = (REPO,),
    packages: Sequence[str] = (PKG,),
    env: dict[str, str] | None = None,
    cmake_args: Sequence[str] = (),
) -> Path:
    """``python -m colcon build`` of ``packages`` found under ``base_paths`` into ``work/install`` (build, log under
    ``work`` too; cwd = work, so nothing is written beside the sources). Returns the install base; raises
    RuntimeError with colcon's output tail when the build fails."""
    work.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "colcon",
        "--log-base",
        str(work / "log"),
        "build",
        "--base-paths",
        *map(str, base_paths),
        "--build-base",
        str(work / "build"),
        "--install-base",
        str(work / "install"),
        "--packages-select",
        *packages,
        "--event-handlers",
        "console_direct-",
    ]
    if cmake_args:
        cmd += ["--cmake-args", *cmake_args]
    out = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=900)
    if out.returncode != 0:
        raise RuntimeError(f"colcon build of {', '.join(packages)} failed:\n{out.stdout[-4000:]}\n{out.stderr[-4000:]}")
    return work / "install"


def build_package(work: Path) -> RosPrefix:
    """Build biloc_ros into ``work/install`` and return it with the child environment."""
    install = colcon_build(work)
    prefix = install / PKG
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = _prepend(str(prefix), env.get("AMENT_PREFIX_PATH") or sys.prefix)
    env["PYTHONPATH"] = _prepend(str(site_packages(prefix)), env.get("PYTHONPATH"))
    env["PYTHONUNBUFFERED"] = "1"
    return RosPrefix(install, prefix, env)


SHIPPED_SHM_PROFILE = REPO / "config" / "fastdds_shm.xml"
_LOOPBACK_ONLY = "<interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>"
# Reliable writers announce their state every 50 ms instead of Fast DDS's 3 s, so that Publisher.wait_for_all_acked
# returns as soon as the readers have the data (measured: 3.0 s per call with the default, 0.05 s with this)
_FAST_HEARTBEAT = (
    '  <data_writer profile_name="biloc_test_writer" is_default_profile="true"><times><heartbeatPeriod>'
    "<sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod></times></data_writer>\n"
)


def loopback_shm_profile(work: Path, shipped: Path = SHIPPED_SHM_PROFILE) -> Path:
    """The tests' Fast DDS profile, written to ``work/fastdds_shm_loopback.xml``: the shipped large-SHM profile (same
    segment size) with its UDPv4 transport limited to 127.0.0.1, so the tests' processes never send a packet beyond
    the loopback interface (the shipped profile keeps UDP on every interface for multi-machine use), and a 50 ms
    heartbeat for reliable writers (``wait_for_all_acked`` then waits for delivery, not for the next 3 s beat)."""
    text = shipped.read_text()
    marker, end = "<type>UDPv4</type>", "</profiles>"
    if text.count(marker) != 1 or text.count(end) != 1:
        raise RuntimeError(f"{shipped}: expected exactly one UDPv4 transport descriptor and one </profiles>")
    work.mkdir(parents=True, exist_ok=True)
    out = work / "fastdds_shm_loopback.xml"
    out.write_text(text.replace(marker, marker + _LOOPBACK_ONLY).replace(end, _FAST_HEARTBEAT + end))
    return out


def configure_dds_env(shm_profile: Path | None = SHIPPED_SHM_PROFILE) -> dict[str, str]:
    """Set, in os.environ (call before any rclpy.init): ROS_DOMAIN_ID unique per run (BILOC_TEST_DOMAIN_ID
    overrides: parallel runs on one machine must each get their own), ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST,
    FASTRTPS_DEFAULT_PROFILES_FILE=shm_profile (None: unset), and AMENT_PREFIX_PATH defaulting to the venv (an ament
    prefix; ament_index needs the variable). Returns the values set."""
    values = {
        "ROS_DOMAIN_ID": os.environ.get("BILOC_TEST_DOMAIN_ID") or str(1 + os.getpid() % 101),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "AMENT_PREFIX_PATH": os.environ.get("AMENT_PREFIX_PATH") or sys.prefix,
    }
    os.environ.update(values)
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    if shm_profile is None:
        os.environ.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    else:
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = values["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(shm_profile)
    return values


def fastdds_shm_clean() -> None:
    """Remove shared-memory segments left by killed Fast DDS processes (``fastdds shm clean``, in the venv)."""
    tool = Path(sys.executable).with_name("fastdds")
    cmd = [str(tool)] if tool.exists() else ([shutil.which("fastdds")] if shutil.which("fastdds") else None)
    if cmd:
        subprocess.run([*cmd, "shm", "clean"], capture_output=True, timeout=60)


class Proc:
    """A child process whose stdout and stderr (merged) are read line by line in a thread.

    ``Proc([exe, *args], env)``; ``wait_for(regex, timeout)`` returns the first match in a line seen so far or
    later; ``stop(sig)`` ends it and returns the exit code; ``lines`` / ``tail(n)`` give the output.
    """

    def __init__(
        self, cmd: Sequence[str | os.PathLike[str]], env: dict[str, str] | None = None, cwd: Path | None = None
    ) -> None:
        self.cmd = [str(c) for c in cmd]
        self.popen = subprocess.Popen(
            self.cmd,
            env=env,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
        )
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._eof = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.killed = False
        self.signals_sent: list[int] = []  # by stop(): more than one entry = the first signal did not end it

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._eof = True
            self._cv.notify_all()

    def wait_for(self, pattern: str, timeout: float = MATCH_TIMEOUT_S) -> re.Match[str]:
        """The first ``re.search(pattern, line)`` match over the output; raises AssertionError with the output tail
        when the process ends or ``timeout`` seconds pass first."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cv:
            while True:
                for line in self.lines[seen:]:
                    m = rx.search(line)
                    if m:
                        return m
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    why = "exited" if self._eof else f"no match in {timeout:g} s"
                    raise AssertionError(f"{pattern!r}: {why} ({self.cmd[0]})\n{self.tail()}")
                self._cv.wait(min(left, 0.5))

    def tail(self, n: int = 40) -> str:
        with self._cv:
            return "\n".join(self.lines[-n:])

    @property
    def output(self) -> str:
        with self._cv:
            return "\n".join(self.lines)

    def wait(self, timeout: float = MATCH_TIMEOUT_S) -> int:
        """Wait for the process to exit on its own; returns its code (raises subprocess.TimeoutExpired)."""
        code = self.popen.wait(timeout=timeout)
        self._reader.join(timeout=5)
        return code

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Send ``sig`` and wait ``timeout`` s; escalate to SIGTERM, then SIGKILL (followed by ``fastdds shm clean``).
        Returns the exit code (negative = killed by a signal). ``signals_sent`` lists what was sent: a test of clean
        shutdown asserts ``proc.signals_sent == [sig]`` as well as the code, since an escalation can still exit 0;
        ``killed`` tells whether SIGKILL was needed."""
        for s in (sig, signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            if s == signal.SIGKILL:
                self.killed = True
            self.signals_sent.append(int(s))
            self.popen.send_signal(s)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                continue
        code = self.popen.wait()
        self._reader.join(timeout=5)
        if self.killed:
            fastdds_shm_clean()
        return code

    def __enter__(self) -> Proc:
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.popen.poll() is None:
            self.stop()


def same_payload(received: bytes, sent: bytes) -> bool:
    """Whether raw bytes received are the CDR payload that was published, byte for byte. Fast DDS may pad a payload
    with up to 3 zero bytes to a multiple of 4 (measured: a 3345-byte message sent whole arrives as 3348 bytes, its
    first 3345 unchanged; a fragmented ~840 KB cloud arrives unpadded); nothing else may differ."""
    pad = len(received) - len(sent)
    return 0 <= pad < 4 and received[: len(sent)] == sent and not any(received[len(sent) :])


def assert_same_payloads(received: Sequence[bytes], sent: Sequence[bytes]) -> None:
    """Every payload received equals the one sent at the same position (:func:`same_payload`), none missing or extra:
    byte-identical and in order."""
    assert len(received) == len(sent), f"{len(received)} payloads received, {len(sent)} sent"
    for i, (got, want) in enumerate(zip(received, sent, strict=True)):
        assert same_payload(got, want), f"payload {i}: {len(got)} bytes received differ from the {len(want)} sent"


class RosClient:
    """pytest's side of the graph: its own rclpy Context, node and SingleThreadedExecutor (``ros_client`` fixture).

    Nothing spins in the background: ``spin_until`` spins the executor until a predicate holds, so every wait is on a
    condition with a bound. ``collect`` subscriptions append ``(receive_monotonic_s, message_or_bytes)`` to a list.
    """

    def __init__(self, name: str = "biloc_test_client") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate: Callable[[], Any], timeout: float = MATCH_TIMEOUT_S, what: str = "") -> Any:
        """Spin until ``predicate()`` is truthy and return its value; AssertionError after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() >= deadline:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what or predicate}")
            self.executor.spin_once(timeout_sec=0.05)

    def spin_for_quiet(self, count: Callable[[], int], quiet_s: float = 1.0, timeout: float = MATCH_TIMEOUT_S) -> int:
        """Spin until ``count()`` has not changed for ``quiet_s`` seconds (for 'and nothing more arrives' checks
        after a process exited); returns the count."""
        deadline = time.monotonic() + timeout
        last, since = count(), time.monotonic()
        while time.monotonic() - since < quiet_s and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
            if count() != last:
                last, since = count(), time.monotonic()
        return last

    # -- endpoints --------------------------------------------------------------------------------------------------
    @staticmethod
    def qos(reliable: bool = True, depth: int = 10, transient_local: bool = False) -> Any:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE,
        )

    def collect(self, topic: str, msg_type: Any, qos: Any = None, raw: bool = False) -> list[tuple[float, Any]]:
        """Subscribe and return the list that received ``(time.monotonic(), message)`` pairs are appended to
        (``raw=True``: the CDR ``bytes``). Default QoS: reliable, volatile, depth 1000 (nothing dropped in tests)."""
        got: list[tuple[float, Any]] = []
        self.node.create_subscription(
            msg_type,
            topic,
            lambda m: got.append((time.monotonic(), m)),
            qos if qos is not None else self.qos(depth=1000),
            raw=raw,
        )
        return got

    def publisher(self, topic: str, msg_type: Any, qos: Any = None) -> Any:
        """A publisher (default reliable depth 10); ``publish(bytes)`` sends raw CDR."""
        return self.node.create_publisher(msg_type, topic, qos if qos is not None else self.qos())

    def wait_for_subscribers(self, publisher: Any, n: int = 1, timeout: float = MATCH_TIMEOUT_S) -> None:
        self.spin_until(
            lambda: publisher.get_subscription_count() >= n, timeout, f"{n} subscriber(s) on {publisher.topic_name}"
        )

    def wait_for_publishers(self, topic: str, n: int = 1, timeout: float = MATCH_TIMEOUT_S) -> None:
        self.spin_until(lambda: self.node.count_publishers(topic) >= n, timeout, f"{n} publisher(s) on {topic}")

    def wait_for_matched_publishers(self, subscription: Any, n: int = 1, timeout: float = MATCH_TIMEOUT_S) -> None:
        self.spin_until(
            lambda: subscription.get_publisher_count() >= n,
            timeout,
            f"{n} matched publisher(s) on {subscription.topic_name}",
        )

    def wait_for_service(self, client: Any, timeout: float = MATCH_TIMEOUT_S) -> None:
        self.spin_until(lambda: client.service_is_ready(), timeout, f"service {client.srv_name}")

    def call(self, client: Any, request: Any, timeout: float = MATCH_TIMEOUT_S) -> Any:
        """Call a service (waiting for it first) and spin until the response; returns it."""
        self.wait_for_service(client, timeout)
        future = client.call_async(request)
        self.spin_until(future.done, timeout, f"the response of {client.srv_name}")
        return future.result()

    def publish_when_matched(self, publisher: Any, payloads: Sequence[Any], n_subscribers: int = 1) -> None:
        """Wait until ``publisher`` has ``n_subscribers`` and publish each payload (messages or raw CDR ``bytes``)."""
        self.wait_for_subscribers(publisher, n_subscribers)
        for payload in payloads:
            publisher.publish(payload)

    def wait_for_node(self, name: str, timeout: float = MATCH_TIMEOUT_S) -> None:
        self.spin_until(lambda: name in self.node.get_node_names(), timeout, f"node {name}")

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


# -- the tf2_msgs stand-in ------------------------------------------------------------------------------------------
TF2_MSGS_PACKAGE_XML = """<?xml version="1.0"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>Test stand-in for tf2_msgs: only TFMessage (wire-identical to the real package's)</description>
  <maintainer email="biloc-ros@example.org">BiLoc-ROS tests</maintainer>
  <license>BSD</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export><build_type>ament_cmake</build_type></export>
</package>
"""

TF2_MSGS_CMAKE = """cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME} "msg/TFMessage.msg" DEPENDENCIES geometry_msgs)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
"""

TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"


@dataclass
class Tf2Msgs:
    """Where tf2_msgs comes from. ``prefix`` None: the real package imports already (a ROS install);
    ``with_env(env)`` returns a copy of ``env`` in which a child process imports it (set before Python starts)."""

    prefix: Path | None

    def activate(self) -> None:
        """Make tf2_msgs importable in THIS process (pytest's), where the variables ``with_env`` sets come too late:
        its site-packages on sys.path; its lib on LD_LIBRARY_PATH in os.environ (rosidl_typesupport_c looks the
        typesupport library up through that variable when a message is first used); and its shared libraries
        preloaded, because the dynamic loader read LD_LIBRARY_PATH at process start and would not find the
        extension modules' dependencies otherwise."""
        import ctypes

        if self.prefix is None:
            return
        site = str(site_packages(self.prefix))
        if site not in sys.path:
            sys.path.insert(0, site)
        lib = self.prefix / "lib"
        if str(lib) not in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep):
            os.environ["LD_LIBRARY_PATH"] = _prepend(str(lib), os.environ.get("LD_LIBRARY_PATH"))
        pending = sorted(lib.glob("lib*.so"))
        while pending:  # load in dependency order: retry what failed until nothing more loads
            failed = []
            for path in pending:
                try:
                    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
                except OSError:
                    failed.append(path)
            if len(failed) == len(pending):
                raise RuntimeError(f"cannot load {failed[0]} (tf2_msgs stand-in)")
            pending = failed

    def with_env(self, env: dict[str, str]) -> dict[str, str]:
        out = dict(env)
        if self.prefix is not None:
            out["AMENT_PREFIX_PATH"] = _prepend(str(self.prefix), out.get("AMENT_PREFIX_PATH") or sys.prefix)
            out["PYTHONPATH"] = _prepend(str(site_packages(self.prefix)), out.get("PYTHONPATH"))
            out["LD_LIBRARY_PATH"] = _prepend(str(self.prefix / "lib"), out.get("LD_LIBRARY_PATH"))
        return out


def tf2_msgs_importable() -> bool:
    """Whether this interpreter imports a tf2_msgs TFMessage already (a real ROS install)."""
    probe = subprocess.run(
        [sys.executable, "-c", "from tf2_msgs.msg import TFMessage"], capture_output=True, timeout=120
    )
    return probe.returncode == 0


def build_tf2_msgs(work: Path) -> Tf2Msgs:
    """Build the tf2_msgs stand-in (TFMessage.msg = ``geometry_msgs/TransformStamped[] transforms``) with colcon in
    ``work`` from the pip build wheels (requirements-tf-build.txt), with ros-pip-facts section 2's workarounds: all
    build wheels installed (make), AMENT_PREFIX_PATH = the venv for CMake's ament index lookups, and the wheels'
    baked /opt/python paths rewritten (scripts/fix_ros_wheel_cmake_paths.py, which make runs; checked here). Takes
    ~20 s on 2 cores. Where tf2_msgs imports already, builds nothing."""
    if tf2_msgs_importable():
        return Tf2Msgs(None)
    venv = Path(sys.prefix)
    if (
        not (venv / "share" / "ament_cmake_core").is_dir()
        or not (venv / "share" / "rosidl_default_generators").is_dir()
    ):
        raise RuntimeError(
            f"the ROS build wheels are not installed in {venv}: run `make` (it installs requirements-tf-build.txt)"
        )
    stale = [p for p in venv.glob("share/*/cmake/*.cmake") if "/opt/python/" in p.read_text()]
    if stale:
        raise RuntimeError(
            f"{len(stale)} ROS wheel CMake files still name /opt/python (e.g. {stale[0]}): "
            "run `make` (it runs scripts/fix_ros_wheel_cmake_paths.py)"
        )
    src = work / "src" / "tf2_msgs"
    (src / "msg").mkdir(parents=True, exist_ok=True)
    (src / "package.xml").write_text(TF2_MSGS_PACKAGE_XML)
    (src / "CMakeLists.txt").write_text(TF2_MSGS_CMAKE)
    (src / "msg" / "TFMessage.msg").write_text(TF_MESSAGE_MSG)
    env = dict(os.environ, AMENT_PREFIX_PATH=str(venv), PATH=_prepend(str(venv / "bin"), os.environ.get("PATH")))
    install = colcon_build(
        work,
        base_paths=[work / "src"],
        packages=["tf2_msgs"],
        env=env,
        cmake_args=["-DBUILD_TESTING=OFF", f"-DPython3_EXECUTABLE={sys.executable}"],
    )
    return Tf2Msgs(install / "tf2_msgs")
