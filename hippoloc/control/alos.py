"""The baseline: 3-D adaptive line-of-sight guidance (ALOS; Fossen & Aguiar, Automatica 2024)
with PD heading and pitch autopilots, on the same vehicle, path, noise and limits as RHSC.

For the active segment (azimuth pi_h, elevation pi_v, z down) the errors in the path frame are
the along-track x_e, the horizontal cross-track y_e and the vertical z_e. Guidance:
    chi_d   = pi_h - beta_hat  - atan(y_e / Delta_h),  beta_hat_dot  = gamma_h Delta_h y_e / sqrt(Delta_h^2 + y_e^2)
    theta_d = pi_v + alpha_hat + atan(z_e / Delta_v),  alpha_hat_dot = gamma_v Delta_v z_e / sqrt(Delta_v^2 + z_e^2)
(beta_hat, alpha_hat: the adaptive estimates of the crab and angle of attack that drift and
sideslip cause). Autopilot: the desired attitude (roll 0, pitch theta_d, yaw chi_d) is
tracked by the geometric attitude law (geometric.py, eq. 2.24) and its pitch and yaw torques
are applied; Euler-angle PD autopilots were tried first and lose the heading on the Table 2.1
path's 70-degree dives, where yaw and roll become nearly the same rotation. Roll and surge
by the same auxiliary laws as RHSC.
"""

from __future__ import annotations

import numpy as np

from ..vehicle.attitude import quat_from_euler, quat_to_rot
from ..vehicle.dynamics import POS
from ..vehicle.params import VehicleParams
from .paths import WaypointPath


def ssa(a):
    """Smallest signed angle, in [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class ALOS:
    def __init__(self, model: VehicleParams, path: WaypointPath, torque_limit_nm: float | None = None,
                 lookahead_m: float = 0.5, gamma: float = 0.002, Ts_s: float = 0.1):
        from .geometric import GeometricController

        self.path = path
        self.Ts_s = Ts_s
        self.delta = lookahead_m
        self.gamma = gamma
        self.attitude = GeometricController(model)
        self.limit = np.inf if torque_limit_nm is None else float(torque_limit_nm)
        self.segment = 0
        self.q_des = np.array([1.0, 0.0, 0.0, 0.0])
        self.beta_hat = 0.0
        self.alpha_hat = 0.0

    def control(self, x_meas: np.ndarray) -> np.ndarray:
        p = x_meas[POS]
        i = self.path.next_segment(p, self.segment)
        if i != self.segment:
            self.beta_hat = self.alpha_hat = 0.0          # a new line: new crab and attack
            self.segment = i
        a, t, _ = self.path.segment(i)
        pi_h = np.arctan2(t[1], t[0])
        pi_v = np.arctan2(-t[2], np.hypot(t[0], t[1]))
        n_h = np.array([-np.sin(pi_h), np.cos(pi_h), 0.0])
        n_v = np.cross(t, n_h)                             # downwards for a level path
        d = p - a
        y_e, z_e = float(d @ n_h), float(d @ n_v)
        D = self.delta
        chi_d = pi_h - self.beta_hat - np.arctan(y_e / D)
        theta_d = pi_v + self.alpha_hat + np.arctan(z_e / D)
        self.beta_hat += self.Ts_s * self.gamma * D * y_e / np.hypot(D, y_e)
        self.alpha_hat += self.Ts_s * self.gamma * D * z_e / np.hypot(D, z_e)
        self.q_des = quat_from_euler(0.0, theta_d, chi_d)     # what goes to an autopilot
        R_des = quat_to_rot(self.q_des)
        u = self.attitude.attitude_torque(x_meas, R_des, np.zeros(3))
        u3, u4 = u[1], u[2]
        return np.clip(np.array([u3, u4]), -self.limit, self.limit)
