"""The demo's results: accuracy on covered / all frames, the node's latency, plots and the report (ROS-free).

``make demo`` (scripts/demo.py) records the installed node's ``/pose``, ``/pose_hypotheses`` and ``/diagnostics``
while a drive is replayed into it, scores them with ``biloc score`` and hands the score folder and the recording to
:func:`write_demo_results`, which writes ``results/demo/``:

- ``summary.json``: ``{"covered": A, "all": A, "latency_ms": {"p50", "p99"}, "model", "cpu"}`` with
  A = :func:`accuracy` (``frames``, ``median_position_m``, ``median_orientation_deg``, ``p90_position_m``,
  ``coverage_2sigma``); covered = the frames passed by >= :data:`COVERED_PASSES` training drives
  (:func:`biloc_core.evaluate.training_passes`);
- ``report.md``: those figures, the score's tables, the commands that produced them;
- ``trajectory.png``: truth, published poses and their 2-sigma ellipses over the district's street plan;
- ``error_cdf.png``: the published pose's error CDF beside the baselines'.

The same :func:`accuracy` scores ``biloc evaluate``'s K = 8 predictions for docs/demo-model.md.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.errors import BagError, TopicError
from biloc_core.evaluate import Predictions, write_json
from biloc_core.geometry import pose_errors
from biloc_core.platform_info import cpu_name

#: frames passed by at least this many training drives are "covered" (issue 21)
COVERED_PASSES = 4
#: a NEES at or below this lies inside the 2-sigma ellipsoid
TWO_SIGMA_NEES = 4.0
DIAGNOSTICS_TOPIC = "/diagnostics"


def accuracy(
    t_est: np.ndarray, q_est: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray, nees_t: np.ndarray | None = None
) -> dict[str, Any]:
    """Error figures of N estimates: position (m, 3D) and orientation (deg) medians, position p90, and the share of
    frames whose translation lies inside the stated 2-sigma ellipsoid (``nees_t`` (N,): the 3D translation NEES;
    None or all-NaN: ``coverage_2sigma`` is None).

    Args:
        t_est, t_gt: (N, 3) m; q_est, q_gt: (N, 4) (w, x, y, z).
    """
    n = int(np.asarray(t_est).shape[0])
    out: dict[str, Any] = {"frames": n}
    if n == 0:
        out.update(median_position_m=None, median_orientation_deg=None, p90_position_m=None, coverage_2sigma=None)
        return out
    te, re = pose_errors(t_est, q_est, t_gt, q_gt)
    out["median_position_m"] = float(np.median(te))
    out["median_orientation_deg"] = float(np.median(re))
    out["p90_position_m"] = float(np.percentile(te, 90))
    cov = None
    if nees_t is not None:
        v = np.asarray(nees_t, np.float64)
        v = v[np.isfinite(v)]
        cov = float(np.mean(v <= TWO_SIGMA_NEES)) if v.size else None
    out["coverage_2sigma"] = cov
    return out


def covered_and_all(
    passes: np.ndarray | None,
    t_est: np.ndarray,
    q_est: np.ndarray,
    t_gt: np.ndarray,
    q_gt: np.ndarray,
    nees_t: np.ndarray | None = None,
) -> dict[str, dict[str, Any]]:
    """``{"covered": accuracy of the frames with passes >= COVERED_PASSES, "all": accuracy of every frame}``.

    Raises:
        ValueError: ``passes`` is None (the scoring had no training bags, so nothing says which frames are covered).
    """
    if passes is None:
        raise ValueError("no training passes: score with the training bags to split covered frames")
    m = np.asarray(passes) >= COVERED_PASSES
    cov_m = None if nees_t is None else np.asarray(nees_t)[m]
    return {
        "covered": accuracy(t_est[m], q_est[m], t_gt[m], q_gt[m], cov_m),
        "all": accuracy(t_est, q_est, t_gt, q_gt, nees_t),
    }


def published(pred: Predictions) -> Predictions:
    """``biloc score``'s predictions with the published pose as hypothesis 0 (K = 1), baselines kept."""
    ex = pred.extra
    keep = {k: v for k, v in ex.items() if k.startswith(("t_meanpose", "q_meanpose", "t_retrieval", "q_retrieval"))}
    return Predictions(
        name=pred.name,
        frame=pred.frame,
        stamp_ns=pred.stamp_ns,
        t_gt=pred.t_gt,
        q_gt=pred.q_gt,
        t_hyp=ex["t_published"][:, None, :],
        q_hyp=ex["q_published"][:, None, :],
        extra=keep,
        seen=pred.seen,
        passes=pred.passes,
    )


