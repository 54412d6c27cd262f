"""Rotations, batched over leading axes: unit quaternions (scalar first, eq. 2.7 and 2.9),
rotation matrices, z-y-x Euler angles, the hat and vee maps of SO(3)."""

from __future__ import annotations

import numpy as np


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) from body to inertial frame of unit quaternions q (..., 4), eq. 2.7."""
    e0, e1, e2, e3 = np.moveaxis(np.asarray(q, float), -1, 0)
    R = np.empty(np.shape(q)[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (e2 * e2 + e3 * e3)
    R[..., 0, 1] = 2 * (e1 * e2 - e3 * e0)
    R[..., 0, 2] = 2 * (e1 * e3 + e2 * e0)
    R[..., 1, 0] = 2 * (e1 * e2 + e3 * e0)
    R[..., 1, 1] = 1 - 2 * (e1 * e1 + e3 * e3)
    R[..., 1, 2] = 2 * (e2 * e3 - e1 * e0)
    R[..., 2, 0] = 2 * (e1 * e3 - e2 * e0)
    R[..., 2, 1] = 2 * (e2 * e3 + e1 * e0)
    R[..., 2, 2] = 1 - 2 * (e1 * e1 + e2 * e2)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4), scalar first and >= 0, of rotation matrices (..., 3, 3)
    (Shepperd's method: the largest of the four candidates, so it is well conditioned)."""
    R = np.asarray(R, float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    cand = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    s = np.sqrt(np.maximum(1 + 2 * np.take_along_axis(cand, k[..., None], -1)[..., 0] - tr, 1e-300))
    w = [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]]
    p = [R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]]
    cases = [np.stack([s / 2, w[0] / (2 * s), w[1] / (2 * s), w[2] / (2 * s)], -1),
             np.stack([w[0] / (2 * s), s / 2, p[0] / (2 * s), p[1] / (2 * s)], -1),
             np.stack([w[1] / (2 * s), p[0] / (2 * s), s / 2, p[2] / (2 * s)], -1),
             np.stack([w[2] / (2 * s), p[1] / (2 * s), p[2] / (2 * s), s / 2], -1)]
    for i, c in enumerate(cases):
        q = np.where((k == i)[..., None], c, q)
    q *= np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_rate(q: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """q_dot = T_q(q) omega (eq. 2.9) for body rates omega (..., 3)."""
    e0, e1, e2, e3 = np.moveaxis(q, -1, 0)
    p, qq, r = np.moveaxis(omega, -1, 0)
    return 0.5 * np.stack([-e1 * p - e2 * qq - e3 * r,
                           e0 * p - e3 * qq + e2 * r,
                           e3 * p + e0 * qq - e1 * r,
                           -e2 * p + e1 * qq + e0 * r], axis=-1)


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in rad of unit quaternions (..., 4); roll is eq. 2.31."""
    e0, e1, e2, e3 = np.moveaxis(np.asarray(q, float), -1, 0)
    roll = np.arctan2(2 * (e2 * e3 + e1 * e0), 1 - 2 * (e1 * e1 + e2 * e2))
    pitch = np.arcsin(np.clip(2 * (e0 * e2 - e1 * e3), -1.0, 1.0))
    yaw = np.arctan2(2 * (e1 * e2 + e3 * e0), 1 - 2 * (e2 * e2 + e3 * e3))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_euler(roll, pitch, yaw) -> np.ndarray:
    """Unit quaternion of z-y-x Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll), eq. 2.6)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (..., 3, 3) with hat(a) b = a x b."""
    w = np.asarray(w, float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def vee(S: np.ndarray) -> np.ndarray:
    """The inverse of hat (the vee map of SO(3))."""
    return np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)
