"""Mean position error by the number of training drives that passed each frame's place (sim-town `standard`).

A frame's passes: how many of the four training drives have a recorded scan within 5 m and 30 deg heading of its
ground-truth pose (``biloc_core.evaluate.training_passes``: the seen / novel rule of ``biloc evaluate``, per drive). The
training poses come from the deterministic drive plans (world seed 0, drive seed 0; no ray casting, no bags), the
frames and errors from the committed per-frame predictions of a results folder. For folders whose predictions
predate ``Predictions.passes`` (docs/results/standard_diffloc_teacher); RESULTS.md builds the same table ("By
training passes") from the passes that newer predictions store. Run from the repository root:

    .venv/bin/python docs/results/by_passes.py docs/results/standard [--split test|validation] [RUN ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from biloc_core.evaluate import training_passes
from biloc_core.geometry import quat_from_euler
from biloc_core.sim.generate import plan_drives
from biloc_core.sim.presets import get_sim_preset
from biloc_core.sim.world import build_world


def plan_poses(preset: str = "standard") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{drive: (t (K, 3) m, q (K, 4)) of base_link} at each recorded sweep's start, from the plans (z = 0, level)."""
    out = {}
    for p in plan_drives(build_world(0), get_sim_preset(preset), 0):
        tr, s = p.trajectory, p.sweep_starts
        t = np.stack([np.interp(s, tr.t, tr.xy[:, 0]), np.interp(s, tr.t, tr.xy[:, 1]), np.zeros(len(s))], 1)
        yaw = np.interp(s, tr.t, tr.yaw)
        out[p.name] = (t, quat_from_euler(np.zeros_like(yaw), np.zeros_like(yaw), yaw))
    return out


BINS = (("0 (novel)", 0, 0), ("1", 1, 1), ("2", 2, 2), ("3-4", 3, 4))


def passes_and_errors(pred: Path, refs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, ...]:
    """(passes (F,), model error (F,) m, Scan Context error (F,) m) of one stored predictions file."""
    d = np.load(pred)
    k = training_passes(d["t_gt"], d["q_gt"], refs)
    err = np.linalg.norm(d["t_hyp"][:, 0] - d["t_gt"], axis=1)
    sc = np.linalg.norm(d["extra_t_retrieval"] - d["t_gt"], axis=1)
    return k, err, sc


def binned(err: np.ndarray, k: np.ndarray) -> list[float]:
    """Mean of ``err`` over the frames of every :data:`BINS` pass range."""
    return [float(err[(k >= lo) & (k <= hi)].mean()) for _, lo, hi in BINS]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, help="a results folder (eval/<split>/<run>/predictions/*.npz)")
    ap.add_argument("--split", default="test", choices=("test", "validation"))
    ap.add_argument("runs", nargs="*")
    args = ap.parse_args()
    poses = plan_poses()
    refs = [v for k, v in poses.items() if k.startswith("train_")]
    base = args.results / "eval" / args.split
    runs = args.runs or sorted(p.name for p in base.iterdir() if (p / "predictions").is_dir())
    print(f"mean position error (m), (frames; Scan Context), by training passes, {args.split} drives")
    pooled: dict[str, list[list[float]]] = {}
    for run in runs:
        errs, ks = [], []
        for f in sorted((base / run / "predictions").glob("*.npz")):
            k, err, sc = passes_and_errors(f, refs)
            cells = [
                f"{n}: {err[k == n].mean():6.1f} ({(k == n).sum():3d}; SC {sc[k == n].mean():5.1f})"
                for n in range(len(refs) + 1)
                if (k == n).any()
            ]
            print(f"{run:22s} {f.stem}: " + " | ".join(cells))
            errs.append(err)
            ks.append(k)
        method = run.rsplit("_s", 1)[0] if run.rsplit("_s", 1)[-1].isdigit() else run
        pooled.setdefault(method, []).append(binned(np.concatenate(errs), np.concatenate(ks)))
    # Scan Context and the frame counts depend on the frames only: the same in every run's predictions
    first = [passes_and_errors(f, refs) for f in sorted((base / runs[0] / "predictions").glob("*.npz"))]
    k_all = np.concatenate([k for k, _, _ in first])
    pooled["Scan Context"] = [binned(np.concatenate([sc for _, _, sc in first]), k_all)]
    counts = [int(((k_all >= lo) & (k_all <= hi)).sum()) for _, lo, hi in BINS]
    print("\nall drives pooled; over seeds mean +- sample std")
    print("| method | seeds | " + " | ".join(f"{b} ({n})" for (b, _, _), n in zip(BINS, counts, strict=True)) + " |")
    print("|---|---|" + "---|" * len(BINS))
    for method, rows in pooled.items():
        a = np.array(rows)
        cells = [
            f"{m:.1f}" + (f" +- {sd:.1f}" if len(a) > 1 else "")
            for m, sd in zip(a.mean(0), a.std(0, ddof=1) if len(a) > 1 else a[0], strict=True)
        ]
        print(f"| {method} | {len(a)} | " + " | ".join(f"{c} m" for c in cells) + " |")


if __name__ == "__main__":
    main()