# --- the node's latency from its recorded diagnostics -------------------------------------------------------------


def _number(text: str) -> float | None:
    try:
        v = float(str(text).split()[0])
    except (ValueError, IndexError):
        return None
    return v if math.isfinite(v) else None


def latency_from_diagnostics(bag: str | os.PathLike, topic: str = DIAGNOSTICS_TOPIC) -> dict[str, float | None]:
    """The node's receive-to-publish latency p50 / p99 (ms) from the last /diagnostics status that states them.

    A status counts when its key-value pairs hold keys naming latency with p50 and p99 (for example
    ``latency_p50_ms``, ``receive_to_publish_p99_ms``); values in seconds (a key ending ``_s``) are converted.

    Raises:
        TopicError: the bag has no ``topic``, or no status on it states the latency.
    """
    from biloc_core.bags.reader import iter_messages, open_bag, topics

    found: dict[str, float | None] | None = None
    with open_bag(bag) as reader:
        if topic not in {t.name for t in topics(reader)}:
            raise TopicError(f"{bag}: no {topic} recorded (topics {[t.name for t in topics(reader)]})")
        for _, _, msg in iter_messages(reader, topic, ("diagnostic_msgs/msg/DiagnosticArray",)):
            for status in msg.status:
                got = _latency_of(status.values)
                if got is not None:
                    found = got
    if found is None:
        raise TopicError(f"{bag}: no {topic} status states a receive-to-publish latency p50 / p99")
    return found


def _latency_of(values: Sequence[Any]) -> dict[str, float | None] | None:
    out: dict[str, float | None] = {}
    for kv in values:
        key = str(kv.key).lower()
        if "latency" not in key and "receive_to_publish" not in key:
            continue
        for q in ("p50", "p99"):
            if q in key:
                v = _number(kv.value)
                if v is not None and (key.endswith("_s") or key.endswith("(s)")):
                    v *= 1000.0
                out[q] = v
    return out if {"p50", "p99"} <= set(out) and out["p50"] is not None else None


# --- plots --------------------------------------------------------------------------------------------------------


