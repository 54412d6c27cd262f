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
        nu2, hph_, r = np.array(self._nu2), np.array(self._hph), np.array(self._r)

        def med(s):
            return float(np.median(nu2 / (hph_ + s * r)))

        if med(1.0) <= CHI2_1_MEDIAN:
            self.scale = 1.0
            return
        lo, hi = 0.0, np.log(self.max_scale)          # bisection on log s (med falls with s)
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if med(np.exp(mid)) > CHI2_1_MEDIAN:
                lo = mid
            else:
                hi = mid
        self.scale = float(np.exp(hi))
