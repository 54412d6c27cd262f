"""Differential flatness of the vehicle (thesis eqs. 2.11-2.19): from the flat outputs
(position r(t), roll phi(t)) and their derivatives to the full state and the four inputs.

Flatness holds under the thesis' assumptions: translational added mass and damping isotropic
(M_A = m_A I, D_v = d_v I) and the added-mass cross coupling left out of eq. 2.3. hippoloc
takes the surge figures (the axis the thrust acts along) for m_A and d_v; damping may be
quadratic, d_v(|r_dot|) = d_lin + d_quad |r_dot|, which keeps c = (m + m_A) r_ddot +
d_v r_dot parallel to the body x axis (eq. 2.14). Angular velocity and acceleration
(eqs. 2.17, 2.19) are taken in the body frame, omega = (R^T R_dot)^vee, by central differences
of R(t) (step ``h``), which needs the trajectory only at t +- h, t +- 2h.
"""

from __future__ import annotations

import numpy as np

from ..vehicle.attitude import rot_to_quat, vee
from ..vehicle.dynamics import POS, QUAT, RATE, STATE_SIZE, VEL
from ..vehicle.params import VehicleParams
from .trajectories import Trajectory


class FlatModel:
    """The isotropic translational model of eq. 2.13: (m + m_A) r_ddot + d_v(r_dot) r_dot = u1 e_x."""

    def __init__(self, params: VehicleParams):
        self.params = params
        self.mass = params.mass_kg + params.added_mass_translation_kg[0]
        self.d_lin = params.damping_linear_translation[0]
        self.d_quad = params.damping_quadratic_translation[0]
        self.J = np.asarray(params.inertia_kg_m2) + np.asarray(params.added_mass_rotation_kg_m2)
        self.A_t = np.asarray(params.added_mass_translation_kg)
        self.A_r = np.asarray(params.added_mass_rotation_kg_m2)
        self.J_rb = np.asarray(params.inertia_kg_m2)
        self.dl_r = np.asarray(params.damping_linear_rotation)
        self.dq_r = np.asarray(params.damping_quadratic_rotation)

    def force(self, rd: np.ndarray, rdd: np.ndarray) -> np.ndarray:
        """c = (m + m_A) r_ddot + d_v(|r_dot|) r_dot (..., 3): the force the thrust must give."""
        speed = np.linalg.norm(rd, axis=-1, keepdims=True)
        return self.mass * rdd + (self.d_lin + self.d_quad * speed) * rd

    def rotational_torque(self, v, w, w_dot) -> np.ndarray:
        """u_{2:4} from eq. 2.4 solved for the torques, with the full Coriolis terms of
        vehicle/dynamics.py."""
        tau = (self.J * w_dot + np.cross(w, self.J_rb * w) + (self.dl_r + self.dq_r * np.abs(w)) * w)
        if self.params.added_mass_coriolis:
            tau = tau + np.cross(v, self.A_t * v) + np.cross(w, self.A_r * w)
        return tau


def attitude_from_force(c: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) whose x axis is c / |c| (eq. 2.14), rolled by ``roll`` about it from the
    frame whose y axis is horizontal (eq. 2.15)."""
    ex = c / np.linalg.norm(c, axis=-1, keepdims=True)
    horiz = np.stack([-ex[..., 1], ex[..., 0], np.zeros(ex.shape[:-1])], -1)
    n = np.linalg.norm(horiz, axis=-1, keepdims=True)
    # straight up or down: any horizontal y axis will do; take the tank's y
    horiz = np.where(n > 1e-9, horiz / np.maximum(n, 1e-300), np.array([0.0, 1.0, 0.0]))
    ez0 = np.cross(ex, horiz)
    cr, sr = np.cos(roll)[..., None], np.sin(roll)[..., None]
    ey = cr * horiz + sr * ez0
    ez = np.cross(ex, ey)
    return np.stack([ex, ey, ez], axis=-1)


class Flatness:
    def __init__(self, params: VehicleParams, h_s: float = 1e-3):
        self.model = FlatModel(params)
        self.h = h_s

    def rotation(self, traj: Trajectory, t) -> np.ndarray:
        r, phi = traj.derivatives(t)
        return attitude_from_force(self.model.force(r[1], r[2]), phi[0])

    def body_rates(self, traj: Trajectory, t) -> tuple[np.ndarray, np.ndarray]:
        """omega and omega_dot (..., 3) in the body frame at times t (eqs. 2.17, 2.19)."""
        t = np.asarray(t, float)
        h = self.h
        Rs = [self.rotation(traj, t + k * h) for k in (-2, -1, 0, 1, 2)]

        def omega(i):          # (R^T R_dot)^vee at the i-th sample, central difference
            Rdot = (Rs[i + 1] - Rs[i - 1]) / (2 * h)
            return vee(np.swapaxes(Rs[i], -1, -2) @ Rdot)

        w_m, w_0, w_p = omega(1), omega(2), omega(3)
        return w_0, (w_p - w_m) / (2 * h)

    def state(self, traj: Trajectory, t) -> np.ndarray:
        """The full state xi (..., 13) on the trajectory at t (eq. 2.16 for v)."""
        r, phi = traj.derivatives(t)
        R = attitude_from_force(self.model.force(r[1], r[2]), phi[0])
        w, _ = self.body_rates(traj, t)
        x = np.zeros(np.shape(r[0])[:-1] + (STATE_SIZE,))
        x[..., POS] = r[0]
        x[..., QUAT] = rot_to_quat(R)
        x[..., VEL] = np.einsum("...ji,...j->...i", R, r[1])
        x[..., RATE] = w
        return x

    def inputs(self, traj: Trajectory, t) -> np.ndarray:
        """u = (u1, u2, u3, u4) (..., 4): thrust from eq. 2.18 (signed along the body x axis),
        torques from eq. 2.4 with omega_dot from eq. 2.19."""
        r, phi = traj.derivatives(t)
        c = self.model.force(r[1], r[2])
        R = attitude_from_force(c, phi[0])
        v = np.einsum("...ji,...j->...i", R, r[1])
        w, w_dot = self.body_rates(traj, t)
        u1 = np.linalg.norm(c, axis=-1)
        return np.concatenate([u1[..., None], self.model.rotational_torque(v, w, w_dot)], -1)
