"""Geometric tracking on SO(3) (thesis eqs. 2.20-2.24, after Lee et al. and Mellinger).

Thrust (eq. 2.23): the force the trajectory needs, c_des = -k_r e_r - k_v e_v + (m + m_A)
r_ddot_des + d_v r_dot_des, projected on the body x axis. The desired attitude puts the body
x axis along c_des (eq. 2.14 with the feedback included, as in Lee et al.: the thrust acts only
along x, so lateral errors are corrected by turning) rolled to phi_des; in trajectory mode its
angular velocity is the flatness feed-forward (eq. 2.17), in waypoint mode zero.
Torques (eq. 2.24): M_r (-k_R e_R - k_w e_w) plus the Coriolis and damping terms of the model
cancelled; the gains are per unit inertia (rad/s^2 per rad and per rad/s), so one set fits
vehicles of different size. The added-mass cross term needs body velocity; with
``use_velocity_coupling = False`` it is left out, as the thesis advises without a reliable
velocity.

The thesis' e_v term is absent (it has only k_r e_r); hippoloc adds k_v e_v because the
localizer's constant-velocity model gives a velocity, and with k_v = 0 the thesis' law remains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..vehicle.attitude import quat_to_rot, vee
from ..vehicle.dynamics import POS, QUAT, RATE, VEL
from ..vehicle.params import VehicleParams
from .flatness import FlatModel, Flatness, attitude_from_force


@dataclass(frozen=True)
class GeometricGains:
    k_r: float = 6.0          # N per m of position error (per kg of m + m_A: scaled below)
    k_v: float = 4.0          # N per m/s
    k_R: tuple = (60.0, 40.0, 40.0)       # rad/s^2 per rad
    k_w: tuple = (12.0, 10.0, 10.0)       # rad/s^2 per rad/s
    max_position_error_m: float = 1.0     # waypoint mode: a far waypoint is approached at this pull
    use_velocity_coupling: bool = True


class GeometricController:
    def __init__(self, params: VehicleParams, gains: GeometricGains = GeometricGains()):
        self.params = params
        self.gains = gains
        self.model = FlatModel(params)
        self.flatness = Flatness(params)

    def attitude_torque(self, x: np.ndarray, R_des: np.ndarray, w_des: np.ndarray) -> np.ndarray:
        """u_{2:4} of eq. 2.24 for states x (..., 13) and desired attitude/body rates."""
        g = self.gains
        R = quat_to_rot(x[..., QUAT])
        w = x[..., RATE]
        Rt = np.swapaxes(R, -1, -2)
        e_R = 0.5 * vee(np.swapaxes(R_des, -1, -2) @ R - Rt @ R_des)          # eq. 2.21
        w_des_body = np.einsum("...ij,...j->...i", Rt @ R_des, w_des)
        e_w = w - w_des_body                                                   # eq. 2.22
        v = x[..., VEL] if g.use_velocity_coupling else np.zeros_like(w)
        ff = self.model.rotational_torque(v, w, np.zeros_like(w))            # cancels C and D
        return self.model.J * (-np.asarray(g.k_R) * e_R - np.asarray(g.k_w) * e_w) + ff

    def command(self, x: np.ndarray, r_des, rd_des, rdd_des, roll_des=0.0, w_des=None,
                velocity=None) -> np.ndarray:
        """u = (u1, u2, u3, u4) for the state x (13,); ``velocity`` is the tank-frame velocity
        estimate (default: from the state). Without ``w_des``: waypoint mode (zero)."""
        g = self.gains
        R = quat_to_rot(x[QUAT])
        vel = R @ x[VEL] if velocity is None else np.asarray(velocity, float)
        e_r = x[POS] - np.asarray(r_des, float)                                 # eq. 2.20
        n = np.linalg.norm(e_r)
        if n > g.max_position_error_m:
            e_r = e_r * (g.max_position_error_m / n)
        e_v = vel - np.asarray(rd_des, float)
        c_des = (self.model.mass * (-g.k_r * e_r - g.k_v * e_v)
                 + self.model.force(np.asarray(rd_des, float), np.asarray(rdd_des, float)))
        u1 = float(c_des @ R[:, 0])                                            # eq. 2.23
        if np.linalg.norm(c_des) < 1e-6:
            c_des = R[:, 0]                     # nothing to push for: hold the heading
        R_des = attitude_from_force(c_des, np.asarray(roll_des, float))
        w_des = np.zeros(3) if w_des is None else np.asarray(w_des, float)
        return np.r_[u1, self.attitude_torque(x, R_des, w_des)]

    def waypoint(self, x: np.ndarray, wp, roll_des: float = 0.0, velocity=None) -> np.ndarray:
        """Waypoint mode: r_des = the waypoint, its derivatives and omega_des zero."""
        return self.command(x, wp, np.zeros(3), np.zeros(3), roll_des, None, velocity)
