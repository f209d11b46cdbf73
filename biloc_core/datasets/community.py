"""Bags made by community converters (ROS 1 or ROS 2) -> ROS 2 bags with XYZIRT clouds.

Community NCLT bags (nclt2ros) carry clouds with fields ``x y z i l`` (all FLOAT32): ``i`` is the intensity and ``l``
the HDL-32E LASER ID in firing order, which is NOT a ring (the laser order is interleaved). This module rewrites every
PointCloud2 in the velodyne driver's layout with ``ring`` = the laser id through
:data:`~biloc_core.datasets.common.HDL32E_LASER_TO_RING` (or the cloud's own ``ring`` field), ``intensity`` from
``intensity`` or ``i``, and ``time`` where the cloud has one; every other message whose type exists in ROS 2 Jazzy is
copied unchanged (re-serialised as CDR). Cloud frames and pose conventions stay as the source bag has them: the
frames of a community bag are its author's (nclt2ros: points (x, -y, -z) of NCLT's velodyne frame, i.e. z up,
x to the left of the vehicle; see docs/datasets.md).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.datasets.common import ConversionSummary, laser_to_ring
from biloc_core.errors import BagError, DatasetError

LASER_ID_FIELDS = ("l", "laser_id")


def _renamed_fields(msg: Any, laser_ids: bool) -> tuple[list[Any], bool]:
    """The message's fields with a laser-id field presented as ``ring`` (when it has no ring of its own)."""
    from biloc_core.pointcloud import Field

    names = [str(f.name) for f in msg.fields]
    use_laser = laser_ids and "ring" not in names and any(n in names for n in LASER_ID_FIELDS)
    out = []
    for f in msg.fields:
        name = str(f.name)
        if use_laser and name in LASER_ID_FIELDS:
            name = "ring"
        out.append(Field(name, int(f.offset), int(f.datatype), int(f.count)))
    return out, use_laser


def normalise_bag(
    src: str | Path,
    dst: str | Path,
    *,
    laser_ids: bool = True,
    storage: str = "sqlite3",
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> ConversionSummary:
    """Rewrite the bag ``src`` (ROS 1 .bag or ROS 2) as the ROS 2 bag ``dst`` with XYZIRT clouds.

    Args:
        laser_ids: map an ``l`` / ``laser_id`` field through the HDL-32E laser -> ring table (a cloud's own ``ring``
            field always wins).
        progress: called with 1 per message handled.

    Raises:
        DatasetError / BagError: unreadable source, a source without a PointCloud2 topic, an existing destination
            without ``overwrite``, bad laser ids.

    The bag is written as ``<dst>.partial`` and renamed when complete: an interrupted run leaves no half bag under
    ``dst`` (and the next run removes the ``.partial`` folder).
    """
    from biloc_core.bags.messages import POINTCLOUD2, typestore
    from biloc_core.bags.reader import describe_topics, open_bag, topics_of_type

    dst = Path(dst)
    summary = ConversionSummary(name=dst.name, bag=str(dst))
    if dst.exists():
        if not overwrite:
            raise DatasetError(f"destination {dst} exists; remove it or pass --overwrite")
    partial = dst.with_name(dst.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    known = set(typestore().types)
    with open_bag(src) as reader:
        if not topics_of_type(reader, (POINTCLOUD2,)):
            raise DatasetError(
                f"{src} has no {POINTCLOUD2} topic, nothing to convert; the bag has: {describe_topics(reader)}"
            )
        try:
            _copy_bag(reader, src, partial, storage, known, laser_ids, summary, progress)
        except BaseException:  # Ctrl-C included: no half bag is left behind
            shutil.rmtree(partial, ignore_errors=True)
            raise
    if dst.exists():
        shutil.rmtree(dst)
    partial.rename(dst)
    return summary


def _copy_bag(
    reader: Any,
    src: str | Path,
    dst: Path,
    storage: str,
    known: set[str],
    laser_ids: bool,
    summary: ConversionSummary,
    progress: Callable[[int], None] | None,
) -> None:
    """Every message of ``reader`` (the bag ``src``) into a new ROS 2 bag ``dst``: clouds rewritten as XYZIRT, the
    other messages of ROS 2 Jazzy types copied; counts go to ``summary``."""
    from biloc_core.bags.messages import POINTCLOUD2, stamp_to_ns
    from biloc_core.bags.writer import BagWriter
    from biloc_core.datasets.common import Scan, write_scan
    from biloc_core.pointcloud import decode_pointcloud2

    with BagWriter(dst, storage=storage) as writer:
        skipped_types: dict[str, int] = {}
        for conn, t_ns, raw in reader.messages():
            if progress is not None:
                progress(1)
            if conn.msgtype not in known:
                skipped_types[conn.msgtype] = skipped_types.get(conn.msgtype, 0) + 1
                continue
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as err:
                raise BagError(f"{src}: cannot deserialise {conn.msgtype} on {conn.topic} at {t_ns} ns: {err}") from err
            if conn.msgtype != POINTCLOUD2:
                writer.write_raw(conn.topic, conn.msgtype, t_ns, msg)
                summary.count_read(conn.topic)
                continue
            fields, used_laser = _renamed_fields(msg, laser_ids)
            stamp = stamp_to_ns(msg.header.stamp)
            cloud = decode_pointcloud2(
                fields,
                msg.data if isinstance(msg.data, np.ndarray) else bytes(msg.data),
                point_step=int(msg.point_step),
                row_step=int(msg.row_step),
                height=int(msg.height),
                width=int(msg.width),
                is_bigendian=bool(msg.is_bigendian),
                stamp_ns=stamp,
            )
            ring = None
            if cloud.ring is not None:
                ring = laser_to_ring(cloud.ring) if used_laser else cloud.ring.astype(np.uint16)
            time = None if cloud.time is None else cloud.time.astype(np.float32)
            write_scan(
                writer, conn.topic, stamp, str(msg.header.frame_id), Scan(cloud.xyz, cloud.intensity, ring, time)
            )
            summary.drop("points dropped as non-finite", cloud.n_nonfinite)
            summary.scans_found += 1
            summary.scans_written += 1
            summary.points_written += len(cloud)
            summary.first_stamp_ns = stamp if summary.first_stamp_ns is None else min(summary.first_stamp_ns, stamp)
            summary.last_stamp_ns = stamp if summary.last_stamp_ns is None else max(summary.last_stamp_ns, stamp)
            if used_laser:
                summary.count_read("clouds with laser ids mapped to rings")
        for msgtype, n in sorted(skipped_types.items()):
            summary.drop(f"messages of type {msgtype} (not in ROS 2 Jazzy) left out", n)
