"""Consistency of stated covariances: NEES e^T Sigma^-1 e, chi-square shares, and a block-wise calibration summary.

A covariance that describes its errors makes the normalised estimation error squared (NEES) of a d-dimensional block
follow chi-square(d): mean d, a share chi2_cdf(1, d) inside the 1-sigma ellipsoid (NEES <= 1) and chi2_cdf(4, d)
inside the 2-sigma one (3D: 0.199 / 0.739; 2D: 0.393 / 0.865; 6D: 0.014 / 0.323). Used by ``biloc evaluate``'s
calibration of the K-hypothesis covariance and by ``biloc score``'s calibration of recorded covariances; the error
vector and the covariance are in ROS's convention (:func:`biloc_core.inference.pose_error_vector`,
:func:`biloc_core.inference.hypothesis_stats`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: calibration blocks of the 6x6 covariance: name -> indices into (x, y, z, rot X, rot Y, rot Z)
BLOCKS: dict[str, tuple[int, ...]] = {
    "translation_3d": (0, 1, 2),
    "horizontal_xy": (0, 1),
    "rotation_3d": (3, 4, 5),
    "pose_6d": (0, 1, 2, 3, 4, 5),
}
BLOCK_TITLES = {
    "translation_3d": "translation (3D)",
    "horizontal_xy": "horizontal x, y (2D)",
    "rotation_3d": "rotation (3D)",
    "pose_6d": "pose (6D)",
}


def nees(err: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised estimation error squared e^T Sigma^-1 e of each row.

    Args:
        err: (N, d) errors; cov: (N, d, d) covariances in the same units (symmetrised here).
    Returns:
        (nees (N,) float64, NaN where invalid; valid (N,) bool: the covariance is finite and positive definite).
    """
    err = np.asarray(err, np.float64)
    cov = np.asarray(cov, np.float64)
    n, d = err.shape
    sym = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    finite = np.isfinite(sym).all(axis=(1, 2)) & np.isfinite(err).all(axis=1)
    safe = np.where(finite[:, None, None], sym, np.eye(d))
    eig = np.linalg.eigvalsh(safe)
    valid = finite & (eig[:, 0] > 1e-12 * np.maximum(eig[:, -1], 0.0)) & (eig[:, -1] > 0.0)
    out = np.full(n, np.nan)
    if valid.any():
        sol = np.linalg.solve(safe[valid], err[valid][..., None])[..., 0]
        out[valid] = np.einsum("ni,ni->n", err[valid], sol)
    return out, valid


def chi2_cdf(x: float, dof: int) -> float:
    """Chi-square CDF P(X <= x) for an integer number of degrees of freedom (closed forms of the regularised lower
    incomplete gamma function: a finite Poisson sum for even dof, erf plus a finite sum for odd dof)."""
    if dof < 1:
        raise ValueError(f"degrees of freedom must be >= 1; found {dof}")
    if x <= 0:
        return 0.0
    h = x / 2.0
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return 1.0 - math.exp(-h) * total
    # odd: erf(sqrt(x/2)) - sqrt(2x/pi) e^{-x/2} sum_{i=0}^{(dof-3)/2} x^i / (1 * 3 * ... * (2i + 1))
    term, total = 1.0, 0.0
    for i in range((dof - 1) // 2):
        term = 1.0 if i == 0 else term * x / (2 * i + 1)
        total += term
    return math.erf(math.sqrt(h)) - math.sqrt(2.0 * x / math.pi) * math.exp(-h) * total


def covariance_calibration(err: np.ndarray, cov: np.ndarray) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Calibration of recorded covariances against the errors they should describe.

    Args:
        err: (N, 6) error vectors (:func:`biloc_core.inference.pose_error_vector`); cov: (N, 6, 6) ROS covariances
            (NaN rows where an estimate had none).
    Returns:
        (summary, per-row NEES): summary[block] for each of :data:`BLOCKS` holds ``dof``, ``n`` (rows with a valid
        block), ``without_covariance`` (rows without), ``mean_nees``, ``median_nees``, ``share_1sigma``,
        ``share_2sigma`` and their chi-square expectations ``expected_*``; summary also has ``mean_std_t_m``
        (mean sqrt(trace Sigma_t)) and ``mean_std_r_deg``. per-row: block -> (N,) NEES, NaN where invalid.
    """
    err = np.asarray(err, np.float64)
    cov = np.asarray(cov, np.float64)
    summary: dict[str, Any] = {}
    per_row: dict[str, np.ndarray] = {}
    for name, idx in BLOCKS.items():
        ix = np.asarray(idx)
        values, valid = nees(err[:, ix], cov[:, ix[:, None], ix[None, :]])
        per_row[name] = values
        v = values[valid]
        d = len(idx)
        summary[name] = {
            "dof": d,
            "n": int(valid.sum()),
            "without_covariance": int((~valid).sum()),
            "mean_nees": float(np.mean(v)) if v.size else math.nan,
            "median_nees": float(np.median(v)) if v.size else math.nan,
            "share_1sigma": float(np.mean(v <= 1.0)) if v.size else math.nan,
            "share_2sigma": float(np.mean(v <= 4.0)) if v.size else math.nan,
            "expected_mean_nees": float(d),
            "expected_share_1sigma": chi2_cdf(1.0, d),
            "expected_share_2sigma": chi2_cdf(4.0, d),
        }
    for key, block, idx, scale in (
        ("mean_std_t_m", "translation_3d", [0, 1, 2], 1.0),
        ("mean_std_r_deg", "rotation_3d", [3, 4, 5], math.degrees(1.0)),
    ):
        ok = ~np.isnan(per_row[block])
        tr = np.trace(cov[ok][:, idx][:, :, idx], axis1=1, axis2=2)
        summary[key] = float(np.mean(np.sqrt(tr)) * scale) if tr.size else math.nan
    return summary, per_row
