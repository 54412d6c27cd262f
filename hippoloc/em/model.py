"""The RSS measurement model: one model for the EKF, the particle filter, the CRLB and the
simulator (DESIGN.md).

The state is a position, 3-D ``(x, y, z)`` or 2-D ``(x, y)`` on a horizontal plane at a known
depth ``plane_z_m`` (a gantry, or a vehicle holding depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import EMConfig, Water
from . import ursm


@dataclass(frozen=True)
class RssModel:
    """URSM (eq. 3.18) per beacon with the noise model sigma_i(R) = sigma0_i + slope_i R."""

    sensor = "em"                   # the integrity monitor's name for it (a class attribute)
    beacons_m: np.ndarray          # (N, 3)
    alpha_np_per_m: np.ndarray     # (N,)
    gamma_db: np.ndarray           # (N,)
    sigma0_db: np.ndarray          # (N,)
    slope_db_per_m: np.ndarray     # (N,)
    dims: int = 3
    plane_z_m: float | None = None
    ids: tuple[str, ...] = ()

    @property
    def component_ids(self) -> tuple[str, ...]:
        """The beacons' names in the counts of what the gate excluded."""
        return self.ids if self.ids else tuple(str(k) for k in range(self.n_beacons))

    def __post_init__(self):
        if self.dims not in (2, 3):
            raise ValueError("dims must be 2 or 3")
        if self.dims == 2 and self.plane_z_m is None:
            raise ValueError("a 2-D model needs plane_z_m")

    @classmethod
    def from_config(cls, em: EMConfig, water: Water, calibration=None, dims: int = 3,
                    plane_z_m: float | None = None, calibration_path=None) -> "RssModel":
        """Parameters from a calibration file, else the prior (plane-wave alpha, prior Gamma)."""
        if calibration is not None:
            models = calibration.for_ids(em.ids, calibration_path)
            alpha = [m.alpha_np_per_m for m in models]
            gamma = [m.gamma_db for m in models]
            s0 = [m.noise_sigma0_db for m in models]
            s1 = [m.noise_slope_db_per_m for m in models]
        else:
            freqs = np.array([b.frequency_hz for b in em.beacons])
            alpha = ursm.plane_wave_alpha(water.conductivity_s_per_m, freqs,
                                          water.relative_permittivity)
            n = len(em.beacons)
            gamma = [em.prior.gamma_db] * n
            s0 = [em.prior.noise_sigma0_db] * n
            s1 = [em.prior.noise_slope_db_per_m] * n
        arr = lambda v: np.asarray(v, float).copy()
        return cls(em.positions, arr(alpha), arr(gamma), arr(s0), arr(s1), dims, plane_z_m, em.ids)

    @property
    def n_beacons(self) -> int:
        return len(self.beacons_m)

    def positions(self, x) -> np.ndarray:
        """Lift states (..., dims) to 3-D positions (..., 3)."""
        x = np.asarray(x, float)
        if self.dims == 3:
            return x
        return np.concatenate([x, np.full(x.shape[:-1] + (1,), self.plane_z_m)], axis=-1)

    def ranges(self, x) -> np.ndarray:
        """Ranges (..., N) from states (..., dims) to every beacon."""
        d = self.positions(x)[..., None, :] - self.beacons_m
        return np.sqrt(np.einsum("...ij,...ij->...i", d, d))

    def h(self, x) -> np.ndarray:
        """Predicted RSS (..., N), eq. 3.19."""
        return ursm.rss_db(self.ranges(x), self.alpha_np_per_m, self.gamma_db)

    def sigma(self, x) -> np.ndarray:
        """Noise standard deviation (..., N) in dB at the ranges of ``x``."""
        return self.sigma0_db + self.slope_db_per_m * self.ranges(x)

    def unit_vectors(self, x) -> np.ndarray:
        """dR_i/dx (..., N, dims) at states (..., dims)."""
        d = self.positions(x)[..., None, :] - self.beacons_m
        r = np.maximum(np.sqrt(np.einsum("...ij,...ij->...i", d, d)), ursm.MIN_RANGE_M)
        return (d / r[..., None])[..., : self.dims]

    def H(self, x) -> np.ndarray:
        """Jacobian (N, dims) of h at one state, eq. 3.22-3.23."""
        r = self.ranges(x)
        return ursm.drss_drange(r, self.alpha_np_per_m)[:, None] * self.unit_vectors(x)

    def linearize(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h(x) (N,), H(x) (N, dims) and sigma(x) (N,) at one state with one range
        computation: what an EKF update needs, in one call (bench/bench_ekf.py)."""
        x = np.asarray(x, float)
        p = x if self.dims == 3 else np.append(x, self.plane_z_m)
        d = p - self.beacons_m
        r_true = np.sqrt((d * d).sum(axis=1))
        r = np.maximum(r_true, ursm.MIN_RANGE_M)
        h = -20.0 * np.log10(r) - ursm.DB_PER_NP * self.alpha_np_per_m * r + self.gamma_db
        g = ursm.drss_drange(r, self.alpha_np_per_m)
        H = (g / r)[:, None] * d[:, : self.dims]
        return h, H, self.sigma0_db + self.slope_db_per_m * r_true

    def fisher(self, x) -> np.ndarray:
        """Fisher information (..., dims, dims) of one reading of all beacons, eq. 3.21.

        With C = diag(sigma_i(R_i)^2), the Gaussian Fisher information is
        F = J^T C^-1 J + 1/2 tr(C^-1 dC/dp_m C^-1 dC/dp_n). Eq. 3.21 prints the trace term
        without the 1/2; the 1/2 is the standard result (Kay, Fundamentals of Statistical
        Signal Processing I, eq. 3.31) and is used here. With dC_ii/dp = 2 sigma_i s_i u_i the
        trace term is sum_i 2 (s_i / sigma_i)^2 u_i u_i^T.
        """
        r = self.ranges(x)
        sig = self.sigma0_db + self.slope_db_per_m * r
        u = self.unit_vectors(x)
        g = ursm.drss_drange(r, self.alpha_np_per_m)
        w = (g / sig) ** 2 + 2.0 * (self.slope_db_per_m / sig) ** 2
        return np.einsum("...ni,...n,...nj->...ij", u, w, u)

    def crlb(self, x) -> np.ndarray:
        """Cramer-Rao lower bound (dims, dims) for one reading at ``x``."""
        return np.linalg.inv(self.fisher(x))

    def sample(self, x, rng: np.random.Generator) -> np.ndarray:
        """Noisy RSS readings (..., N) at states ``x`` (the simulator's draw)."""
        return self.h(x) + self.sigma(x) * rng.standard_normal(np.shape(self.h(x)))

    def particle_residuals(self, X: np.ndarray, z: np.ndarray, idx: np.ndarray,
                           e2: np.ndarray, sig: np.ndarray) -> None:
        """Likelihood terms of eq. 3.25 for particles stored as columns of X (dims, M).

        Fills, for each measured component j = idx[k], row k of ``e2`` with the squared
        normalized residual ((z_j - h_j(x)) / sigma_j(x))^2 and row k of ``sig`` with
        sigma_j(x). Works in the dtype of X (float32 in the particle filter) with one pass of
        in-place array operations per beacon: this is the particle filter's hot loop
        (bench/bench_pf.py).
        """
        dt = X.dtype.type
        t = e2[0].copy()
        r = np.empty_like(t)
        ln_to_db = dt(-10.0 / np.log(10.0))  # -20 log10 R = -10/ln10 * ln R^2
        for k, j in enumerate(idx):
            b = self.beacons_m[j]
            out = e2[k]
            np.subtract(X[0], dt(b[0]), out=out)
            np.multiply(out, out, out=out)
            for axis in range(1, self.dims):
                np.subtract(X[axis], dt(b[axis]), out=t)
                np.multiply(t, t, out=t)
                out += t
            if self.dims == 2:
                out += dt((self.plane_z_m - b[2]) ** 2)
            np.maximum(out, dt(ursm.MIN_RANGE_M**2), out=out)
            np.sqrt(out, out=r)
            np.log(out, out=out)
            out *= ln_to_db
            np.multiply(r, dt(-ursm.DB_PER_NP * self.alpha_np_per_m[j]), out=t)
            out += t
            out += dt(self.gamma_db[j] - z[j])          # h_j(x) - z_j
            np.multiply(r, dt(self.slope_db_per_m[j]), out=t)
            t += dt(self.sigma0_db[j])
            sig[k] = t
            out /= t
            np.multiply(out, out, out=out)
