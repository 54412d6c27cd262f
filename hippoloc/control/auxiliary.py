"""The auxiliary surge-speed and roll laws of path following (thesis eqs. 2.29-2.31), shared by
RHSC and the ALOS baseline and embedded in RHSC's prediction model (eq. 2.32).

Surge: u1 = d_u(u_des) u_des + (m + m_A) k_u (u_des - u): eq. 2.29's P law plus the model's
damping at the prescribed speed as feed-forward, so the speed settles at u_des instead of
short of it. Roll: u2 = -J_x (k_phi phi + k_p p) (eq. 2.30; signs so that positive gains damp).
Pitch and yaw rate damping, -J k_qr (q, r), is added to the path follower's torques, as the
autopilots' rate loops do: the HippoCampus' own rotational damping is so small that without it
a corkscrew around a steep segment (yaw rate 4-6 rad/s) is a local minimum of RHSC's cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..vehicle.dynamics import QUAT, RATE, VEL
from ..vehicle.params import VehicleParams


@dataclass(frozen=True)
class AuxiliaryGains:
    k_u: float = 2.0           # 1/s: surge speed error
    k_phi: float = 100.0       # rad/s^2 per rad
    k_p: float = 20.0          # rad/s^2 per rad/s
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

    def rate_damping(self, x: np.ndarray) -> np.ndarray:
        """(u3, u4) added to the path follower's torques (..., 2): -J k_qr (q, r)."""
        return -self.J_yz * self.g.k_qr * x[..., RATE][..., 1:]

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u1, u2) for states x (..., 13)."""
        q = x[..., QUAT]
        e0, e1, e2, e3 = np.moveaxis(q, -1, 0)
        roll = np.arctan2(2 * (e2 * e3 + e1 * e0), 1 - 2 * (e1 * e1 + e2 * e2))    # eq. 2.31
        u1 = self.feed_forward_n + self.m_surge * self.g.k_u * (self.u_des - x[..., VEL][..., 0])
        u2 = -self.J_x * (self.g.k_phi * roll + self.g.k_p * x[..., RATE][..., 0])
        return u1, u2
