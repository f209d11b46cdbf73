"""``replay``: play ROS 1 and ROS 2 bags into a live ROS 2 graph, the pip-only stand-in for ``ros2 bag play``.

    ros2 run biloc_ros replay BAG... [--rate R] [--loop] [--topics T...] [--remap OLD:=NEW] [--clock]
                                     [--start S] [--duration D] [--wait-for-subscribers SECONDS]

Bags (ROS 1 ``.bag``, ROS 2 sqlite3 / mcap folders, read with rosbags' AnyReader) play one after another in the order
given. Each message goes out as CDR bytes on its topic (``Publisher.publish(bytes)``): a ROS 2 bag's payload exactly as
recorded; a ROS 1 message deserialized and re-serialised as ROS 2 CDR with the ROS2_JAZZY typestore. Timing: message
``i`` of a bag is published at ``base + (t_i - t_start) / rate`` on the monotonic clock, where ``t_start`` is that
bag's start (after ``--start``) and ``base`` is where the previous bag's played span ended, so bags follow each other
without a gap and the first message of the first bag goes out at once.

``--start S`` / ``--duration D`` (seconds) select ``[start + S, start + S + D]`` of EACH bag, start being the bag's
first message time. ``--topics`` selects topics (each must be in at least one bag; a bag lacking one plays the
others); ``--remap OLD:=NEW`` renames a topic on the wire (repeatable).

``--clock`` publishes ``rosgraph_msgs/Clock`` on /clock (best effort, depth 1: the QoS rclpy's TimeSource subscribes
with): 100 Hz while waiting for the next message, the bag time advancing at the rate, and exactly each message's
recorded time just before the message goes out, so a ``use_sim_time`` node sees ``now() == header.stamp`` of a cloud
that is stamped with its bag time. The recorded stamps are kept: between bags /clock jumps from the last message time
of one bag to the first of the next (forward or backward, as the recordings' clocks are), and at a ``--loop`` it jumps
back to the first bag's start; a node reacts to that as to any time jump (the localizer's window reset rule).

Publishers are reliable, volatile, KEEP_LAST 10, unless a ROS 2 bag recorded the topic's offered QoS (then best
effort if a recorded publisher was, transient local if all were: see :func:`biloc_ros.rawmsg.qos_from_bag`). Unless
``FASTRTPS_DEFAULT_PROFILES_FILE`` is set, the process loads the package's large shared-memory Fast DDS profile
(share/biloc_ros/config/fastdds_shm.xml): the publisher's segment decides whether best-effort subscribers receive
large clouds. ``--wait-for-subscribers SECONDS`` waits until every publisher (/clock included) has a subscriber, at
most that long, then starts anyway with a warning.

Exit codes: 0 at the end of the bags or on SIGINT / SIGTERM; 2 with one ``replay: error: ...`` line for a bag that
cannot be read, a requested topic in no bag, or nothing left to publish. A topic whose message package is not
installed (for example tf2_msgs on a pip-only machine) is named in a warning and skipped when other topics remain.
A progress line is drawn on stderr when it is a terminal.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.node import Node

from biloc_core.errors import BagError, TopicError
from biloc_ros import rawmsg, signals

NS = 1_000_000_000
CLOCK_PERIOD_S = 0.01  # /clock at 100 Hz while waiting


@dataclass
class BagPlan:
    """One bag's part of the playback: which connections, which window [t_begin, t_end] (ns, bag time)."""

    path: Path
    is_ros2: bool
    topics: dict[str, str]  # bag topic -> msgtype, the topics it plays
    t_begin: int
    t_end: int
    count: int


@dataclass
class Plan:
    bags: list[BagPlan]
    out_topic: dict[str, str]  # bag topic -> published topic
    msgtype: dict[str, str]  # published topic -> msgtype
    qos: dict[str, list[Any]] = field(default_factory=dict)  # published topic -> recorded rosbags Qos profiles
    warnings: list[str] = field(default_factory=list)


def _parse_remap(text: str) -> tuple[str, str]:
    old, sep, new = text.partition(":=")
    if not sep or not old or not new:
        raise argparse.ArgumentTypeError(f"expected OLD:=NEW, got {text!r}")
    return _absolute(old), _absolute(new)


def _absolute(topic: str) -> str:
    return topic if topic.startswith("/") else "/" + topic


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="replay",
        description="Play ROS 1 / ROS 2 bags (sqlite3, mcap) into ROS 2 as raw CDR with the recorded timing.",
        epilog="examples:\n  ros2 run biloc_ros replay drive.mcap --clock --wait-for-subscribers 10\n"
        "  ros2 run biloc_ros replay a.bag b/ --topics /os_cloud_node/points --remap /os_cloud_node/points:="
        "/velodyne_points --rate 0.5",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("bags", nargs="+", type=Path, metavar="BAG", help="ROS 1 .bag files or ROS 2 bag folders / files")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start over after the last bag until stopped")
    p.add_argument("--topics", nargs="+", metavar="T", help="play only these topics (default: all)")
    p.add_argument("--remap", action="append", type=_parse_remap, default=[], metavar="OLD:=NEW", help="rename a topic")
    p.add_argument(
        "--clock",
        action="store_true",
        help="publish /clock from the bag time (for use_sim_time nodes); the recorded times are kept, so /clock jumps "
        "between bags (forward or back) and back to the first bag's start at a --loop",
    )
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds of each bag")
    p.add_argument("--duration", type=float, default=None, metavar="D", help="play at most D seconds of each bag")
    p.add_argument(
        "--wait-for-subscribers",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="before playing, wait up to SECONDS until every publisher has a subscriber (default 0: start at once)",
    )
    return p


