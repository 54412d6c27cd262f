"""Sampling-importance-resampling particle filter, thesis eqs. 3.24-3.26.

Particles follow the random walk (eq. 3.24), are weighted by the measurement likelihood
(eq. 3.25) and resampled systematically when the effective sample size falls below a share of
M. Particles outside the tank get zero weight: the vehicle cannot be there. The estimate is the
weighted mean and covariance (eq. 3.26 is the plain mean after resampling; the weighted mean is
the same in expectation and less noisy).

Speed (bench/bench_pf.py): particles are stored column-wise as float32 (dims, M) so that every
operation is one contiguous SIMD pass; the random-walk noise is drawn by Box-Muller from
uniforms, which on numpy's SIMD log/sin/cos is about twice as fast as
``Generator.standard_normal`` and exact. Resampling is written here rather than taken from
filterpy.monte_carlo because filterpy draws from numpy's global random state, which breaks
seeded reproducibility.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from .ekf import UpdateResult, max_outliers


def systematic_counts(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: how many copies of each particle to keep.

    Pointers (u + j) / M, j = 0..M-1, with one uniform u; particle i receives the pointers in
    (C_{i-1}, C_i] of the cumulative weights C, that is floor(M C_i - u) - floor(M C_{i-1} - u)
    of them. This O(M) form replaces the usual searchsorted and is several times faster.
    ``weights`` must sum to one.
    """
    m = weights.size
    u = rng.random()
    edges = np.empty(m + 1)
    edges[0] = 0.0
    np.cumsum(weights, dtype=np.float64, out=edges[1:])
    edges *= m / edges[-1]  # so that the last edge is exactly M despite round-off
    edges -= u
    np.floor(edges, out=edges)
    return np.diff(edges).astype(np.intp)


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn by systematic resampling (each particle index, repeated by its count)."""
    return np.repeat(np.arange(weights.size), systematic_counts(weights, rng))


class ParticleFilter:
    """SIR particle filter over a position (2-D or 3-D) inside a box ``[low, high]``."""

    def __init__(self, n_particles: int, low, high, q_m2_per_s: float,
                 rng: np.random.Generator, ess_fraction: float = 0.5,
                 gate_probability: float = 0.999, n_components: int = 16):
        self.low = np.asarray(low, float)
        self.high = np.asarray(high, float)
        self.dims = self.low.size
        self.m = int(n_particles)
        self.q = float(q_m2_per_s)
        self.rng = rng
        self.ess_fraction = ess_fraction
        self._gate = chi2.ppf(gate_probability, 1)
        f32 = np.float32
        self.particles = rng.uniform(self.low[:, None], self.high[:, None],
                                     size=(self.dims, self.m)).astype(f32)
        self.log_w = np.full(self.m, -np.log(self.m), f32)
        self._low32 = self.low.astype(f32)[:, None]
        self._high32 = self.high.astype(f32)[:, None]
        pairs = (self.dims + 1) // 2
        self._u = np.empty((2, pairs, self.m), f32)
        self._e2 = np.empty((n_components, self.m), f32)
        self._sig = np.empty((n_components, self.m), f32)
        self.resample_count = 0
        self.reset_after = 8            # single-component readings failed in a row before a reset
        self._lost_streak = 0

    def predict(self, dt_s: float) -> None:
        """Eq. 3.24: x <- x + w, w ~ N(0, q dt I), drawn by Box-Muller."""
        if dt_s <= 0:
            return
        u = self._u
        self.rng.random(out=u, dtype=np.float32)
        rad, ang = u[0], u[1]
        np.subtract(np.float32(1.0), rad, out=rad)        # (0, 1], so the log is finite
        np.log(rad, out=rad)
        rad *= np.float32(-2.0 * self.q * dt_s)
        np.sqrt(rad, out=rad)                              # scaled radius
        ang *= np.float32(2.0 * np.pi)
        for k in range(self.dims):
            trig = np.cos if k % 2 == 0 else np.sin
            step = trig(ang[k // 2])
            step *= rad[k // 2]
            self.particles[k] += step

    def update(self, model, z) -> UpdateResult:
        """Eq. 3.25 in log space, then systematic resampling if the ESS is low.

        Gating: a component whose residual is improbable (chi-square, 1 dof, at the gate
        probability) for every particle is rejected, so one corrupted reading cannot collapse
        the particle cloud. When more than a minority (``max_outliers``) of the components are
        improbable for every particle, the cloud has lost the vehicle: it is drawn anew over the
        whole box and weighted by the full reading (a sensor reset).
        """
        z = np.asarray(z, float)
        valid = ~np.isnan(z)
        missing = int(z.size - valid.sum())
        if not valid.any():
            return UpdateResult(0, 0, missing)
        idx = np.flatnonzero(valid)
        k = idx.size
        e2, sig = self._e2[:k], self._sig[:k]
        model.particle_residuals(self.particles, z, idx, e2, sig)
        self._inflate(e2, sig)
        keep = e2.min(axis=1) <= self._gate
        gated = int(k - keep.sum())
        restarted = False
        lost = gated > max_outliers(k)
        if lost and k < 3:
            # A reading of one or two components (a TDOA) that no particle explains is more
            # often a bad TDOA than a lost vehicle: a TDOA is known to a millimetre of path, so
            # a cloud a few millimetres off already fails it. Reject it; only a run of such
            # readings (a cycle of every pair, twice) means the cloud has lost the vehicle.
            self._lost_streak += 1
            if self._lost_streak < self.reset_after:
                return UpdateResult(0, gated, missing)
        elif not lost:
            self._lost_streak = 0
        if lost:
            self._lost_streak = 0
            self.particles = self.rng.uniform(self._low32, self._high32,
                                              size=(self.dims, self.m)).astype(np.float32)
            self.log_w.fill(-np.log(self.m))
            model.particle_residuals(self.particles, z, idx, e2, sig)
            self._inflate(e2, sig)
            keep[:] = True
            gated, restarted = 0, True
        elif not keep.all():
            e2, sig = e2[keep], sig[keep]
        # log N(z | h, sigma^2) = -1/2 e^2 - ln sigma (+ const); ln prod sigma costs one log.
        ll = e2.sum(axis=0)
        ll *= np.float32(-0.5)
        prod = sig[0].copy()  # np.prod along axis 0 is far slower than this loop
        for row in sig[1:]:
            prod *= row
        ll -= np.log(prod)
        self.log_w += ll
        outside = ((self.particles < self._low32) | (self.particles > self._high32)).any(axis=0)
        self.log_w[outside] = -np.inf
        self._normalize_and_resample()
        return UpdateResult(int(keep.sum()), gated, missing, restarted)

    def _inflate(self, e2: np.ndarray, sig: np.ndarray) -> None:
        """Widen each likelihood to the particle cloud's resolution: sigma_eff^2 = sigma^2 +
        (RMS residual over the particles / M^(1/dims))^2. A measurement far sharper than the
        spacing of the particles (a TDOA known to a millimetre against a cloud spread over the
        tank) would otherwise leave no particle with weight; the widening shrinks with the cloud,
        so a converged filter sees the sensor's own noise (progressive correction)."""
        spacing = self.m ** (-1.0 / self.dims)
        r2 = e2 * (sig * sig)                                   # squared residuals
        extra = r2.mean(axis=1, keepdims=True) * np.float32(spacing * spacing)
        sig_eff2 = sig * sig + extra
        np.divide(r2, sig_eff2, out=e2)
        np.sqrt(sig_eff2, out=sig)

    def _normalize_and_resample(self) -> None:
        top = self.log_w.max()
        if not np.isfinite(top):
            # No particle is possible any more (all outside the tank): restart from the prior.
            self.particles = self.rng.uniform(self._low32, self._high32,
                                              size=(self.dims, self.m)).astype(np.float32)
            self.log_w.fill(-np.log(self.m))
            return
        self.log_w -= top
        w = np.exp(self.log_w)
        total = w.sum(dtype=np.float64)
        w /= np.float32(total)
        self.log_w -= np.float32(np.log(total))
        if 1.0 / np.dot(w, w) < self.ess_fraction * self.m:
            counts = systematic_counts(w, self.rng)
            self.particles = np.repeat(self.particles, counts, axis=1)
            self.log_w.fill(-np.log(self.m))
            self.resample_count += 1

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean (dims,) and covariance (dims, dims) of the particle set."""
        w = np.exp(self.log_w.astype(np.float64))
        w /= w.sum()
        x = self.particles.astype(np.float64)
        mean = x @ w
        d = x - mean[:, None]
        return mean, (d * w) @ d.T
