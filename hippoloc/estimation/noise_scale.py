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
    # The correlation at every lag up to MAX_LAG readings, from the standardized innovations of
    # the last HISTORY readings, recomputed every ACF_EVERY readings (variance_growth). A
    # multipath fixed in space makes the errors of readings seconds apart alike where the lag-one
    # AR(1) says they are independent: on tests/foreign/fused.py's I/Q the correlation was 0.85
    # at one reading, 0.22 at 20 (AR(1): 0.04) and 0.14 at 40 (0.002).
    MAX_LAG = 100             # 5 s at 20 Hz
    HISTORY = 400
    ACF_EVERY = 20

    def __init__(self, window: int = 100, min_readings: int = 20, max_scale: float = 400.0):
        self._nu = deque(maxlen=window)      # per reading: arrays over components
        self._hph = deque(maxlen=window)
        self._r = deque(maxlen=window)
        self.min_readings = min_readings
        self.max_scale = max_scale
        self.scale = 1.0                     # the variance factor from the spread
        self.rho = 0.0                       # the lag-one correlation of the readings' errors
        self._std = deque(maxlen=self.HISTORY)   # standardized innovations per reading
        self._since_acf = 0
        self.acf: np.ndarray | None = None   # correlation at lags 1..MAX_LAG, when known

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
        self._std.append(e[-1])
        self._since_acf += 1
        if self._since_acf >= self.ACF_EVERY and len(self._std) > 2 * self.MAX_LAG:
            self._since_acf = 0
            self.acf = autocorrelation(np.array(self._std), self.MAX_LAG)

    def variance_growth(self, a: float) -> float:
        """How much more variance a steady filter's error has under these correlated errors than
        under independent ones: e_k = a e_(k-1) + K v_k gives 1 + 2 sum_l a^l rho_l (a = 1 - K,
        rho_l the errors' correlation at lag l), from the measured correlation at every lag up
        to MAX_LAG where it is known, else the AR(1) of the lag-one correlation,
        (1 + a rho) / (1 - a rho). Never below 1."""
        if self.acf is None:
            return (1.0 + a * self.rho) / (1.0 - a * self.rho)
        lags = np.arange(1, self.acf.size + 1)
        return float(max(1.0, 1.0 + 2.0 * np.sum(a ** lags * self.acf)))


def autocorrelation(e, max_lag: int) -> np.ndarray:
    """The correlation at lags 1..max_lag of the rows of ``e`` (readings x components, NaN where
    missing), pooled over the components: sum e_t e_(t-l) / sqrt(sum e_t^2 sum e_(t-l)^2)."""
    e = np.asarray(e, float)
    ok = np.isfinite(e)
    z = np.where(ok, e, 0.0)
    out = np.zeros(max_lag)
    for lag in range(1, max_lag + 1):
        a, b = z[lag:], z[:-lag]
        m = ok[lag:] & ok[:-lag]
        num = np.sum(a * b * m)
        den = np.sqrt(np.sum(a * a * m) * np.sum(b * b * m))
        out[lag - 1] = num / den if den > 0 else 0.0
    return out
