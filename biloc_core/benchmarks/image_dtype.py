"""How much the online pipeline's image precision moves its estimates: float16 (rounded as the training cache stores
images, so online equals offline evaluation) against float32 (the projection's own values), per scan of recorded
drives, with the same model, K and seed.

Run: ``python -m biloc_core.benchmarks.image_dtype --model M --bags B... --out docs/results/seam/image_dtype.json``
Prints and records: per bag and over all scans, the median / p90 / max of the position (m) and orientation (deg)
difference between the two published poses (K-hypothesis means) and between the two hypothesis-0 answers, and each
variant's median error against the bags' ground truth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from biloc_core.bags.poses import default_pose_topic, read_pose_track
from biloc_core.bags.reader import default_cloud_topic, iter_clouds, open_bag
from biloc_core.geometry import pose_errors
from biloc_core.inference import Estimate, LocalizerSettings, OnlineLocalizer, load_localizer
from biloc_core.inference.loader import kernel_path
from biloc_core.platform_info import cpu_name as _cpu


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "max": float(np.max(x))}


def compare(model_path: str, bags: list[str], hypotheses: int, seed: int) -> dict:
    torch.set_num_threads(1)
    model, info = load_localizer(model_path)
    out: dict = {
        "model": model_path,
        "hypotheses": hypotheses,
        "seed": seed,
        "cpu": _cpu(),
        "kernel_path": kernel_path(model),
        "bags": {},
    }
    all_rows = []
    for bag in bags:
        runs = {
            dt: OnlineLocalizer(model, info, LocalizerSettings(hypotheses=hypotheses, seed=seed, image_dtype=dt))
            for dt in ("float16", "float32")
        }
        rows = []
        with open_bag(bag) as reader:
            track = read_pose_track(reader, default_pose_topic(reader))
            for stamp, _, cloud in iter_clouds(reader, default_cloud_topic(reader)):
                e = {dt: loc.push(cloud, stamp) for dt, loc in runs.items()}
                if all(isinstance(v, Estimate) for v in e.values()):
                    rows.append((stamp, e["float16"], e["float32"]))
        t_gt, q_gt, valid = track.interpolate(np.array([r[0] for r in rows], np.int64))
        rows = [r for r, v in zip(rows, valid, strict=True) if v]
        t_gt, q_gt = t_gt[valid], q_gt[valid]
        if not rows:
            raise SystemExit(f"{bag}: no scan with ground truth got an estimate from both variants")
        res = {}
        for what, get in (("mean", lambda e: (e.t, e.q)), ("hypothesis0", lambda e: (e.t_hyp[0], e.q_hyp[0]))):
            a = [get(r[1]) for r in rows]
            b = [get(r[2]) for r in rows]
            ta, qa = np.stack([x[0] for x in a]), np.stack([x[1] for x in a])
            tb, qb = np.stack([x[0] for x in b]), np.stack([x[1] for x in b])
            dt_m, dr_deg = pose_errors(ta, qa, tb, qb)
            e16 = pose_errors(ta, qa, t_gt, q_gt)
            e32 = pose_errors(tb, qb, t_gt, q_gt)
            res[what] = {
                "difference_m": _stats(dt_m),
                "difference_deg": _stats(dr_deg),
                "median_error_m": {"float16": float(np.median(e16[0])), "float32": float(np.median(e32[0]))},
                "median_error_deg": {"float16": float(np.median(e16[1])), "float32": float(np.median(e32[1]))},
                "scans_moved_over_1m": int((dt_m > 1.0).sum()),
            }
            if what == "mean":
                all_rows.append((dt_m, dr_deg))
        res["scans"] = len(rows)
        out["bags"][Path(bag).name] = res
    d_m = np.concatenate([r[0] for r in all_rows])
    d_deg = np.concatenate([r[1] for r in all_rows])
    out["all"] = {"scans": int(d_m.size), "difference_m": _stats(d_m), "difference_deg": _stats(d_deg)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--bags", nargs="+", required=True)
    ap.add_argument("--hypotheses", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="JSON file to write")
    args = ap.parse_args(argv)
    res = compare(args.model, args.bags, args.hypotheses, args.seed)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
