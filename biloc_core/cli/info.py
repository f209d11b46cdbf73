"""Show what a bag holds and how its clouds project.

Topics with types and message counts and the bag's duration; for every PointCloud2 topic its fields, points per
scan (after dropping non-finite points), the rings found with their measured elevations, and the valid-pixel
fraction of its 32 x 512 range image; for every pose topic (Odometry, PoseStamped, PoseWithCovarianceStamped, TF)
its rate and time coverage.

Projection: with --sensor, the preset's ring elevations and FOV (rows by ring when the cloud has a ring field);
without it, rows by ring ordered by the elevations measured on the bag itself when the cloud has rings, else
DiffLoc's FOV formula (+10 / -30 deg).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

EPILOG = """\
examples:
  biloc info ../shared/data/real/vlp32c_garage
  biloc info drive.bag --json                      # ROS 1 bag, machine-readable
  biloc info ouster_bag --sensor os1_32_g          # project with a sensor preset
  biloc info data/tiny/train_00 --cloud-topic /velodyne_points --row-mode fov
"""

NO_CLOUDS = (
    "no sensor_msgs/msg/PointCloud2 topic: this bag cannot be trained on, evaluated or localized in (convert a "
    "community bag with `biloc convert bag`; LaserScan and packet topics are not read)"
)
MEASURE_CLOUDS = 20  # clouds used to measure ring elevations when no preset is given


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="ROS 2 bag directory (sqlite3/mcap) or ROS 1 .bag file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--sensor", default=None, help="sensor preset for the projection (see biloc_core.sensors)")
    p.add_argument("--cloud-topic", action="append", default=None, help="only these cloud topics (repeatable)")
    p.add_argument(
        "--row-mode",
        choices=("auto", "ring", "fov"),
        default="auto",
        help="rows by ring or by DiffLoc's FOV formula (auto: ring when the cloud has rings)",
    )


def _projection(args: argparse.Namespace, has_ring: bool, measured: dict[int, float]) -> Any:
    from biloc_core.projection import ProjectionConfig

    mode = args.row_mode if args.row_mode != "auto" else ("ring" if has_ring else "fov")
    if args.sensor:
        return ProjectionConfig.for_sensor(args.sensor, row_mode=mode)
    if mode == "ring":
        n = max(measured) + 1 if measured else 0
        el = [measured.get(r, -90.0 - r) for r in range(n)]  # unseen ring numbers sort to the bottom
        vals = list(measured.values())
        return ProjectionConfig(
            fov_up_deg=max(vals) + 0.5, fov_down_deg=min(vals) - 0.5, row_mode="ring", ring_elevations_deg=tuple(el)
        )
    return ProjectionConfig()


def _cloud_summary(reader: Any, topic: str, args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from biloc_core.bags.reader import iter_clouds
    from biloc_core.pointcloud import DATATYPE_NAMES
    from biloc_core.projection import project_cloud
    from biloc_core.sensors import measure_ring_elevations

    fields: list[dict[str, Any]] = []
    sample: list[tuple[np.ndarray, np.ndarray]] = []
    has_ring = False
    for _, _, msg in _raw_clouds(reader, topic, 1):
        fields = [
            {
                "name": f.name,
                "offset": int(f.offset),
                "datatype": DATATYPE_NAMES.get(int(f.datatype), "?"),
                "count": int(f.count),
            }
            for f in msg.fields
        ]
    measured: dict[int, float] = {}
    if not args.sensor:
        for i, (_, _, cloud) in enumerate(iter_clouds(reader, topic)):
            if cloud.ring is None or i >= MEASURE_CLOUDS:
                break
            has_ring = True
            sample.append((cloud.xyz, cloud.ring))
        measured = measure_ring_elevations(sample)
    points, nonfinite, fractions, rings, frames, times = [], 0, [], set(), set(), []
    config = None
    for _, frame_id, cloud in iter_clouds(reader, topic):
        if config is None:
            has_ring = cloud.ring is not None
            config = _projection(args, has_ring, measured)
        points.append(len(cloud))
        nonfinite += cloud.n_nonfinite
        frames.add(frame_id)
        if cloud.ring is not None:
            rings.update(np.unique(cloud.ring).tolist())
        if cloud.time is not None and cloud.time.size:
            times.append((float(cloud.time.min()), float(cloud.time.max())))
        fractions.append(project_cloud(cloud, config).valid_fraction)
    pts = np.asarray(points) if points else np.zeros(1, int)
    out: dict[str, Any] = {
        "frame_ids": sorted(frames),
        "fields": fields,
        "scans": len(points),
        "points_per_scan": {"min": int(pts.min()), "median": float(np.median(pts)), "max": int(pts.max())},
        "nonfinite_points": int(nonfinite),
        "rings": len(rings),
        "ring_values": sorted(rings),
        "valid_pixel_fraction": {
            "median": float(np.median(fractions)) if fractions else 0.0,
            "min": float(min(fractions)) if fractions else 0.0,
        },
        "projection": {
            "row_mode": config.row_mode if config else None,
            "sensor": args.sensor,
            "fov_up_deg": config.fov_up_deg if config else None,
            "fov_down_deg": config.fov_down_deg if config else None,
        },
    }
    if measured:
        out["ring_elevations_deg"] = {str(k): round(v, 3) for k, v in measured.items()}
    if times:
        tt = np.asarray(times)
        out["point_time_s"] = {"min": float(tt[:, 0].min()), "max": float(tt[:, 1].max())}
    return out


def _raw_clouds(reader: Any, topic: str, limit: int) -> Any:
    from biloc_core.bags.messages import POINTCLOUD2
    from biloc_core.bags.reader import iter_messages

    for i, item in enumerate(iter_messages(reader, topic, (POINTCLOUD2,))):
        if i >= limit:
            return
        yield item


def _pose_summary(reader: Any, topic: str, msgtype: str) -> dict[str, Any]:
    from biloc_core.bags.messages import TF_MESSAGE
    from biloc_core.bags.poses import read_pose_track
    from biloc_core.bags.reader import iter_messages

    if msgtype == TF_MESSAGE:
        pairs: dict[str, int] = {}
        for _, _, msg in iter_messages(reader, topic, (TF_MESSAGE,)):
            for tr in msg.transforms:
                key = f"{tr.header.frame_id} -> {tr.child_frame_id}"
                pairs[key] = pairs.get(key, 0) + 1
        return {"type": msgtype, "transforms": pairs}
    track = read_pose_track(reader, topic)
    out: dict[str, Any] = {
        "type": msgtype,
        "poses": len(track),
        "frame_id": track.frame_id,
        "child_frame_id": track.child_frame_id,
        "rate_hz": round(track.rate_hz, 3),
    }
    if len(track):
        out["start_s"] = track.stamps_ns[0] * 1e-9
        out["end_s"] = track.stamps_ns[-1] * 1e-9
        out["coverage_s"] = (track.stamps_ns[-1] - track.stamps_ns[0]) * 1e-9
    return out


def summarise(args: argparse.Namespace) -> dict[str, Any]:
    from biloc_core.bags.messages import POINTCLOUD2, POSE_TYPES
    from biloc_core.bags.reader import connections_for, open_bag, topics

    with open_bag(args.bag) as reader:
        tops = topics(reader)
        clouds = [
            t.name for t in tops if t.msgtype == POINTCLOUD2 and (not args.cloud_topic or t.name in args.cloud_topic)
        ]
        for name in args.cloud_topic or []:
            connections_for(reader, name, (POINTCLOUD2,))  # TopicError: missing, or not a PointCloud2
        result: dict[str, Any] = {
            "bag": str(args.bag),
            "duration_s": (reader.end_time - reader.start_time) * 1e-9 if tops else 0.0,
            "start_s": reader.start_time * 1e-9 if tops else None,
            "topics": [{"name": t.name, "type": t.msgtype, "count": t.count} for t in tops],
            "clouds": {name: _cloud_summary(reader, name, args) for name in clouds},
            "poses": {t.name: _pose_summary(reader, t.name, t.msgtype) for t in tops if t.msgtype in POSE_TYPES},
        }
        if not clouds:
            result["note"] = NO_CLOUDS
    return result


def _print_text(r: dict[str, Any]) -> None:
    print(f"bag: {r['bag']}")
    print(f"duration: {r['duration_s']:.3f} s")
    print("topics:")
    for t in r["topics"]:
        print(f"  {t['name']:<32} {t['type']:<40} {t['count']:>8}")
    for name, c in r["clouds"].items():
        pps = c["points_per_scan"]
        print(f"cloud {name} (frame {', '.join(c['frame_ids'])}): {c['scans']} scans")
        print("  fields: " + ", ".join(f"{f['name']}:{f['datatype']}@{f['offset']}" for f in c["fields"]))
        print(
            f"  points per scan (finite): min {pps['min']}  median {pps['median']:.0f}  max {pps['max']}"
            f"   non-finite dropped: {c['nonfinite_points']}"
        )
        print(f"  rings: {c['rings']}" + (f" ({c['ring_values'][0]}..{c['ring_values'][-1]})" if c["rings"] else ""))
        if "ring_elevations_deg" in c:
            el = c["ring_elevations_deg"]
            print("  measured ring elevations (deg): " + " ".join(f"{k}:{v:+.2f}" for k, v in el.items()))
        if "point_time_s" in c:
            print(f"  per-point time: {c['point_time_s']['min']:+.4f} .. {c['point_time_s']['max']:+.4f} s")
        pr = c["projection"]
        print(
            f"  range image 32x512 ({pr['row_mode']} rows, fov {pr['fov_up_deg']:+.2f}/{pr['fov_down_deg']:+.2f}"
            f" deg): valid pixels median {c['valid_pixel_fraction']['median']:.3f}"
        )
    if "note" in r:
        print(f"note: {r['note']}")
    for name, p in r["poses"].items():
        if "transforms" in p:
            print(f"tf {name}: " + ", ".join(f"{k} x{v}" for k, v in p["transforms"].items()))
        else:
            print(
                f"poses {name} ({p['frame_id']} -> {p['child_frame_id']}): {p['poses']} at {p['rate_hz']:.2f} Hz"
                + (f", covering {p['coverage_s']:.3f} s" if "coverage_s" in p else "")
            )


def run(args: argparse.Namespace) -> int:
    result = summarise(args)
    if args.json:
        json.dump(result, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        _print_text(result)
    return 0
