from __future__ import annotations

import numpy as np

from biloc_core.geometry import (
    compose,
    euler_from_quat,
    invert,
    quat_exp,
    quat_from_euler,
    quat_from_matrix,
    quat_log,
    quat_mul,
    quat_to_matrix,
    rotation_error_deg,
    slerp,
    transform_points,
)


def random_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_matrix_roundtrip_covers_every_pivot_branch() -> None:
    q = random_quats(500)
    # rotations by ~pi about each axis exercise the diagonal pivots of Shepperd's method
    q = np.concatenate([q, [[0.01, 1, 0, 0], [0.01, 0, 1, 0], [0.01, 0, 0, 1], [1, 0, 0, 0]]])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    back = quat_from_matrix(quat_to_matrix(q))
    assert (back[:, 0] >= 0).all()
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(back), quat_to_matrix(q), atol=1e-12)


def test_euler_convention_is_rz_ry_rx() -> None:
    roll, pitch, yaw = 0.3, -0.2, 1.1
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    q = quat_from_euler(roll, pitch, yaw)
    np.testing.assert_allclose(quat_to_matrix(q), rz @ ry @ rx, atol=1e-12)
    np.testing.assert_allclose(euler_from_quat(q), [roll, pitch, yaw], atol=1e-12)


def test_log_exp_slerp_compose_invert() -> None:
    q = random_quats(100, 1)
    np.testing.assert_allclose(rotation_error_deg(quat_exp(quat_log(q)), q), 0.0, atol=1e-5)
    # DiffLoc's log q: arccos(q_w) * q_v / |q_v| with q_w >= 0
    qz = quat_from_euler(0, 0, 0.5)
    np.testing.assert_allclose(quat_log(qz), [0, 0, 0.25], atol=1e-12)
    mid = slerp(quat_from_euler(0, 0, 0.0), quat_from_euler(0, 0, 1.0), np.array(0.25))
    assert rotation_error_deg(mid, quat_from_euler(0, 0, 0.25)) < 1e-9
    t, qa = np.array([1.0, 2.0, 3.0]), q[0]
    ti, qi = invert(t, qa)
    tc, qc = compose(t, qa, ti, qi)
    np.testing.assert_allclose(tc, 0.0, atol=1e-12)
    assert rotation_error_deg(qc, [1, 0, 0, 0]) < 1e-6
    p = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(
        transform_points([0, 0, 1.0], quat_from_euler(0, 0, np.pi / 2), p), [[0, 1, 1]], atol=1e-12
    )
    np.testing.assert_allclose(quat_mul(qa, [1, 0, 0, 0]), qa)
