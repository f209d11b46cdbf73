"""Convert raw NCLT / Oxford Radar RobotCar downloads, or community bags, into BiLoc's ROS 2 bags.

One bag per sequence (OUT/<date or sequence>/), clouds XYZIRT on /velodyne_points in the sensor frame (z up, ring 0
lowest), /ground_truth nav_msgs/Odometry map (ENU) -> base_link at every scan stamp, /tf_static base_link -> sensor;
plus OUT/splits.yaml naming the train/test bags of the papers' splits. Complete bags already in OUT are kept, so an
interrupted run resumes. Layouts and frame changes: docs/datasets.md.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from biloc_core.cli.argtypes import positive_float

#: ``--help`` examples of each nested command (``biloc convert nclt --help``); ``biloc convert --help`` shows all.
EXAMPLES = {
    "nclt": [
        "biloc convert nclt --root ~/nclt --split train --split test --out bags/nclt",
        "biloc convert nclt --root ~/nclt --date 2012-01-22 --out bags/nclt --source hits",
    ],
    "oxford": [
        "biloc convert oxford --root ~/oxford --split all --out bags/oxford",
        "biloc convert oxford --root ~/oxford --sequence 2019-01-11-14-02-26 --out bags/oxford \\\n"
        "      --extrinsics ~/robotcar-dataset-sdk/extrinsics --format png",
    ],
    "bag": ["biloc convert bag --src nclt2ros_2012-01-22.bag --out bags/nclt_community/2012-01-22"],
}


def examples(*names: str) -> str:
    """The ``examples:`` epilog of the nested commands ``names``."""
    return "examples:\n" + "".join(f"  {line}\n" for n in names for line in EXAMPLES[n])


EPILOG = examples(*EXAMPLES)
NESTED = "dataset"
INTERRUPTED = (
    "complete bags keep their names, the one being written never gets its name (it is written as NAME.partial); "
    "run the same command again to continue (complete bags are skipped)"
)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="rosbag2 storage (sqlite3)")
    p.add_argument("--overwrite", action="store_true", help="rewrite bags that already exist in OUT")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset", metavar="DATASET", required=True)
    n = sub.add_parser(
        "nclt",
        help="NCLT velodyne_sync (or velodyne_hits.bin) + groundtruth_<date>.csv",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("nclt"),
    )
    n.add_argument("--root", required=True, help="folder holding velodyne_data/ and ground_truth/ (or date folders)")
    n.add_argument("--date", action="append", default=[], help="a date, e.g. 2012-01-22 (repeatable)")
    n.add_argument(
        "--split",
        action="append",
        default=[],
        choices=("train", "test", "all"),
        help="the papers' split preset (repeatable; adds its dates)",
    )
    n.add_argument("--out", required=True, help="output folder: one bag per date + splits.yaml")
    n.add_argument(
        "--source",
        choices=("sync", "hits"),
        default="sync",
        help="velodyne_sync scans (default, what the papers use) or velodyne_hits.bin revolutions",
    )
    n.add_argument(
        "--max-gap", type=positive_float, default=0.25, help="largest ground-truth gap interpolated over (s)"
    )
    _common(n)

    o = sub.add_parser(
        "oxford",
        help="Oxford Radar RobotCar velodyne (.png / .bin) + gps/ins.csv",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("oxford"),
    )
    o.add_argument("--root", required=True, help="folder holding <seq>-radar-oxford-10k/ (or <seq>/) folders")
    o.add_argument("--sequence", action="append", default=[], help="e.g. 2019-01-11-14-02-26 (repeatable)")
    o.add_argument(
        "--split",
        action="append",
        default=[],
        choices=("train", "test", "all"),
        help="the papers' split preset (repeatable; adds its sequences)",
    )
    o.add_argument("--out", required=True, help="output folder: one bag per sequence + splits.yaml")
    o.add_argument("--lidar", choices=("left", "right"), default="left", help="velodyne_left (default) or right")
    o.add_argument(
        "--format",
        choices=("auto", "png", "bin"),
        default="auto",
        help="raw .png (exact rings, per-point time), SDK .bin, or auto (png where present)",
    )
    o.add_argument(
        "--extrinsics",
        default=None,
        help="folder with velodyne_left.txt / velodyne_right.txt / ins.txt (default: the SDK's values)",
    )
    o.add_argument(
        "--no-bin-rings",
        action="store_true",
        help="write .bin scans without rings instead of recovering them from elevation",
    )
    o.add_argument("--max-gap", type=positive_float, default=0.25, help="largest INS gap interpolated over (s)")
    _common(o)

    b = sub.add_parser(
        "bag",
        help="a community bag (ROS 1 or 2; fields i, l) -> XYZIRT ROS 2 bag",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("bag"),
    )
    b.add_argument("--src", required=True, help="ROS 1 .bag or ROS 2 bag folder")
    b.add_argument("--out", required=True, help="ROS 2 bag folder to create")
    b.add_argument(
        "--no-laser-ids",
        action="store_true",
        help="do not turn an 'l' / 'laser_id' field into rings (HDL-32E laser order)",
    )
    _common(b)


def _table(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'sequence':<22} {'found':>7} {'written':>7} {'dropped':>7} {'points':>11}  bag"]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['name']:<22} FAILED: {r['error']}")
            continue
        state = " (existing, kept)" if r["skipped_existing"] else ""
        lines.append(
            f"{r['name']:<22} {r['scans_found']:>7} {r['scans_written']:>7} {r['scans_dropped']:>7} "
            f"{r['points_written']:>11}  {r['bag']}{state}"
        )
        for reason, n in r["dropped"].items():
            lines.append(f"{'':<22}   dropped {n} {reason}")
        for kind, n in r["files_read"].items():
            lines.append(f"{'':<22}   read {n} {kind}")
        for note in r["notes"]:
            lines.append(f"{'':<22}   note: {note}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from biloc_core.cli.progress import progress_bar
    from biloc_core.datasets import common, splits
    from biloc_core.errors import BilocError, DatasetError

    if args.dataset == "bag":
        from biloc_core.datasets.community import normalise_bag

        with progress_bar(args.no_progress, desc=Path(args.src).name, unit="msg") as bar:
            s = normalise_bag(
                args.src,
                args.out,
                laser_ids=not args.no_laser_ids,
                storage=args.storage,
                overwrite=args.overwrite,
                progress=bar.update,
            )
        rows = [s.to_dict()]
        print(json.dumps(rows, indent=2) if args.json else _table(rows))
        return 0

    out = Path(args.out)
    if not Path(args.root).is_dir():
        raise DatasetError(f"--root {args.root!r} is not a folder; give the folder of the raw {args.dataset} download")
    names = splits.resolve_sequences(args.dataset, args.date if args.dataset == "nclt" else args.sequence, args.split)
    rows: list[dict[str, Any]] = []
    written: list[str] = []
    for name in names:
        try:
            if args.dataset == "nclt":
                from biloc_core.datasets.nclt import plan_date

                plan, summary = plan_date(args.root, name, source=args.source, max_gap_s=args.max_gap)
            else:
                from biloc_core.datasets.oxford import plan_sequence

                plan, summary = plan_sequence(
                    args.root,
                    name,
                    lidar=f"velodyne_{args.lidar}",
                    scan_format=args.format,
                    extrinsics_dir=args.extrinsics,
                    bin_rings=not args.no_bin_rings,
                    max_gap_s=args.max_gap,
                )
            with progress_bar(args.no_progress, total=len(plan.stamps_ns), desc=name, unit="scan") as bar:
                common.write_plan(
                    plan, out, summary, storage=args.storage, overwrite=args.overwrite, progress=bar.update
                )
        except BilocError as err:
            rows.append({"name": name, "error": str(err)})
            continue
        rows.append(summary.to_dict())
        written.append(name)
    if written:
        splits.write_splits_file(out, args.dataset, written)
    print(json.dumps(rows, indent=2) if args.json else _table(rows))
    if not written:  # nothing converted: a refusal, not a partial result
        first = rows[0]["error"].splitlines()[0]
        raise DatasetError(
            f"none of the {len(rows)} sequence(s) could be converted (the table above says why); {rows[0]['name']}: "
            f"{first}"
        )
    return 1 if any("error" in r for r in rows) else 0
