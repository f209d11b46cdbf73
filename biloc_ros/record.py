"""``record``: record topics of a live ROS 2 graph into a ROS 2 bag, the pip-only stand-in for ``ros2 bag record``.

    ros2 run biloc_ros record OUT --topics T... [--storage mcap|sqlite3]

Each topic is subscribed raw (``raw=True``: the CDR bytes as received, written unchanged) once it appears in the graph;
its type is the one its publishers announce, and the subscription matches the publishers' QoS: reliable when every
publisher of the topic is reliable (a best-effort subscriber would lose fragments of large messages), best effort
otherwise (a reliable subscriber never matches a best-effort publisher); transient local when every publisher is
(``/tf_static``), volatile otherwise; KEEP_LAST 100. The bag (rosbags Writer, version 9) stores each message with its
receive stamp on the node's clock (``use_sim_time`` makes it the sim time) and the QoS the topic was subscribed with.

SIGINT / SIGTERM end the recording: the executor stops, the bag is closed (every message handed to a callback is in
it) and the process exits 0. Exit 2 with one ``record: error: ...`` line when OUT exists or the storage is unknown.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from biloc_core.errors import BagError
from biloc_ros import rawmsg, signals

DEPTH = 100
GRAPH_POLL_S = 0.1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="record",
        description="Record ROS 2 topics raw into a ROS 2 bag (rosbags writer, version 9).",
        epilog="example:\n  ros2 run biloc_ros record run1 --topics /pose /pose_hypotheses /diagnostics",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", type=Path, metavar="OUT", help="bag folder to create (must not exist)")
    p.add_argument("--topics", nargs="+", required=True, metavar="T", help="topics to record")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="storage plugin (default mcap)")
    return p


def subscription_qos(publisher_qos: list[Any]) -> QoSProfile:
    """The QoS to subscribe with, from the rclpy QoSProfiles of a topic's publishers (see the module docstring)."""
    reliable = bool(publisher_qos) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in publisher_qos)
    latched = bool(publisher_qos) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in publisher_qos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class Recorder(Node):
    """The record node (``biloc_record``): polls the graph until each topic appears, then subscribes it raw."""

    def __init__(self, out: Path, topics: list[str], storage: str, stop: signals.Stop) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        super().__init__("biloc_record")
        self.stop = stop
        self.out = out
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(out, version=9, storage_plugin=plugin)
        self.writer.open()
        self.pending = list(dict.fromkeys(t if t.startswith("/") else "/" + t for t in topics))
        self.counts: dict[str, int] = {}
        self.subs: list[Any] = []
        self.get_logger().info(f"recording {', '.join(self.pending)} into {out} ({storage})")
        self._poll()
        self.timer = self.create_timer(GRAPH_POLL_S, self._poll) if self.pending else None

    def _poll(self) -> None:
        """Subscribe every pending topic that now has a publisher in the graph."""
        graph = dict(self.get_topic_names_and_types())
        for topic in list(self.pending):
            types = graph.get(topic)
            if not types:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            msgtype = types[0]
            self.pending.remove(topic)
            try:
                cls = rawmsg.import_message_type(msgtype)
                if msgtype not in self.ts.types:
                    raise rawmsg.MessageTypeError(f"message type {msgtype}: unknown to the ROS 2 Jazzy typestore")
            except rawmsg.MessageTypeError as err:
                self.get_logger().warning(f"not recording {topic}: {err}")
                continue
            qos = subscription_qos([i.qos_profile for i in infos])
            conn = self.writer.add_connection(
                topic, msgtype, typestore=self.ts, offered_qos_profiles=[rawmsg.qos_to_bag(qos)]
            )
            self.counts[topic] = 0
            self.subs.append(
                self.create_subscription(
                    cls, topic, lambda raw, _c=conn, _t=topic: self._write(_c, _t, raw), qos, raw=True
                )
            )
            self.get_logger().info(f"subscribed {topic} ({msgtype}, {qos.reliability.name.lower()})")
        if not self.pending and getattr(self, "timer", None) is not None:
            self.timer.cancel()

    def _write(self, conn: Any, topic: str, raw: bytes) -> None:
        self.writer.write(conn, self.get_clock().now().nanoseconds, raw)
        self.counts[topic] += 1

    def drain(self) -> int:
        """Take every message already received by a subscription but not yet handed to a callback (the executor has
        stopped) and write it; returns how many. This is what makes 'nothing received is lost' hold at a signal."""
        taken = 0
        for sub in self.subs:
            while True:
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
                if got is None:
                    break
                sub.callback(got[0])
                taken += 1
        return taken

    def close(self) -> None:
        """Shutdown hook: write what is still queued, close the bag (the executor has stopped: no callback runs
        meanwhile)."""
        try:
            self.drain()
        finally:
            self.writer.close()
        total = sum(self.counts.values())
        summary = ", ".join(f"{t} {n}" for t, n in self.counts.items()) or "no topic appeared"
        print(f"record: wrote {total} messages to {self.out} ({summary})", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    own, ros = signals.split_ros_args(sys.argv if argv is None else argv)
    opts = build_parser().parse_args(own[1:])
    if opts.out.exists():
        print(f"record: error: {BagError(f'output {opts.out} already exists; expected a new path')}", file=sys.stderr)
        return 2
    return signals.run(
        lambda stop: Recorder(opts.out, opts.topics, opts.storage, stop), ros, on_shutdown=Recorder.close
    )


if __name__ == "__main__":
    sys.exit(main())
