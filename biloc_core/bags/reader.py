"""Reading bags: topics with types and counts, and PointCloud2 scans decoded to :class:`~biloc_core.pointcloud.Cloud`.

A bag is a ROS 2 bag directory (sqlite3 or mcap, with metadata.yaml), a single ``.db3``/``.mcap`` file of one, or a
ROS 1 ``.bag`` file. All go through rosbags' AnyReader with the Jazzy typestore as the default for ROS 2 bags.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from biloc_core.bags.messages import POINTCLOUD2, stamp_to_ns, typestore
from biloc_core.errors import BagError, BilocError, TopicError
from biloc_core.pointcloud import Cloud, decode_message


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str
    count: int


def _normalise_path(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag not found: {p} (expected a ROS 2 bag directory, a .db3/.mcap file or a ROS 1 .bag)")
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists():
        return p.parent
    return p


def bag_name(path: str | Path) -> str:
    """A bag's sequence name: its directory's name (also for the .db3 / .mcap file inside one), or a ROS 1 bag
    file's stem."""
    p = Path(path)
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists():
        p = p.parent
    return p.name if p.is_dir() else p.stem


@contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """An open rosbags AnyReader over one bag."""
    from rosbags.highlevel import AnyReader

    p = _normalise_path(path)
    try:
        reader = AnyReader([p], default_typestore=typestore())
        reader.open()
    except BilocError:
        raise
    except Exception as err:  # rosbags raises several unrelated types for unreadable bags
        raise BagError(f"cannot open bag {p}: {err}") from err
    try:
        yield reader
    finally:
        reader.close()


def topics(reader: Any) -> list[TopicInfo]:
    """Topics of an open reader, sorted by name."""
    out: dict[str, TopicInfo] = {}
    for conn in reader.connections:
        prev = out.get(conn.topic)
        count = conn.msgcount + (prev.count if prev else 0)
        out[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count)
    return [out[k] for k in sorted(out)]


def describe_topics(reader: Any) -> str:
    return ", ".join(f"{t.name} [{t.msgtype}] x{t.count}" for t in topics(reader)) or "(no topics)"


def connections_for(reader: Any, topic: str, msgtypes: Sequence[str]) -> list[Any]:
    """The connections of ``topic``; raises TopicError listing the bag's topics if it is missing or mistyped."""
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise TopicError(f"topic {topic!r} not in bag; the bag has: {describe_topics(reader)}")
    bad = [c.msgtype for c in conns if c.msgtype not in msgtypes]
    if bad:
        raise TopicError(
            f"topic {topic!r} has type {bad[0]}; expected one of {list(msgtypes)}; "
            f"the bag has: {describe_topics(reader)}"
        )
    return conns


def topics_of_type(reader: Any, msgtypes: Sequence[str]) -> list[str]:
    return sorted({c.topic for c in reader.connections if c.msgtype in msgtypes})


def iter_messages(reader: Any, topic: str, msgtypes: Sequence[str]) -> Iterator[tuple[int, str, Any]]:
    """(bag time ns, msgtype, deserialised message) of one topic, in bag-time order."""
    for conn, t_ns, raw in reader.messages(connections=connections_for(reader, topic, msgtypes)):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as err:
            raise BagError(f"cannot deserialise a {conn.msgtype} on {topic} at {t_ns} ns: {err}") from err
        yield t_ns, conn.msgtype, msg


def iter_clouds(reader: Any, topic: str) -> Iterator[tuple[int, str, Cloud]]:
    """(header stamp ns, frame_id, decoded cloud) for every PointCloud2 on ``topic``."""
    for _, _, msg in iter_messages(reader, topic, (POINTCLOUD2,)):
        yield stamp_to_ns(msg.header.stamp), str(msg.header.frame_id), decode_message(msg)


def default_cloud_topic(reader: Any) -> str:
    """The only PointCloud2 topic, or /velodyne_points when there are several; else TopicError."""
    clouds = topics_of_type(reader, (POINTCLOUD2,))
    if len(clouds) == 1:
        return clouds[0]
    if "/velodyne_points" in clouds:
        return "/velodyne_points"
    raise TopicError(
        f"cannot choose a cloud topic: expected exactly one PointCloud2 topic, found {clouds or 'none'}; "
        f"the bag has: {describe_topics(reader)}"
    )


def require_clouds(path: str | Path, topic: str | None = None, choose: bool = True) -> str | None:
    """The PointCloud2 topic that training and evaluation read from the bag at ``path``: ``topic``, or (when None)
    :func:`default_cloud_topic` with ``choose``, or without it just a check that the bag has some PointCloud2 topic
    (the caller picks one later; None is returned). Reads only the bag's index, so a bag without clouds is refused
    before any frame cache is built.

    Raises:
        BagError: the bag is missing or unreadable. TopicError (naming the bag): no (such) PointCloud2 topic, or it
            holds no message (zero scans).
    """
    with open_bag(path) as reader:
        try:
            if topic is None and not choose:
                clouds = [t for t in topics(reader) if t.msgtype == POINTCLOUD2]
                if not clouds:
                    raise TopicError(f"no {POINTCLOUD2} topic; the bag has: {describe_topics(reader)}")
                if not any(t.count for t in clouds):
                    raise TopicError(f"its cloud topics {[t.name for t in clouds]} hold no message (zero scans)")
                return None
            name = default_cloud_topic(reader) if topic is None else topic
            connections_for(reader, name, (POINTCLOUD2,))
        except TopicError as err:
            raise TopicError(f"{path}: {err}") from err
        count = sum(t.count for t in topics(reader) if t.name == name)
        if count == 0:
            raise TopicError(f"{path}: cloud topic {name!r} holds no message (zero scans)")
        return name