def _open(path: Path, typestore: Any) -> Any:
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise BagError(f"bag {path}: no such file or folder")
    try:
        reader = AnyReader([path], default_typestore=typestore)
        reader.open()
    except Exception as err:  # rosbags raises several unrelated types for unreadable bags
        raise BagError(f"bag {path}: cannot be read as a ROS 1 or ROS 2 bag ({type(err).__name__}: {err})") from err
    return reader


def make_plan(opts: argparse.Namespace) -> Plan:
    """Open every bag once, check the requested topics, message packages and window; raise BagError / TopicError."""
    from rosbags.typesys import Stores, get_typestore

    if opts.rate <= 0:
        raise BagError(f"--rate must be > 0, got {opts.rate}")
    if opts.start < 0 or (opts.duration is not None and opts.duration <= 0):
        raise BagError(f"--start must be >= 0 and --duration > 0, got {opts.start} / {opts.duration}")
    remap = dict(opts.remap)
    wanted = None if opts.topics is None else [_absolute(t) for t in opts.topics]
    ts2 = get_typestore(Stores.ROS2_JAZZY)
    per_bag: list[tuple[Path, bool, dict[str, str], dict[str, list[Any]], int, int]] = []
    for path in opts.bags:
        reader = _open(path, ts2)
        try:
            topics = {c.topic: c.msgtype for c in reader.connections}
            qos: dict[str, list[Any]] = {}
            for c in reader.connections:
                qos.setdefault(c.topic, []).extend(getattr(c.ext, "offered_qos_profiles", None) or [])
            # rosbags' end_time is one nanosecond after the last message: keep the window inclusive of that message
            per_bag.append((path, bool(reader.is2), topics, qos, reader.start_time, reader.end_time - 1))
        finally:
            reader.close()
    have = sorted({t for _p, _r, topics, _q, _s, _e in per_bag for t in topics})
    if wanted is not None:
        missing = [t for t in wanted if t not in have]
        if missing:
            names = ", ".join(str(p) for p in opts.bags)
            raise TopicError(f"topic(s) {', '.join(missing)} not in {names}; the bag(s) have: {', '.join(have)}")
    plan = Plan(bags=[], out_topic={}, msgtype={})
    unusable: set[str] = set()
    for path, is2, topics, qos, start, end in per_bag:
        chosen: dict[str, str] = {}
        for topic, msgtype in topics.items():
            if (wanted is not None and topic not in wanted) or topic in unusable:
                continue
            out = remap.get(topic, topic)
            if topic not in plan.out_topic:
                try:
                    rawmsg.import_message_type(msgtype)
                    if not is2 and msgtype not in ts2.types:
                        raise rawmsg.MessageTypeError(
                            f"message type {msgtype}: not a ROS 2 Jazzy type, cannot re-serialise the ROS 1 message"
                        )
                except rawmsg.MessageTypeError as err:
                    plan.warnings.append(f"skipping {topic}: {err}")
                    unusable.add(topic)
                    continue
            if plan.msgtype.setdefault(out, msgtype) != msgtype:
                raise TopicError(f"topic {out} would carry two types: {plan.msgtype[out]} and {msgtype} ({path})")
            plan.out_topic[topic] = out
            plan.qos.setdefault(out, []).extend(qos.get(topic, []))
            chosen[topic] = msgtype
        t_begin = start + int(round(opts.start * NS))
        t_end = end if opts.duration is None else min(end, t_begin + int(round(opts.duration * NS)))
        if chosen and t_begin <= t_end:
            plan.bags.append(BagPlan(path, is2, chosen, t_begin, t_end, 0))
    if not plan.bags:
        why = "; ".join(plan.warnings) if plan.warnings else "no message in the selected topics and time window"
        raise TopicError(f"nothing to play: {why}")
    return plan


