"""QoS delivery of large point clouds between two processes: delivered / sent per publisher QoS, subscriber QoS and
Fast DDS profile. It measures the facts the localizer's ``cloud_reliability`` rule and the shipped profile
(config/fastdds_shm.xml) rest on.

Usage::

    python -m biloc_ros.benchmarks.qos [--messages 50] [--hz 10] [--repeats 2] [--domain 19] [--write FILE.md]

For each case a subscriber process and a publisher process are started (localhost discovery, their own
ROS_DOMAIN_ID). The subscriber takes raw clouds and never loads the profile; the publisher loads
``config/fastdds_shm.xml`` (FASTRTPS_DEFAULT_PROFILES_FILE) or runs with Fast DDS's defaults, which is the point: the
publisher's shared-memory segment decides. Once both sides report a match, the publisher sends ``--messages``
HDL-32E-like clouds (69,440 XYZIRT points, 22-byte points, 1.53 MB of CDR) at ``--hz``, each stamped with its send
time; the subscriber counts distinct stamps (delivered) and the receive latency. ``--write`` replaces the section
between this module's markers in the given Markdown file (created at its end if absent) with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import struct
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from biloc_core.platform_info import cpu_name

MARK_BEGIN = "<!-- biloc_ros.benchmarks.qos: begin -->"
MARK_END = "<!-- biloc_ros.benchmarks.qos: end -->"
TOPIC = "/bench_points"
STAMP_OFFSET = 4  # CDR: 4-byte encapsulation header, then header.stamp.sec (int32), header.stamp.nanosec (uint32)


@dataclass(frozen=True)
class Case:
    """One measured configuration: publisher / subscriber reliability and whether the publisher loads the profile."""

    pub_reliable: bool
    sub_reliable: bool
    pub_profile: bool

    @property
    def label(self) -> str:
        def rel(r: bool) -> str:
            return "reliable" if r else "best effort"

        return f"{rel(self.pub_reliable)} -> {rel(self.sub_reliable)}"


CASES = (
    Case(pub_reliable=True, sub_reliable=True, pub_profile=False),
    Case(pub_reliable=True, sub_reliable=True, pub_profile=True),
    Case(pub_reliable=False, sub_reliable=False, pub_profile=False),
    Case(pub_reliable=False, sub_reliable=False, pub_profile=True),
    Case(pub_reliable=True, sub_reliable=False, pub_profile=False),
    Case(pub_reliable=True, sub_reliable=False, pub_profile=True),
)


def _qos(reliable: bool, depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def _line(text: str) -> None:
    print(text, flush=True)


def _spin_until(executor, predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        executor.spin_once(timeout_sec=0.05)
    return True


def run_subscriber(reliable: bool) -> int:
    """Child: subscribe raw (KEEP_LAST 5, the depth of sensor_data), print MATCHED once a publisher matched, count
    until stdin closes, print one JSON line {stamps, latency_ms}."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    rclpy.init()
    node = rclpy.create_node("bench_qos_sub")
    stamps: set[int] = set()
    latency: list[float] = []

    def on_cloud(raw: bytes) -> None:
        now = time.time_ns()
        sec, nsec = struct.unpack_from("<iI", raw, STAMP_OFFSET)
        stamp = sec * 1_000_000_000 + nsec
        if stamp not in stamps:
            stamps.add(stamp)
            latency.append((now - stamp) / 1e6)

    sub = node.create_subscription(PointCloud2, TOPIC, on_cloud, _qos(reliable, 5), raw=True)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    closed = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), closed.set()), daemon=True).start()
    _line("READY")
    if not _spin_until(ex, lambda: sub.get_publisher_count() > 0 or closed.is_set(), 60.0):
        return 1
    _line("MATCHED")
    while not closed.is_set():
        ex.spin_once(timeout_sec=0.05)
    _line(json.dumps({"received": len(stamps), "latency_ms": latency}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def run_publisher(reliable: bool, messages: int, hz: float) -> int:
    """Child: wait for a matched subscriber, print MATCHED, wait for GO on stdin, send ``messages`` clouds at ``hz``
    (KEEP_LAST 10; each stamped with its send time), print SENT n."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    from biloc_core.benchmarks.io import hdl32e_like_scan
    from biloc_ros.rawmsg import cloud_cdr

    xyz, intensity, ring, t = hdl32e_like_scan()
    payload = bytearray(cloud_cdr(0, "velodyne", xyz, intensity, ring, t))
    rclpy.init()
    node = rclpy.create_node("bench_qos_pub")
    pub = node.create_publisher(PointCloud2, TOPIC, _qos(reliable, 10))
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    if not _spin_until(ex, lambda: pub.get_subscription_count() > 0, 60.0):
        return 1
    _line(f"MATCHED {len(payload)}")
    sys.stdin.readline()
    start = time.monotonic()
    for k in range(messages):
        due = start + k / hz
        while time.monotonic() < due:
            ex.spin_once(timeout_sec=max(0.0, min(0.01, due - time.monotonic())))
        sec, nsec = divmod(time.time_ns(), 1_000_000_000)
        struct.pack_into("<iI", payload, STAMP_OFFSET, sec, nsec)
        pub.publish(bytes(payload))
    _line(f"SENT {messages}")
    # keep the writer alive for a reliable resend of the last fragments before exiting
    if reliable:
        from rclpy.duration import Duration

        pub.wait_for_all_acked(Duration(seconds=5))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _child(role: str, env: dict[str, str], *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "biloc_ros.benchmarks.qos", "--role", role, *args]
    return subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)


def _expect(proc: subprocess.Popen, prefix: str) -> str:
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith(prefix):
            return line.strip()
    raise RuntimeError(f"child exited (code {proc.wait()}) before printing {prefix!r}")


def measure(case: Case, messages: int, hz: float, domain: int, profile: Path) -> dict:
    """Run one case once; returns {sent, received, latency_ms, payload_bytes}."""
    base = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "ROS_LOCALHOST_ONLY"):
        base.pop(var, None)
    pub_env = dict(base, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile)) if case.pub_profile else base
    sub = _child("sub", base, "--reliable" if case.sub_reliable else "--best-effort")
    pub = None
    try:
        _expect(sub, "READY")
        pub = _child(
            "pub",
            pub_env,
            "--reliable" if case.pub_reliable else "--best-effort",
            "--messages",
            str(messages),
            "--hz",
            str(hz),
        )
        size = int(_expect(pub, "MATCHED").split()[1])
        _expect(sub, "MATCHED")
        assert pub.stdin is not None
        pub.stdin.write("GO\n")
        pub.stdin.flush()
        _expect(pub, "SENT")
        pub.wait(timeout=30)
        time.sleep(1.0)  # drain: what has not arrived 1 s after the last send counts as lost
        assert sub.stdin is not None
        sub.stdin.close()
        result = json.loads(_expect(sub, "{"))
        sub.wait(timeout=30)
    finally:
        for p in (pub, sub):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    return {"sent": messages, "received": result["received"], "latency_ms": result["latency_ms"], "bytes": size}


def _versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    parts = []
    for dist, name in (("ros-rclpy", "rclpy"), ("ros-fastrtps", "Fast DDS"), ("ros-rmw-fastrtps-cpp", "rmw_fastrtps")):
        try:
            parts.append(f"{name} {version(dist)}")
        except PackageNotFoundError:
            parts.append(f"{name} (system install)")
    return ", ".join(parts)


def tx_packets() -> int:
    """Packets transmitted by every network interface except loopback so far (/proc/net/dev; 0 where absent)."""
    try:
        text = Path("/proc/net/dev").read_text()
    except OSError:
        return 0
    total = 0
    for line in text.splitlines()[2:]:
        name, _, counters = line.partition(":")
        if name.strip() != "lo" and counters.split():
            total += int(counters.split()[9])
    return total


def _delivered(rows: list[tuple[Case, list[dict]]], case: Case) -> str:
    runs = next(r for c, r in rows if c == case)
    return f"{sum(r['received'] for r in runs)}/{sum(r['sent'] for r in runs)}"


def table(rows: list[tuple[Case, list[dict]]], args: argparse.Namespace, tx: int) -> str:
    size = rows[0][1][0]["bytes"]
    intro = (
        f"Command: `python -m biloc_ros.benchmarks.qos --messages {args.messages} --hz {args.hz:g} "
        f"--repeats {args.repeats} --write docs/BENCHMARKS.md` ({time.strftime('%Y-%m-%d', time.gmtime())}). "
        f"Machine: {cpu_name()} ({os.cpu_count()} cores), {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, {_versions()}; load average {os.getloadavg()[0]:.1f} at the end "
        "(other jobs shared the machine); no bit kernels involved. "
        f"Two processes on one machine, localhost discovery ({tx} packets left through non-loopback interfaces "
        f"meanwhile); {args.messages} HDL-32E-like clouds (69,440 XYZIRT points, {size:,} B of CDR) at "
        f"{args.hz:g} Hz per run, raw on both sides. The subscriber (KEEP_LAST 5) never loads a profile; the "
        "publisher (KEEP_LAST 10) loads `config/fastdds_shm.xml` (32 MiB shared-memory segments) or none (Fast "
        "DDS's 512 KiB default). Delivered = distinct clouds received by 1 s after the last send; latency = receive "
        "time minus send time (one clock), median over the delivered clouds of all runs."
    )
    lines = [
        MARK_BEGIN,
        "## ROS transport: QoS delivery of large clouds (`python -m biloc_ros.benchmarks.qos`)",
        "",
        *textwrap.wrap(intro, 118, break_on_hyphens=False),
        "",
        "| publisher -> subscriber | publisher's profile | delivered / sent (each run) | median latency |",
        "|---|---|---|---|",
    ]
    for case, runs in rows:
        lat = [v for r in runs for v in r["latency_ms"]]
        med = f"{float(np.median(lat)):.1f} ms" if lat else "-"
        counts = ", ".join(f"{r['received']}/{r['sent']}" for r in runs)
        prof = "fastdds_shm.xml" if case.pub_profile else "default"
        lines.append(f"| {case.label} | {prof} | {counts} | {med} |")
    be_default = _delivered(rows, Case(False, False, False))
    be_profile = _delivered(rows, Case(False, False, True))
    mixed = _delivered(rows, Case(True, False, False))
    reading = (
        "Reading: a reliable subscriber never matches a best-effort publisher (DDS's requested / offered rule), so a "
        "best-effort driver needs a best-effort subscriber, and a best-effort subscriber of a reliable publisher "
        f"got {mixed} here with the default segment: hence the localizer's `cloud_reliability: auto` (reliable when "
        "every matched publisher is). A best-effort publisher with Fast DDS's default segment delivered "
        f"{be_default}, with the profile loaded in the publisher's process {be_profile}: the driver's own process "
        "must load it (`FASTRTPS_DEFAULT_PROFILES_FILE`, see the README). The lossy rows vary between runs and "
        "machines (the project's first probe, with 1,540,193-byte clouds, counted 1/50 and 15/50 for them); "
        + (
            "the rows with the profile and the reliable -> reliable rows delivered everything in every run."
            if all(r["received"] == r["sent"] for c, runs in rows if c.pub_profile or c.sub_reliable for r in runs)
            else "NOTE: a row with the profile or a reliable -> reliable row lost clouds in this run."
        )
    )
    lines += ["", *textwrap.wrap(reading, 118, break_on_hyphens=False), MARK_END]
    return "\n".join(lines) + "\n"


def write_section(path: Path, text: str) -> None:
    """Replace the marked section of ``path`` with ``text`` (append it when the markers are absent)."""
    old = path.read_text() if path.exists() else ""
    if MARK_BEGIN in old and MARK_END in old:
        head, rest = old.split(MARK_BEGIN, 1)
        tail = rest.split(MARK_END, 1)[1].lstrip("\n")
        new = head + text + ("\n" + tail if tail else "")
    else:
        new = old.rstrip("\n") + ("\n\n" if old else "") + text
    path.write_text(new)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m biloc_ros.benchmarks.qos", description=__doc__.split("\n\n")[0])
    p.add_argument("--messages", type=int, default=50)
    p.add_argument("--hz", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--domain", type=int, default=19, help="ROS_DOMAIN_ID for the two processes (default 19)")
    p.add_argument("--profile", type=Path, default=Path(__file__).resolve().parents[2] / "config" / "fastdds_shm.xml")
    p.add_argument("--write", type=Path, help="Markdown file whose marked section receives the table")
    p.add_argument("--role", choices=("sub", "pub"), help=argparse.SUPPRESS)
    rel = p.add_mutually_exclusive_group()
    rel.add_argument("--reliable", dest="reliable", action="store_true", help=argparse.SUPPRESS)
    rel.add_argument("--best-effort", dest="reliable", action="store_false", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == "sub":
        return run_subscriber(args.reliable)
    if args.role == "pub":
        return run_publisher(args.reliable, args.messages, args.hz)
    if not args.profile.is_file():
        p.error(f"no profile {args.profile}")
    rows = []
    tx0 = tx_packets()
    for case in CASES:
        runs = [measure(case, args.messages, args.hz, args.domain, args.profile) for _ in range(args.repeats)]
        rows.append((case, runs))
        counts = ", ".join(f"{r['received']}/{r['sent']}" for r in runs)
        prof = "profile" if case.pub_profile else "default"
        print(f"{case.label:28s} {prof:8s} {counts}", file=sys.stderr, flush=True)
    text = table(rows, args, tx_packets() - tx0)
    print(text)
    if args.write:
        write_section(args.write, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
