"""The default model's figures for docs/demo-model.md, from ``biloc evaluate``'s K = 8 predictions on the held-out
drives (scripts/train_demo_model.sh writes them), and the Scan Context reference timed on this machine.

    python scripts/demo_model_metrics.py --eval runs/demo_eval --data data/demo --out docs/demo-model/metrics.json

For every held-out drive and pooled: the histogram of ``training_passes`` (how many training drives passed each
frame's place: within 5 m and 30 deg heading, evaluate's rule); the accuracy (:func:`biloc_core.demo_report.accuracy`:
median / p90 position, median orientation, 2-sigma coverage of the K-hypothesis covariance) on the covered frames
(>= 4 passes) and on all frames for the K = 8 mean (the node's published pose), hypothesis 0 (K = 1), the mean
training pose, the model on shuffled features (the feature-use control) and Scan Context retrieval over the training
frames (evaluate's rows); plus Scan Context's database size and its time per query (descriptor of a raw cloud +
search, median over the demo drive's clouds, one thread), with the CPU named.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from biloc_core.consistency import nees
from biloc_core.demo_report import COVERED_PASSES, accuracy, cpu_name
from biloc_core.evaluate import Predictions
from biloc_core.geometry import pose_errors
from biloc_core.inference.hypotheses import hypothesis_stats, pose_error_vector

HELD_OUT = ("demo", "test_00", "test_01")
MAX_PASSES = 7


def _rows(p: Predictions) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(t_est (N, 3), q_est (N, 4), translation NEES (N,) or None) per method."""
    t_mean, q_mean, cov = hypothesis_stats(p.t_hyp, p.q_hyp)
    err = pose_error_vector(t_mean, q_mean, p.t_gt, p.q_gt)
    nees_t = nees(err[:, :3], cov[:, :3, :3])[0]
    rows: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {
        "model, K = 8 mean (published pose)": (t_mean, q_mean, nees_t),
        "model, hypothesis 0 (K = 1)": (p.t_hyp[:, 0], p.q_hyp[:, 0], None),
    }
    for key, name in (
        ("meanpose", "mean training pose"),
        ("shuffled", "control: model on shuffled features (K = 1)"),
        ("retrieval", "Scan Context retrieval"),
    ):
        if f"t_{key}" in p.extra:
            rows[name] = (p.extra[f"t_{key}"], p.extra[f"q_{key}"], None)
    return rows


def _pool(preds: list[Predictions]) -> Predictions:
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in preds])

    keys = set.intersection(*(set(p.extra) for p in preds))
    return Predictions(
        name="pooled",
        frame=cat("frame"),
        stamp_ns=cat("stamp_ns"),
        t_gt=cat("t_gt"),
        q_gt=cat("q_gt"),
        t_hyp=cat("t_hyp"),
        q_hyp=cat("q_hyp"),
        extra={k: np.concatenate([p.extra[k] for p in preds]) for k in keys},
        passes=cat("passes"),
    )


def accuracy_table(p: Predictions) -> dict[str, dict[str, dict]]:
    covered = p.passes >= COVERED_PASSES
    out: dict[str, dict[str, dict]] = {}
    for name, (t, q, n_t) in _rows(p).items():
        out[name] = {}
        for part, m in (("covered", covered), ("all", np.ones(covered.shape, bool))):
            a = accuracy(t[m], q[m], p.t_gt[m], p.q_gt[m], None if n_t is None else n_t[m])
            te, re = pose_errors(t[m], q[m], p.t_gt[m], p.q_gt[m])
            a["mean_position_m"] = float(te.mean()) if te.size else None
            a["mean_orientation_deg"] = float(re.mean()) if re.size else None
            out[name][part] = a
    return out


