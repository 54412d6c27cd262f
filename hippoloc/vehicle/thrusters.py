"""Four thrusters: allocation of (thrust, roll, pitch, yaw) to thruster forces (eq. 2.1),
saturation that keeps the attitude torques first, and a first-order lag."""

from __future__ import annotations

import numpy as np

from .params import VehicleParams


class Thrusters:
    def __init__(self, params: VehicleParams):
        self.params = params
        self.A = params.allocation_matrix
        self.A_inv = np.linalg.inv(self.A)
        self.f_max = params.max_thrust_n
        self.tau_s = params.thruster_time_constant_s

    def allocate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Thruster forces (..., 4) for demands u = (u1, u2, u3, u4) (..., 4), each within
        +-f_max, and whether the demand was cut. Torques come first: when they alone exceed
        the limit they are scaled down together; the collective thrust then gets what is
        left (a vehicle that cannot turn and push at once turns first)."""
        u = np.asarray(u, float)
        f_t = (u[..., 1:] @ self.A_inv[:, 1:].T)          # the torques' share, zero net thrust
        peak = np.max(np.abs(f_t), axis=-1, keepdims=True)
        scale = np.where(peak > self.f_max, self.f_max / np.maximum(peak, 1e-300), 1.0)
        f_t = f_t * scale
        lo = np.max(-self.f_max - f_t, axis=-1)
        hi = np.min(self.f_max - f_t, axis=-1)
        c = u[..., 0] / 4.0
        c_sat = np.clip(c, lo, hi)
        saturated = (scale[..., 0] < 1.0) | (np.abs(c_sat - c) > 1e-12)
        return f_t + c_sat[..., None], saturated

    def wrench(self, f: np.ndarray) -> np.ndarray:
        """Body wrench tau (..., 6) = (X, 0, 0, K, M, N) of thruster forces (..., 4)."""
        g = f @ self.A.T
        tau = np.zeros(f.shape[:-1] + (6,))
        tau[..., 0] = g[..., 0]
        tau[..., 3:] = g[..., 1:]
        return tau

    def lag(self, f: np.ndarray, f_cmd: np.ndarray, dt: float) -> np.ndarray:
        """First-order lag of each thruster over dt, exact for a command held over the step."""
        if self.tau_s <= 0:
            return np.array(f_cmd, float)
        return f + (1.0 - np.exp(-dt / self.tau_s)) * (f_cmd - f)
