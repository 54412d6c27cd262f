"""What the controllers see when their positions come as white-noise fixes (the realistic
scenario's 0.2 m): the fixes fused with the vehicle's measured velocity, so that their noise
stays out of the torques. (hippoloc's own localization in the loop is the Localizer's
constant-velocity EKF instead, control/localization_loop.py.)
"""

from __future__ import annotations

import numpy as np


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
