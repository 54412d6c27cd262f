"""The auxiliary surge-speed and roll laws of path following (thesis eqs. 2.29-2.31), shared by
RHSC and the ALOS baseline and embedded in RHSC's prediction model (eq. 2.32).

Surge: u1 = d_u(u_des) u_des + (m + m_A) k_u (u_des - u): eq. 2.29's P law plus the model's
damping at the prescribed speed as feed-forward, so the speed settles at u_des instead of
short of it. Roll: u2 = -J_x (k_phi phi + k_p phi_dot) (eq. 2.30; signs so that positive gains damp).
Pitch and yaw rate damping, -J k_qr (q, r), is added to the path follower's torques, as the
autopilots' rate loops do: the HippoCampus' own rotational damping is so small that without it
a corkscrew around a steep segment (yaw rate 4-6 rad/s) is a local minimum of RHSC's cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..vehicle.params import VehicleParams


@dataclass(frozen=True)
class AuxiliaryGains:
    k_u: float = 2.0           # 1/s: surge speed error
    k_phi: float = 16.0        # rad/s^2 per rad
    k_p: float = 8.0         # rad/s^2 per rad/s
    k_qr: float = 3.0          # rad/s^2 per rad/s: pitch and yaw rate damping


class SurgeRollLaws:
    def __init__(self, params: VehicleParams, u_des: float, gains: AuxiliaryGains = AuxiliaryGains()):
        self.u_des = float(u_des)
        self.g = gains
        self.m_surge = params.mass_kg + params.added_mass_translation_kg[0]
        self.J_x = params.inertia_kg_m2[0] + params.added_mass_rotation_kg_m2[0]
        self.J_yz = np.asarray(params.inertia_kg_m2[1:]) + np.asarray(params.added_mass_rotation_kg_m2[1:])
        d_l, d_q = params.damping_linear_translation[0], params.damping_quadratic_translation[0]
        self.feed_forward_n = (d_l + d_q * abs(self.u_des)) * self.u_des
        self.packed = np.array([self.u_des, self.feed_forward_n, self.m_surge, gains.k_u, self.J_x,
                                gains.k_phi, gains.k_p, self.J_yz[0], self.J_yz[1], gains.k_qr])

    def inputs(self, x: np.ndarray) -> np.ndarray:
        """(u1, u2, u3 damping, u4 damping) (..., 4) for states x (..., 13)."""
        x = np.asarray(x, float)
        x2 = np.ascontiguousarray(x.reshape(-1, x.shape[-1]))
        out = np.empty((x2.shape[0], 4))
        aux_batch(x2, self.packed, out)
        return out.reshape(x.shape[:-1] + (4,))

    def rate_damping(self, x: np.ndarray) -> np.ndarray:
        """(u3, u4) added to the path follower's torques (..., 2): -J k_qr (q, r)."""
        return self.inputs(x)[..., 2:]

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u1, u2) for states x (..., 13)."""
        u = self.inputs(x)
        return u[..., 0], u[..., 1]


@njit(cache=True)
def aux_one(x, A, out):
    """The laws for one state x (13,) with packed gains A (SurgeRollLaws.packed) into out (4,)."""
    e0, e1, e2, e3 = x[3], x[4], x[5], x[6]
    roll = np.arctan2(2 * (e2 * e3 + e1 * e0), 1 - 2 * (e1 * e1 + e2 * e2))    # eq. 2.31
    sp = 2 * (e0 * e2 - e1 * e3)
    pitch = np.arcsin(min(max(sp, -1.0), 1.0))
    p, q, r = x[10], x[11], x[12]
    # phi_dot from the body rates (eq. 2.8): at a steep pitch the yaw rate turns the Euler
    # roll as much as p does, so damping p alone lets roll run away
    roll_rate = p + (q * np.sin(roll) + r * np.cos(roll)) * np.tan(min(max(pitch, -1.4), 1.4))
    out[0] = A[1] + A[2] * A[3] * (A[0] - x[7])
    out[1] = -A[4] * (A[5] * roll + A[6] * roll_rate)
    out[2] = -A[7] * A[9] * q
    out[3] = -A[8] * A[9] * r


@njit(cache=True)
def aux_batch(x, A, out):
    for k in range(x.shape[0]):
        aux_one(x[k], A, out[k])
