"""Plots of evaluation results (matplotlib, Agg): trajectories like BiLoc Fig. 4/5 and the error CDF.

Helpers of the CLI layer (``biloc evaluate`` and the experiment scripts); they read :class:`Predictions` only, so
plots can be rebuilt from stored predictions without the model.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from biloc_core.evaluate import Predictions
from biloc_core.geometry import pose_errors as errors


def trajectory_plot(p: Predictions, path: str | os.PathLike, title: str | None = None) -> None:
    """Ground truth black, K=1 estimate red, a star at the first frame; mean errors in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    te, re = errors(p.t_pred, p.q_pred, p.t_gt, p.q_gt)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(p.t_gt[:, 0], p.t_gt[:, 1], "-", color="black", lw=1.5, label="ground truth")
    ax.scatter(p.t_pred[:, 0], p.t_pred[:, 1], s=4, color="red", label="prediction")
    ax.plot(p.t_gt[0, 0], p.t_gt[0, 1], marker="*", color="gold", markeredgecolor="black", markersize=16)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title or p.name}\nmean {te.mean():.2f} m / {re.mean():.2f} deg")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def error_cdf_plot(preds: Sequence[Predictions], path: str | os.PathLike) -> None:
    """Cumulative distribution of position and orientation errors (K=1), one curve per sequence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for p in preds:
        te, re = errors(p.t_pred, p.q_pred, p.t_gt, p.q_gt)
        y = np.arange(1, te.size + 1) / te.size
        a1.plot(np.sort(te), y, label=p.name)
        a2.plot(np.sort(re), y, label=p.name)
        for key, ax in (("retrieval", a1), ("meanpose", a1)):
            if f"t_{key}" in p.extra and len(preds) == 1:
                tb, _ = errors(p.extra[f"t_{key}"], p.extra[f"q_{key}"], p.t_gt, p.q_gt)
                ax.plot(np.sort(tb), y, "--", label=f"{p.name} ({key})")
    a1.set_xlabel("position error (m)")
    a2.set_xlabel("orientation error (deg)")
    for ax in (a1, a2):
        ax.set_ylabel("fraction of frames")
        ax.set_xscale("symlog", linthresh=1.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
