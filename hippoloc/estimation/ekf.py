"""Extended Kalman filter for a position, thesis eqs. 3.7-3.16, with the thesis' random-walk
process model or a constant-velocity one (state: position and velocity, white acceleration).

Notation follows the thesis and filterpy: state x, covariance P, process noise Q, measurement
Jacobian H, measurement noise R, innovation y with covariance S, gain K.

Written here rather than with filterpy's ExtendedKalmanFilter because every update has a
different subset of beacons (missing readings), a range-dependent R, and per-component
chi-square gating; bench/bench_ekf.py compares the two on the same problem.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass
class UpdateResult:
    used: int      # measurement components fused
    gated: int     # components rejected by the innovation gate
    missing: int   # components that were missing (NaN) on arrival
    restarted: bool = False  # the filter re-initialised itself (particle filter only)


def max_outliers(k: int) -> int:
    """How many of k components the gate may drop from one reading: a minority. When more
    disagree with the prediction, the filter, not the reading, is the likely culprit (a wrong
    mode or a lost track); dropping them would lock the filter onto its error."""
    return (k - 1) // 2


PROCESS_MODELS = ("random_walk", "constant_velocity")


class PositionEKF:
    """Random-walk EKF: x(k) = x(k-1) + w, w ~ N(0, q dt I) (eq. 3.7), the default; or
    ``process="constant_velocity"``: state (p, v), p(k) = p(k-1) + dt v(k-1), v a random walk
    driven by white acceleration of spectral density ``q`` (m^2/s^3):
    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis. ``x``/``P`` hold the whole state;
    ``position``/``velocity`` and their covariances are views of it."""

    def __init__(self, x0, P0, q_m2_per_s: float, gate_probability: float = 0.999,
                 process: str = "random_walk", velocity_sigma_m_s: float = 0.5):
        if process not in PROCESS_MODELS:
            raise ValueError(f"process must be one of {PROCESS_MODELS}")
        self.process = process
        p0 = np.array(x0, float)
        self.dims = p0.size                       # position dimensions
        if process == "constant_velocity":
            self.x = np.r_[p0, np.zeros(self.dims)]
            self.P = np.zeros((2 * self.dims, 2 * self.dims))
            self.P[: self.dims, : self.dims] = P0
            self.P[self.dims:, self.dims:] = np.eye(self.dims) * velocity_sigma_m_s ** 2
        else:
            self.x = p0
            self.P = np.array(P0, float)
        self.n = self.x.size                      # state size
        self.q = float(q_m2_per_s)
        self._gates = chi2.ppf(gate_probability, np.arange(1, 65))
        self.last_nis: float | None = None

    @property
    def position(self) -> np.ndarray:
        return self.x[: self.dims]

    @property
    def position_covariance(self) -> np.ndarray:
        return self.P[: self.dims, : self.dims]

    @property
    def velocity(self) -> np.ndarray | None:
        return self.x[self.dims:] if self.process == "constant_velocity" else None

    def predict(self, dt_s: float) -> None:
        """Eqs. 3.10-3.11 (the prediction of a random walk keeps the mean)."""
        dt = max(dt_s, 0.0)
        if self.process == "random_walk":
            self.P = self.P + self.q * dt * np.eye(self.dims)
            return
        d = self.dims
        F = np.eye(2 * d)
        F[:d, d:] = np.eye(d) * dt
        Q = np.kron(self.q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]), np.eye(d))
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def update(self, model, z) -> UpdateResult:
        """Fuse one reading ``z`` (NaN = missing) with ``model`` (h, H, sigma); eqs. 3.12-3.16.

        Gating: if the joint normalized innovation squared exceeds the chi-square gate for its
        degrees of freedom, the component with the largest normalized innovation is dropped and
        the test repeated, for at most ``max_outliers`` components; past that the whole reading
        is rejected.
        """
        z = np.asarray(z, float)
        valid = ~np.isnan(z)
        n_valid = int(valid.sum())
        missing = z.size - n_valid
        if not n_valid:
            return UpdateResult(0, 0, missing)
        h_all, H_all, sig_all = model.linearize(self.position)
        if self.n != self.dims:                       # the measurements see the position only
            H_all = np.hstack([H_all, np.zeros((H_all.shape[0], self.n - self.dims))])
        idx = np.flatnonzero(valid)
        gated = 0
        allowed = max_outliers(n_valid)
        while True:
            H = H_all[idx]
            R = sig_all[idx] ** 2
            y = z[idx] - h_all[idx]                       # eq. 3.12
            PHt = self.P @ H.T
            S = H @ PHt
            S[np.diag_indices_from(S)] += R               # eq. 3.13
            S_inv = np.linalg.inv(S)
            nis = float(y @ S_inv @ y)
            if nis <= self._gates[idx.size - 1]:
                break
            if gated == allowed:
                return UpdateResult(0, n_valid, missing)
            idx = np.delete(idx, np.argmax(y * y / np.diag(S)))
            gated += 1
        self.last_nis = nis
        K = PHt @ S_inv                                   # eq. 3.14
        self.x = self.x + K @ y                           # eq. 3.15
        I_KH = np.eye(self.n) - K @ H                  # eq. 3.16 in Joseph form, which stays
        self.P = I_KH @ self.P @ I_KH.T + (K * R) @ K.T   # symmetric positive definite
        return UpdateResult(int(idx.size), gated, missing)