def trajectory_plot(
    pred: Predictions,
    covariance: np.ndarray | None,
    path: str | os.PathLike,
    streets: Sequence[np.ndarray] = (),
    every: int = 10,
    title: str = "",
) -> None:
    """Truth (black), published poses (red dots) and their 2-sigma horizontal ellipses every ``every`` scans (blue),
    over the street centre lines ``streets`` ((K_e, 2) polylines, grey).

    Args:
        pred: the published pose as hypothesis 0 (:func:`published`). covariance: (N, 6, 6) ROS covariances or None.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(7, 7))
    for k, line in enumerate(streets):
        ax.plot(line[:, 0], line[:, 1], "-", color="0.8", lw=3.0, zorder=0, label="streets" if k == 0 else None)
    ax.plot(pred.t_gt[:, 0], pred.t_gt[:, 1], "-", color="black", lw=1.5, label="ground truth", zorder=2)
    ax.scatter(pred.t_pred[:, 0], pred.t_pred[:, 1], s=5, color="red", label="published pose", zorder=3)
    ax.plot(pred.t_gt[0, 0], pred.t_gt[0, 1], marker="*", color="gold", markeredgecolor="black", ms=14, zorder=4)
    if covariance is not None:
        first = True
        for i in range(0, len(pred.frame), max(1, every)):
            c = np.asarray(covariance[i, :2, :2], np.float64)
            if not np.all(np.isfinite(c)):
                continue
            vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
            if vals.min() <= 0:
                continue
            ang = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
            w, h = 2 * 2.0 * math.sqrt(vals[1]), 2 * 2.0 * math.sqrt(vals[0])  # full axes of the 2-sigma ellipse
            ax.add_patch(
                Ellipse(
                    (pred.t_pred[i, 0], pred.t_pred[i, 1]),
                    w,
                    h,
                    angle=ang,
                    fill=False,
                    color="tab:blue",
                    lw=1.0,
                    label=f"2-sigma (every {every} scans)" if first else None,
                    zorder=3,
                )
            )
            first = False
    lo = np.minimum(pred.t_gt[:, :2].min(0), pred.t_pred[:, :2].min(0)) - 20.0  # every estimate in view, the
    hi = np.maximum(pred.t_gt[:, :2].max(0), pred.t_pred[:, :2].max(0)) + 20.0  # far-off ones too
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    te, _ = pose_errors(pred.t_pred, pred.q_pred, pred.t_gt, pred.q_gt)
    ax.set_title(f"{title or pred.name}\nmedian {np.median(te):.2f} m over {len(te)} scans")
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- results/demo -------------------------------------------------------------------------------------------------


def demo_summary(score_dir: str | os.PathLike, recording: str | os.PathLike, model: str) -> dict[str, Any]:
    """summary.json's content from ``biloc score``'s folder (with training bags) and the node's recording.

    Raises:
        BagError: the score folder holds no predictions. TopicError: no latency in the recording.
    """
    pred = _score_predictions(score_dir)
    pub = published(pred)
    nees_t = pred.extra.get("nees_translation_3d")
    out: dict[str, Any] = covered_and_all(pred.passes, pub.t_pred, pub.q_pred, pub.t_gt, pub.q_gt, nees_t)
    out["latency_ms"] = latency_from_diagnostics(recording)
    out["model"] = model
    out["cpu"] = cpu_name()
    return out


def _score_predictions(score_dir: str | os.PathLike) -> Predictions:
    files = sorted(Path(score_dir, "predictions").glob("*.npz"))
    if len(files) != 1:
        raise BagError(f"{score_dir}: expected one predictions/<drive>.npz from biloc score; found {files}")
    return Predictions.load_npz(files[0])


def _fmt(v: Any, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def report_markdown(summary: dict[str, Any], score_md: str, commands: Sequence[tuple[str, float]]) -> str:
    """report.md: the headline figures, latency, the score's own tables and every command with its wall time."""
    md = ["# BiLoc-ROS demo: the installed localizer on the sim-town demo drive", ""]
    md.append(f"Model: `{summary['model']}`. CPU: {summary['cpu']}.")
    md.append("")
    md.append(
        "| frames | n | median position (m) | median orientation (deg) | p90 position (m) | in 2 sigma |\n"
        "|---|---|---|---|---|---|"
    )
    for key, title in (("covered", f"covered (>= {COVERED_PASSES} training passes)"), ("all", "all")):
        a = summary[key]
        md.append(
            f"| {title} | {a['frames']} | {_fmt(a['median_position_m'])} | {_fmt(a['median_orientation_deg'])} | "
            f"{_fmt(a['p90_position_m'])} | {_fmt(a['coverage_2sigma'], 3)} |"
        )
    md.append("")
    md.append(
        "Errors of the published pose (the K-hypothesis mean) against the drive's ground truth at each scan's stamp; "
        "'in 2 sigma' is the share of scans whose position error lies inside the published covariance's 2-sigma "
        "ellipsoid (0.739 for a calibrated 3D Gaussian)."
    )
    md.append("")
    lat = summary["latency_ms"]
    md.append(
        f"The node's receive-to-publish latency (its /diagnostics): p50 {_fmt(lat['p50'], 1)} ms, "
        f"p99 {_fmt(lat['p99'], 1)} ms."
    )
    md.append("")
    md.append("![trajectory](trajectory.png)")
    md.append("")
    md.append("![error CDF](error_cdf.png)")
    md.append("")
    md.append("## biloc score")
    md.append("")
    md.extend(line.replace("# ", "### ", 1) if line.startswith("# ") else line for line in score_md.splitlines())
    md.append("")
    md.append("## Commands")
    md.append("")
    md.append("| wall s | command |\n|---|---|")
    for cmd, seconds in commands:
        md.append(f"| {seconds:.1f} | `{cmd}` |")
    md.append("")
    return "\n".join(md) + "\n"


def write_demo_results(
    out_dir: str | os.PathLike,
    score_dir: str | os.PathLike,
    recording: str | os.PathLike,
    model: str,
    commands: Sequence[tuple[str, float]],
    world_seed: int = 0,
    every: int = 10,
) -> dict[str, Any]:
    """Write summary.json, report.md, trajectory.png and error_cdf.png into ``out_dir``; return the summary."""
    from biloc_core.cli.plots import error_cdf_plot
    from biloc_core.sim.world import street_plan

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = demo_summary(score_dir, recording, model)
    write_json(out / "summary.json", summary)
    pred = _score_predictions(score_dir)
    pub = published(pred)
    trajectory_plot(
        pub,
        pred.extra.get("covariance"),
        out / "trajectory.png",
        street_plan(world_seed).polylines,
        every,
        title=f"{pred.name}: the installed localizer's /pose",
    )
    error_cdf_plot([pub], out / "error_cdf.png")
    score_md = Path(score_dir, "results.md").read_text(encoding="utf-8")
    (out / "report.md").write_text(report_markdown(summary, score_md, commands), encoding="utf-8")
    return summary
