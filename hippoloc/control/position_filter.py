"""A constant-velocity Kalman filter (filterpy) on position fixes: what the controllers see
when their positions come with white noise (the realistic scenario's 0.2 m). It gives the
velocity the thrust and ALOS laws need and keeps the fixes' noise out of the torques.

State (x, y, z, vx, vy, vz); white-acceleration process noise of spectral density ``q``
(m^2/s^3): Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis.
"""

from __future__ import annotations

import numpy as np


class ConstantVelocityFilter:
    def __init__(self, p0, sigma_m: float, q_m2_per_s3: float = 0.05):
        from filterpy.kalman import KalmanFilter

        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.x = np.r_[np.asarray(p0, float), np.zeros(3)]
        self.kf.P = np.diag([sigma_m ** 2] * 3 + [0.25] * 3)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.kf.R = np.eye(3) * sigma_m ** 2
        self.q = float(q_m2_per_s3)

    def step(self, z, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Predict over dt_s, fuse the fix z (3,); (position, velocity) estimates."""
        dt = float(dt_s)
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        Q1 = self.q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        self.kf.predict(F=F, Q=np.kron(Q1, np.eye(3)))
        self.kf.update(np.asarray(z, float))
        return self.kf.x[:3].copy(), self.kf.x[3:].copy()


class DeadReckoningFilter:
    """Position fixes fused with the vehicle's own velocity (attitude and body velocity, which
    the thesis' path follower takes as measured: 2.4.2 "the current state that we assume to be
    measurable, albeit being noisy"): x_k+1 = x_k + dt R v + w, w ~ N(0, q dt I), updated by
    each fix. With the motion known, only its error (q, m^2/s) limits how much of the fixes'
    noise is averaged out. Same update as the localizer's random-walk EKF, with a known drift."""

    def __init__(self, p0, sigma_m: float, q_m2_per_s: float = 0.005):
        self.x = np.asarray(p0, float).copy()
        self.P = np.eye(3) * sigma_m ** 2
        self.R = np.eye(3) * sigma_m ** 2
        self.q = float(q_m2_per_s)

    def predict(self, dt_s: float, velocity_m_s) -> np.ndarray:
        """Dead reckoning over dt_s (between fixes)."""
        self.x = self.x + dt_s * np.asarray(velocity_m_s, float)
        self.P = self.P + self.q * dt_s * np.eye(3)
        return self.x.copy()

    def step(self, z, dt_s: float, velocity_m_s) -> np.ndarray:
        """Predict over dt_s, then fuse the fix z."""
        self.predict(dt_s, velocity_m_s)
        return self.update(z)

    def update(self, z) -> np.ndarray:
        S = self.P + self.R
        K = self.P @ np.linalg.inv(S)
        self.x = self.x + K @ (np.asarray(z, float) - self.x)
        self.P = (np.eye(3) - K) @ self.P
        return self.x.copy()
