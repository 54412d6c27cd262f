"""The hyperbolic TDOA measurement model, thesis eqs. 3.3 and 3.8: one model for the EKF, the
particle filter, the CRLB and the simulator.

A TDOA tau = t_j - t_i is the arrival time of beacon j's burst minus that of beacon i's (each
corrected for its place in the schedule), so h(p) = (|p - r_j| - |p - r_i|) / c.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TdoaModel:
    beacons_m: np.ndarray        # (N, 3)
    sound_speed_m_per_s: float
    dims: int = 3
    plane_z_m: float | None = None
    ids: tuple[str, ...] = ()

    def pair(self, i: int, j: int, sigma_s: float) -> "TdoaPair":
        return TdoaPair(self, i, j, float(sigma_s))

    def positions(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        if self.dims == 3:
            return x
        return np.concatenate([x, np.full(x.shape[:-1] + (1,), self.plane_z_m)], axis=-1)

    def tdoa(self, x, i: int, j: int) -> np.ndarray:
        p = self.positions(x)
        return (np.linalg.norm(p - self.beacons_m[j], axis=-1)
                - np.linalg.norm(p - self.beacons_m[i], axis=-1)) / self.sound_speed_m_per_s

    def gradient(self, x, i: int, j: int) -> np.ndarray:
        """d tau / dx (..., dims), eq. 3.8."""
        p = self.positions(x)
        ui = p - self.beacons_m[i]
        uj = p - self.beacons_m[j]
        ui = ui / np.maximum(np.linalg.norm(ui, axis=-1, keepdims=True), 1e-6)
        uj = uj / np.maximum(np.linalg.norm(uj, axis=-1, keepdims=True), 1e-6)
        return ((uj - ui) / self.sound_speed_m_per_s)[..., : self.dims]

    def fisher(self, x, pairs, sigma_s: float) -> np.ndarray:
        """Fisher information (..., dims, dims) of one TDOA per pair with noise sigma_s (the
        TDOAs taken as independent)."""
        g = np.stack([self.gradient(x, i, j) for i, j in pairs], axis=-2)   # (..., P, dims)
        return np.einsum("...pi,...pj->...ij", g, g) / sigma_s**2


@dataclass(frozen=True)
class TdoaPair:
    """One TDOA reading's model: the interface of the estimators (h, H, sigma, linearize,
    particle_residuals)."""

    sensor = "acoustic"             # the integrity monitor's name for it (a class attribute)
    model: TdoaModel
    i: int
    j: int
    sigma_s: float

    @property
    def dims(self) -> int:
        return self.model.dims

    @property
    def component_ids(self) -> tuple[str, ...]:
        """The pair's name in the counts of what the gate excluded: "A1-A2"."""
        ids = self.model.ids
        return (f"{ids[self.i]}-{ids[self.j]}",) if ids else (f"{self.i}-{self.j}",)

    def pair_with_sigma(self, sigma_s: float) -> "TdoaPair":
        return TdoaPair(self.model, self.i, self.j, float(sigma_s))

    def h(self, x) -> np.ndarray:
        return np.atleast_1d(self.model.tdoa(x, self.i, self.j))[..., None] if np.ndim(x) > 1 else \
            np.array([float(self.model.tdoa(x, self.i, self.j))])

    def H(self, x) -> np.ndarray:
        return self.model.gradient(np.asarray(x, float), self.i, self.j)[None, :]

    def sigma(self, x) -> np.ndarray:
        return np.full(np.shape(x)[:-1] + (1,), self.sigma_s)

    def linearize(self, x):
        return self.h(x), self.H(x), np.array([self.sigma_s])

    def particle_residuals(self, X, z, idx, e2, sig) -> None:
        """Particles as columns of X (dims, M); one component."""
        m = self.model
        dt = X.dtype.type
        p = X if m.dims == 3 else np.vstack([X, np.full((1, X.shape[1]), m.plane_z_m, X.dtype)])
        bi, bj = m.beacons_m[self.i].astype(X.dtype), m.beacons_m[self.j].astype(X.dtype)
        rj = np.sqrt(((p - bj[:, None]) ** 2).sum(axis=0))
        ri = np.sqrt(((p - bi[:, None]) ** 2).sum(axis=0))
        rj -= ri
        rj /= dt(m.sound_speed_m_per_s)
        rj -= dt(z[0])
        rj /= dt(self.sigma_s)
        np.multiply(rj, rj, out=e2[0])
        sig[0] = self.sigma_s
