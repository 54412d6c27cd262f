"""The noise a sensor's measurements really have, from the filter's innovations.

A TDOA's stated noise (the scatter about a line through its pair's recent TDOAs) misses what
varies slower than that line: the slot-period tracker's wander, a bias of the arrival picks,
the filter's own lag behind a moving receiver. Those show in the innovations. Over the last
``window`` innovations nu with predicted variance HPH', the stated variances are scaled by the
s >= 1 that makes the median of nu^2 / (HPH' + s R) equal the chi-square(1) median (0.455):
covariance matching (Mehra 1972) made robust by the median, and never below what the extractor
says.
"""

from __future__ import annotations

from collections import deque

import numpy as np

CHI2_1_MEDIAN = 0.4549364


def variance_factor(nu2, hph, r, max_scale: float) -> float:
    """The s in [1, max_scale] that makes the median of nu^2 / (hph + s r) the chi-square(1)
    median (bisection on log s: the median falls as s grows); 1 when the stated r already
    covers the innovations."""
    def med(s):
        return float(np.median(nu2 / (hph + s * r)))

    if med(1.0) <= CHI2_1_MEDIAN:
        return 1.0
    lo, hi = 0.0, np.log(max_scale)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if med(np.exp(mid)) > CHI2_1_MEDIAN:
            lo = mid
        else:
            hi = mid
    return float(np.exp(hi))


class NoiseScale:
    def __init__(self, window: int = 96, min_samples: int = 24, max_scale: float = 400.0):
        self._nu2 = deque(maxlen=window)
        self._hph = deque(maxlen=window)
        self._r = deque(maxlen=window)
        self.min_samples = min_samples
        self.max_scale = max_scale
        self.scale = 1.0                   # the variance factor s

    def sigma(self, stated_sigma: float) -> float:
        return stated_sigma * np.sqrt(self.scale)

    def observe(self, innovation: float, hph: float, stated_sigma: float) -> None:
        self._nu2.append(innovation * innovation)
        self._hph.append(max(hph, 0.0))
        self._r.append(stated_sigma * stated_sigma)
        if len(self._nu2) < self.min_samples:
            return
        self.scale = variance_factor(np.array(self._nu2), np.array(self._hph), np.array(self._r), self.max_scale)


class ReadingNoiseScale:
    """The noise of a sensor that reads a vector at a steady rate (the EM beacons' RSS), from
    the filter's innovations: the variance factor as NoiseScale finds it, times what the
    readings' correlation in time costs.

    An EM reading's error is not independent of the next one's: fading changes over tenths of
    a second and multipath is fixed in space, so at 20 readings a second a filter that takes
    each reading as new counts the same error many times and pulls its estimate (and, fused,
    a better sensor's) by what it believes is averaged away. For an AR(1) error of lag-one
    correlation rho the variance of a mean of many readings is (1 + rho) / (1 - rho) times that
    of independent ones; the stated variance is scaled by that factor too, rho estimated from
    consecutive readings' standardized innovations of each component (pooled, clipped at 3 so
    that an outlier does not decide, at most MAX_RHO).

    ``observe(nu, hph, r)`` per reading (arrays over components, NaN where a component is
    missing; r the stated variance), ``factor``: the sigma factor to apply (>= 1).
    """

    MAX_RHO = 0.95            # a factor of 39 at most

    def __init__(self, window: int = 100, min_readings: int = 20, max_scale: float = 400.0):
        self._nu = deque(maxlen=window)      # per reading: arrays over components
        self._hph = deque(maxlen=window)
        self._r = deque(maxlen=window)
        self.min_readings = min_readings
        self.max_scale = max_scale
        self.scale = 1.0                     # the variance factor from the spread
        self.rho = 0.0                       # the lag-one correlation of the readings' errors

    @property
    def correlation_factor(self) -> float:
        return (1.0 + self.rho) / (1.0 - self.rho)

    @property
    def factor(self) -> float:
        return float(np.sqrt(self.scale * self.correlation_factor))

    def observe(self, nu, hph, r) -> None:
        self._nu.append(np.asarray(nu, float))
        self._hph.append(np.maximum(np.asarray(hph, float), 0.0))
        self._r.append(np.asarray(r, float))
        if len(self._nu) < self.min_readings:
            return
        nu, hph, r = (np.array(d) for d in (self._nu, self._hph, self._r))    # (T, N)
        ok = np.isfinite(nu) & np.isfinite(hph) & np.isfinite(r)
        if ok.sum() < self.min_readings:
            return
        self.scale = variance_factor(nu[ok] ** 2, hph[ok], r[ok], self.max_scale)
        # lag-one correlation of consecutive readings' standardized innovations, pooled over
        # the components (the spread's scale taken out first, outliers clipped)
        with np.errstate(invalid="ignore"):
            e = np.clip(nu / np.sqrt(hph + self.scale * r), -3.0, 3.0)
        both = ok[1:] & ok[:-1]
        if both.sum() >= self.min_readings:
            a, b = e[1:][both], e[:-1][both]
            rho = float(np.sum(a * b) / max(np.sqrt(np.sum(a * a) * np.sum(b * b)), 1e-300))
            self.rho = float(np.clip(rho, 0.0, self.MAX_RHO))