def scan_context_timing(train_bags: list[str], query_bag: str) -> dict:
    """Database size and per-query time (descriptor of a raw cloud, then search) over ``query_bag``'s clouds."""
    from biloc_core.bags.reader import default_cloud_topic, iter_clouds, open_bag
    from biloc_core.retrieval import ScanContextConfig, ScanContextIndex, scan_context
    from biloc_core.score import training_database

    cfg = ScanContextConfig()
    t0 = time.perf_counter()
    db = training_database(train_bags, config=cfg)
    build_s = time.perf_counter() - t0
    index = ScanContextIndex(db.descriptors, db.t, db.q, cfg)
    desc_ms, search_ms = [], []
    with open_bag(query_bag) as reader:
        for _, _, cloud in iter_clouds(reader, default_cloud_topic(reader)):
            a = time.perf_counter()
            d = scan_context(cloud.xyz, cfg)
            b = time.perf_counter()
            index.estimate_pose(d)
            c = time.perf_counter()
            desc_ms.append((b - a) * 1e3)
            search_ms.append((c - b) * 1e3)
    total = np.asarray(desc_ms) + np.asarray(search_ms)
    return {
        "database_size": int(db.descriptors.shape[0]),
        "database_build_s": build_s,
        "queries": len(total),
        "ms_per_query_median": float(np.median(total)),
        "descriptor_ms_median": float(np.median(desc_ms)),
        "search_ms_median": float(np.median(search_ms)),
        "config": "20 rings x 60 sectors, 80 m, 10 ring-key candidates, raw clouds, one thread",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--eval", default="runs/demo_eval", help="biloc evaluate output folder (K = 8, training bags)")
    ap.add_argument("--data", default="data/demo", help="the demo preset's bags")
    ap.add_argument("--out", default="docs/demo-model/metrics.json")
    ap.add_argument("--no-timing", action="store_true", help="skip the Scan Context timing")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    preds = [Predictions.load_npz(Path(args.eval, "predictions", f"{n}.npz")) for n in HELD_OUT]
    if any(p.passes is None for p in preds):
        sys.exit("the evaluation has no training passes: evaluate with the training bags")
    out: dict = {"cpu": cpu_name(), "kernel": platform.release(), "covered_passes": COVERED_PASSES, "drives": {}}
    with open(Path(args.eval, "results.json"), encoding="utf-8") as fh:
        out["evaluation"] = json.load(fh)["info"]
    for p in [*preds, _pool(preds)]:
        hist = np.bincount(np.asarray(p.passes, np.int64), minlength=MAX_PASSES + 1)
        out["drives"][p.name] = {
            "frames": int(len(p.frame)),
            "training_passes_histogram": {str(i): int(c) for i, c in enumerate(hist)},
            "accuracy": accuracy_table(p),
        }
    if not args.no_timing:
        train = sorted(str(b) for b in Path(args.data).glob("train_*"))
        out["scan_context"] = scan_context_timing(train, str(Path(args.data, "demo")))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(out, fh, indent=1)
        fh.write("\n")
    print(markdown(out))
    return 0


def _f(v: object, d: int = 2) -> str:
    return "-" if v is None else f"{v:.{d}f}"


def markdown(out: dict) -> str:
    """The tables docs/demo-model.md quotes."""
    md = ["| drive | frames | " + " | ".join(f"{i} passes" for i in range(MAX_PASSES + 1)) + " |"]
    md.append("|---" * (MAX_PASSES + 3) + "|")
    for name, d in out["drives"].items():
        h = d["training_passes_histogram"]
        md.append(f"| {name} | {d['frames']} | " + " | ".join(str(h[str(i)]) for i in range(MAX_PASSES + 1)) + " |")
    md.append("")
    for name, d in out["drives"].items():
        md.append(f"**{name}**")
        md.append("")
        md.append(
            "| method | covered: n, median m / deg, mean m, p90 m, in 2 sigma "
            "| all: n, median m / deg, mean m, p90 m, in 2 sigma |"
        )
        md.append("|---|---|---|")
        for method, a in d["accuracy"].items():
            cells = []
            for part in ("covered", "all"):
                x = a[part]
                cells.append(
                    f"{x['frames']}, {_f(x['median_position_m'])} / {_f(x['median_orientation_deg'])}, "
                    f"{_f(x['mean_position_m'])}, {_f(x['p90_position_m'])}, {_f(x['coverage_2sigma'], 3)}"
                )
            md.append(f"| {method} | {cells[0]} | {cells[1]} |")
        md.append("")
    if "scan_context" in out:
        s = out["scan_context"]
        md.append(
            f"Scan Context: database {s['database_size']} training clouds, {s['ms_per_query_median']:.1f} ms per query "
            f"(descriptor {s['descriptor_ms_median']:.1f} + search {s['search_ms_median']:.1f}; median of "
            f"{s['queries']}), {out['cpu']}."
        )
    return "\n".join(md)


if __name__ == "__main__":
    sys.exit(main())
