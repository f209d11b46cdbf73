"""Localize recorded bags without ROS: every cloud through the node's pipeline (OnlineLocalizer), in stamp order.

Each bag of --bags is one stream (the localizer is reset between bags). OUT receives estimates/ (a ROS 2 bag with
/pose, geometry_msgs/PoseWithCovarianceStamped, and /pose_hypotheses, geometry_msgs/PoseArray, stamped with the
clouds' stamps, frame = the model's map frame), predictions/<bag>.npz|csv in evaluate's format (the K hypotheses;
the truth where the bag has ground truth), predictions/<bag>_estimates.csv (published pose, covariance diagonal)
and summary.json (settings, scans without an estimate by reason, stage times). `biloc score --estimates
OUT/estimates --truth BAG` scores the result like a recording of the node.

The localizer settings below are LocalizerSettings' fields, the same names (with - for _) as the node's ROS
parameters; an unset flag keeps the setting's default.
"""

from __future__ import annotations

import argparse
import sys

EPILOG = """\
examples:
  biloc localize --model models/tiny_biloc.deploy.safetensors --bags data/tiny/test_00 --out loc/test_00
  biloc localize --model runs/tiny_biloc --bags data/tiny/test_00 data/tiny/val_00 --hypotheses 16 --seed 3 \
      --threads 2 --out loc/two_bags
  biloc score --estimates loc/test_00/estimates --truth data/tiny/test_00 --out score/test_00
"""

INTERRUPTED = (
    "OUT/estimates is left incomplete (the bag being written was not closed); remove OUT, or choose a new --out, "
    "and run the same command again"
)

_TYPES = {"int": int, "float": float, "str": str, "float_list": float}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from biloc_core.inference import setting_specs

    p.add_argument("--model", required=True, help="model, deploy or checkpoint file, or a run folder")
    p.add_argument("--bags", nargs="+", required=True, help="bags to localize (ROS 1 or ROS 2), one stream each")
    p.add_argument("--out", required=True, help="output directory (its estimates/ bag must not exist)")
    p.add_argument("--cloud-topic", default=None, help="PointCloud2 topic (default: the only one, or /velodyne_points)")
    p.add_argument("--frame-id", default=None, help="header frame of the estimates (default: the model's map frame)")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="storage of the estimates bag")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("localizer settings (LocalizerSettings; the node's ROS parameters)")
    for spec in setting_specs():
        rng = []
        if spec.min is not None or spec.max is not None:
            rng.append(f"range {_num(spec.min)} .. {_num(spec.max)}")
        default = list(spec.default) if spec.kind == "float_list" else spec.default
        rng.append(f"default {default!r}")
        kwargs: dict = {
            "type": _TYPES[spec.kind],
            "default": None,
            "metavar": {"int": "N", "float": "X", "str": "NAME", "float_list": "X"}[spec.kind],
            "help": f"{spec.description} ({'; '.join(rng)})",
        }
        if spec.choices:
            kwargs["choices"] = list(spec.choices)
            kwargs["metavar"] = "{" + ",".join(spec.choices) + "}"
        if spec.kind == "float_list":
            kwargs["nargs"] = "*"
        g.add_argument(_flag(spec.name), dest=f"setting_{spec.name}", **kwargs)


def settings_from_args(args: argparse.Namespace):
    """LocalizerSettings from the flags that were given (the others keep their defaults); ConfigError when a value
    is out of its range."""
    from biloc_core.inference import LocalizerSettings, setting_specs

    given = {s.name: getattr(args, f"setting_{s.name}") for s in setting_specs()}
    return LocalizerSettings.from_mapping({k: v for k, v in given.items() if v is not None})


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from biloc_core.localize import localize_bags

    settings = settings_from_args(args)
    bar: list[tqdm] = []

    def on_bag(name: str, clouds: int) -> None:
        if bar:
            bar[0].close()
            bar.clear()
        bar.append(
            tqdm(total=clouds, desc=name, unit="scan", disable=args.no_progress, file=sys.stderr, dynamic_ncols=True)
        )

    def on_scan(_name: str, _i: int, _n: int) -> None:
        bar[0].update(1)

    try:
        res = localize_bags(
            args.model,
            args.bags,
            args.out,
            settings,
            cloud_topic=args.cloud_topic,
            frame_id=args.frame_id,
            storage=args.storage,
            on_scan=on_scan,
            on_bag=on_bag,
        )
    finally:
        for b in bar:
            b.close()
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    for b in res.bags:
        resets = ", ".join(f"{v} reset(s) by {k}" for k, v in b.resets.items())
        print(
            f"{b.name}: {len(b.estimates)} estimates from {b.clouds} clouds on {b.cloud_topic}"
            + (f"; {resets}" if resets else "")
        )
    dropped = res.drop_counts()
    total = sum(dropped.values())
    print(
        f"no estimate for {total} scan(s)"
        + (": " + ", ".join(f"{k} {v}" for k, v in dropped.items()) if dropped else "")
    )
    print(f"frame {res.frame_id}; written to {args.out} (estimates/, predictions/, summary.json)")
    return 0
