"""The K pose hypotheses of one scan -> one pose and its 6x6 covariance: the one place this math lives.

Convention (ROS's PoseWithCovariance): the covariance is over (x, y, z, then the rotation about the PARENT frame's
fixed X, Y, Z axes), row-major 6x6, translations in m^2 and rotations in rad^2. A hypothesis' rotation deviation is
the rotation vector of q_i q_mean^-1 (:func:`biloc_core.geometry.rotvec_in_parent`); the mean is the mean
translation and the Markley quaternion mean.

The covariance is the hypotheses' sample covariance (ddof 1) plus a floor on its diagonal: ``FLOOR_M2`` on x, y, z and
``FLOOR_RAD2`` on the rotations, so that it is never singular (EKFs such as robot_localization reject zero
variances) and K = 1 gives exactly the floor.
"""

from __future__ import annotations

import numpy as np

from biloc_core.errors import ConfigError
from biloc_core.geometry import quat_mean, quat_normalize, rotvec_in_parent

FLOOR_M2 = 1.0e-3  # (~3 cm)^2 on each translation variance
FLOOR_RAD2 = 1.0e-5  # (~0.18 deg)^2 on each rotation variance
FLOOR = np.diag([FLOOR_M2] * 3 + [FLOOR_RAD2] * 3)


def hypothesis_deviations(t_hyp: np.ndarray, q_hyp: np.ndarray, t_mean: np.ndarray, q_mean: np.ndarray) -> np.ndarray:
    """(..., K, 6) deviations of hypotheses (..., K, 3) / (..., K, 4) from a pose (..., 3) / (..., 4): [dt (m), dr
    (rad, parent-frame rotation vector)]."""
    dt = np.asarray(t_hyp, np.float64) - np.asarray(t_mean, np.float64)[..., None, :]
    dr = rotvec_in_parent(q_hyp, np.asarray(q_mean, np.float64)[..., None, :])
    return np.concatenate([dt, dr], axis=-1)


def hypothesis_stats(t_hyp: np.ndarray, q_hyp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean pose and covariance of K hypotheses.

    Args:
        t_hyp: (..., K, 3) translations (m, float64); q_hyp: (..., K, 4) unit quaternions (w, x, y, z).
    Returns:
        t (..., 3), q (..., 4) with w >= 0, covariance (..., 6, 6) in ROS's convention (module docstring).
    """
    t_hyp = np.asarray(t_hyp, np.float64)
    q_hyp = quat_normalize(np.asarray(q_hyp, np.float64))
    if t_hyp.ndim < 2 or t_hyp.shape[-1] != 3 or q_hyp.shape[:-1] != t_hyp.shape[:-1] or q_hyp.shape[-1] != 4:
        raise ConfigError(f"hypotheses must be (..., K, 3) and (..., K, 4); found {t_hyp.shape}, {q_hyp.shape}")
    k = t_hyp.shape[-2]
    if k < 1:
        raise ConfigError("hypothesis_stats needs at least one hypothesis")
    t_mean = t_hyp.mean(axis=-2)
    q_m = quat_mean(q_hyp)
    dev = hypothesis_deviations(t_hyp, q_hyp, t_mean, q_m)
    cov = np.einsum("...ki,...kj->...ij", dev, dev) / max(k - 1, 1)
    return t_mean, q_m, cov + FLOOR


def spread_m(t_hyp: np.ndarray) -> np.ndarray:
    """RMS distance (m) of hypotheses (..., K, 3) from their mean, (...,): 0 for K = 1."""
    t_hyp = np.asarray(t_hyp, np.float64)
    d = t_hyp - t_hyp.mean(axis=-2, keepdims=True)
    return np.sqrt((d**2).sum(-1).mean(-1))


def pose_error_vector(t_est: np.ndarray, q_est: np.ndarray, t_true: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """(..., 6) error of a true pose seen from an estimate, in the covariance's convention: [t_true - t_est (m),
    rotation vector of q_true q_est^-1 (rad, parent frame)]."""
    dt = np.asarray(t_true, np.float64) - np.asarray(t_est, np.float64)
    return np.concatenate([dt, rotvec_in_parent(q_true, q_est)], axis=-1)
