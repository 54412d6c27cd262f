"""Depth-sensor measurement model: z = p_z + noise (tank frame, z positive down)."""

from __future__ import annotations

import numpy as np


class DepthModel:
    """Same interface as the RSS model (h, H, sigma), for a 3-D state."""

    def __init__(self, sigma_m: float):
        self.sigma_m = float(sigma_m)

    def h(self, x) -> np.ndarray:
        return np.asarray(x, float)[..., 2:3]

    def H(self, x) -> np.ndarray:
        return np.array([[0.0, 0.0, 1.0]])

    def sigma(self, x) -> np.ndarray:
        return np.full(np.shape(x)[:-1] + (1,), self.sigma_m)

    def linearize(self, x):
        return self.h(x), self.H(x), self.sigma(x)

    def particle_residuals(self, X, z, idx, e2, sig) -> None:
        np.subtract(X[2], X.dtype.type(z[0]), out=e2[0])
        e2[0] /= X.dtype.type(self.sigma_m)
        np.multiply(e2[0], e2[0], out=e2[0])
        sig[0] = self.sigma_m
