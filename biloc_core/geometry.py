"""Rotations and rigid transforms in float64.

Conventions (one place for the whole project):
- Quaternions are Hamilton, scalar first: ``q = (w, x, y, z)``, arrays of shape (..., 4). ROS messages store
  (x, y, z, w); convert at the boundary with :func:`quat_from_xyzw` / :func:`quat_to_xyzw`.
- A pose is ``(t, q)``: translation (..., 3) in metres and rotation (..., 4), mapping points of the child frame into
  the parent frame: ``p_parent = R(q) p_child + t``.
- Homogeneous matrices are (..., 4, 4) float64.
- Euler angles: ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (intrinsic z-y'-x'', as NCLT and the Oxford SDK use), radians.
- log q (DiffLoc's rotation parameterisation): with q_w >= 0, ``log q = arccos(q_w) * q_v / |q_v|`` (3,), radians.
- A pose vector (what the models predict) is ``[t (3), log q (3)]``: :data:`POSE_DIM` values.
"""

from __future__ import annotations

import numpy as np

from biloc_core.errors import PoseError

_EPS = 1e-12
POSE_DIM = 6  # a pose vector [t (3) metres, log q (3) radians]


def as_f64(a: np.ndarray | list | tuple) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4); raises PoseError on a (near-)zero or non-finite quaternion."""
    q = as_f64(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-9):
        raise PoseError("quaternion must be finite and non-zero; found a zero-norm or non-finite quaternion")
    return q / n


def quat_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    q = as_f64(q_xyzw)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = as_f64(q)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = as_f64(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, broadcasting over leading dims."""
    a, b = as_f64(a), as_f64(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(m.shape[:-1] + (3, 3))


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0 (Shepperd's method, vectorised)."""
    m = as_f64(m)
    shape = m.shape[:-2]
    r = m.reshape(-1, 3, 3)
    tr = np.trace(r, axis1=1, axis2=2)
    diag = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    choice = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    # the four candidate quaternions, each numerically safe where its pivot is largest
    s0 = 2 * np.sqrt(np.maximum(1.0 + tr, 1e-300))
    s1 = 2 * np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 1e-300))
    s2 = 2 * np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], 1e-300))
    s3 = 2 * np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], 1e-300))
    d21, d02, d10 = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]
    a01, a02, a12 = r[:, 0, 1] + r[:, 1, 0], r[:, 0, 2] + r[:, 2, 0], r[:, 1, 2] + r[:, 2, 1]
    cands = np.stack(
        [
            np.stack([0.25 * s0, d21 / s0, d02 / s0, d10 / s0], axis=1),
            np.stack([d21 / s1, 0.25 * s1, a01 / s1, a02 / s1], axis=1),
            np.stack([d02 / s2, a01 / s2, 0.25 * s2, a12 / s2], axis=1),
            np.stack([d10 / s3, a02 / s3, a12 / s3, 0.25 * s3], axis=1),
        ],
        axis=1,
    )
    out = cands[np.arange(r.shape[0]), choice]
    out = canonical_quat(out / np.linalg.norm(out, axis=1, keepdims=True))
    return out.reshape(shape + (4,))


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Flip sign so that w >= 0 (q and -q are the same rotation)."""
    q = as_f64(q)
    return np.where(q[..., :1] < 0, -q, q)


def quat_from_euler(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians -> (..., 4)."""
    roll, pitch, yaw = as_f64(roll), as_f64(pitch), as_f64(yaw)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 3) (roll, pitch, yaw) in radians with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by q (..., 4)."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), as_f64(v))


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions q0, q1 (..., 4) at fractions s (...,) in [0, 1]."""
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    s = as_f64(s)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """DiffLoc's log q: (..., 4) -> (..., 3); q is first made w >= 0."""
    q = canonical_quat(quat_normalize(q))
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = np.arccos(np.clip(q[..., :1], -1.0, 1.0))
    return np.where(n > _EPS, ang * v / np.maximum(n, _EPS), 0.0)


def quat_exp(log_q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_log`: (..., 3) -> (..., 4) = (cos|l|, sin|l| l/|l|)."""
    log_q = as_f64(log_q)
    n = np.linalg.norm(log_q, axis=-1, keepdims=True)
    v = np.where(n > _EPS, np.sin(n) * log_q / np.maximum(n, _EPS), log_q)
    return quat_normalize(np.concatenate([np.cos(n), v], axis=-1))


def pose_to_matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    t = as_f64(t)
    m = np.zeros(t.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(q)
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def matrix_to_pose(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = as_f64(m)
    return m[..., :3, 3].copy(), quat_from_matrix(m[..., :3, :3])


def compose(t_a: np.ndarray, q_a: np.ndarray, t_b: np.ndarray, q_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a * b): first b then a, i.e. T_parent_grandchild = T_parent_child * T_child_grandchild."""
    return quat_rotate(q_a, t_b) + as_f64(t_a), quat_normalize(quat_mul(q_a, q_b))


def invert(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    qi = quat_conj(quat_normalize(q))
    return -quat_rotate(qi, t), qi


def transform_points(t: np.ndarray, q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """p' = R(q) p + t for points (N, 3)."""
    return as_f64(points) @ quat_to_matrix(q).T + as_f64(t)


def rotation_error_deg(q_pred: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    """Orientation error 2 arccos(|<q_pred, q_gt>|) in degrees, (...,)."""
    d = np.abs(np.sum(quat_normalize(q_pred) * quat_normalize(q_gt), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def translation_error_m(t_pred: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """3D position error |t_pred - t_gt| in metres, (...,)."""
    return np.linalg.norm(as_f64(t_pred) - as_f64(t_gt), axis=-1)


def pose_errors(
    t_hat: np.ndarray, q_hat: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(position error (...,) m, orientation error (...,) deg) of estimated poses against true ones."""
    return translation_error_m(t_hat, t_gt), rotation_error_deg(q_hat, q_gt)


def quat_mean(q: np.ndarray) -> np.ndarray:
    """Markley mean of unit quaternions along axis -2: (..., K, 4) -> (..., 4) with w >= 0 (sign-invariant)."""
    q = quat_normalize(q)
    m = np.einsum("...ki,...kj->...ij", q, q)
    _, vecs = np.linalg.eigh(m)
    out = vecs[..., :, -1]
    return np.where(out[..., :1] < 0, -out, out)


def rotvec_in_parent(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) rad of q q_ref^-1: the rotation taking ``q_ref`` to ``q`` about the PARENT frame's
    fixed axes (ROS's covariance convention for a pose's rotation: x, y, z, then rotation about fixed X, Y, Z)."""
    return 2.0 * quat_log(quat_mul(quat_normalize(q), quat_conj(quat_normalize(q_ref))))