class Replayer(Node):
    """The replay node (``biloc_replay``): one publisher per played topic (+ /clock) and a playback thread."""

    def __init__(self, opts: argparse.Namespace, plan: Plan, stop: signals.Stop) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosbags.typesys import Stores, get_typestore

        super().__init__("biloc_replay")
        self.opts, self.plan, self.stop = opts, plan, stop
        self.log = self.get_logger()
        for line in plan.warnings:
            self.log.warning(line)
        self.pubs = {
            topic: self.create_publisher(
                rawmsg.import_message_type(msgtype), topic, rawmsg.qos_from_bag(plan.qos.get(topic, []))
            )
            for topic, msgtype in plan.msgtype.items()
        }
        self.clock_pub = None
        if opts.clock:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = self.create_publisher(
                Clock,
                "/clock",
                QoSProfile(
                    history=HistoryPolicy.KEEP_LAST,
                    depth=1,
                    reliability=ReliabilityPolicy.BEST_EFFORT,
                    durability=DurabilityPolicy.VOLATILE,
                ),
            )
            self._clock_msg = Clock()
        self.ts2 = get_typestore(Stores.ROS2_JAZZY)
        self.published = 0
        self.progress = sys.stderr.isatty()
        self.worker = threading.Thread(target=self._play_guarded, name="replay", daemon=True)
        self.worker.start()

    # -- playback ---------------------------------------------------------------------------------------------------
    def _publish_clock(self, t_ns: int) -> None:
        if self.clock_pub is not None:
            self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(int(t_ns), NS)
            self.clock_pub.publish(self._clock_msg)

    def _wait_for_subscribers(self) -> None:
        limit = self.opts.wait_for_subscribers
        if limit <= 0:
            return
        pubs = dict(self.pubs)
        if self.clock_pub is not None:
            pubs["/clock"] = self.clock_pub
        deadline = time.monotonic() + limit
        while not self.stop.is_set():
            lonely = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
            if not lonely:
                self.log.info(f"every publisher matched ({len(pubs)} topics)")
                return
            if time.monotonic() >= deadline:
                self.log.warning(f"no subscriber after {limit:g} s on {', '.join(sorted(lonely))}; playing anyway")
                return
            self.stop.wait(0.05)

    def _sleep_until(self, due: float, bag_at: Any) -> bool:
        """Wait on the monotonic clock until ``due``, publishing /clock at 100 Hz meanwhile (``bag_at(now)`` gives the
        bag time to publish). False when a stop was requested."""
        while True:
            now = time.monotonic()
            if now >= due:
                return not self.stop.is_set()
            if self.clock_pub is not None:
                self._publish_clock(bag_at(now))
                wait = min(CLOCK_PERIOD_S, due - now)
            else:
                wait = due - now
            if self.stop.wait(wait):
                return False

    def _play_guarded(self) -> None:
        try:
            self._wait_for_subscribers()
            while not self.stop.is_set():
                if not self._play_once():
                    return
                if not self.opts.loop:
                    break
                self.log.info("loop: starting over at the first bag (bag time jumps back)")
            if self.progress:
                print(file=sys.stderr)
            self.log.info(f"done: {self.published} messages published")
            self.stop.request(0)
        except Exception as err:  # a bag that fails mid-way: one clear line, exit 2
            print(f"replay: error: {err}", file=sys.stderr, flush=True)
            self.stop.request(2)

    def _play_once(self) -> bool:
        rate = self.opts.rate
        base = time.monotonic()
        for k, bag in enumerate(self.plan.bags):
            reader = _open(bag.path, self.ts2)
            try:
                conns = [c for c in reader.connections if c.topic in bag.topics]
                span = (bag.t_end - bag.t_begin) / NS / rate

                def bag_at(now: float, _b: BagPlan = bag, _base: float = base) -> int:
                    return min(_b.t_end, _b.t_begin + int((now - _base) * rate * NS))

                self._publish_clock(bag.t_begin)
                last_draw = 0.0
                for conn, t_ns, raw in reader.messages(connections=conns, start=bag.t_begin, stop=bag.t_end + 1):
                    due = base + (t_ns - bag.t_begin) / NS / rate
                    if not self._sleep_until(due, bag_at):
                        return False
                    if bag.is_ros2:
                        data = bytes(raw)
                    else:
                        data = bytes(self.ts2.serialize_cdr(reader.deserialize(raw, conn.msgtype), conn.msgtype))
                    self._publish_clock(t_ns)
                    self.pubs[self.plan.out_topic[conn.topic]].publish(data)
                    self.published += 1
                    if self.progress and time.monotonic() - last_draw > 0.2:
                        last_draw = time.monotonic()
                        el = (t_ns - bag.t_begin) / NS
                        print(
                            f"\r[bag {k + 1}/{len(self.plan.bags)}] {bag.path.name}  {el:8.2f} s  "
                            f"{self.published} msgs published",
                            end="",
                            file=sys.stderr,
                            flush=True,
                        )
                if not self._sleep_until(base + span, bag_at):
                    return False
                base += span
            finally:
                reader.close()
        return True

    def close(self) -> None:
        """Shutdown hook (``signals.run`` calls it before destroying the node): wake the playback thread, join it."""
        self.stop.request(0)
        self.worker.join(timeout=5.0)


def main(argv: list[str] | None = None) -> int:
    own, ros = signals.split_ros_args(sys.argv if argv is None else argv)
    opts = build_parser().parse_args(own[1:])
    try:
        plan = make_plan(opts)
    except (BagError, TopicError) as err:
        print(f"replay: error: {err}", file=sys.stderr, flush=True)
        return 2
    for line in plan.warnings:
        print(f"replay: warning: {line}", file=sys.stderr, flush=True)
    plan.warnings.clear()
    rawmsg.use_shm_profile_by_default()
    return signals.run(lambda stop: Replayer(opts, plan, stop), ros, on_shutdown=Replayer.close)


if __name__ == "__main__":
    sys.exit(main())
