"""Do the two sensors agree? The fused solution against the EM readings' own (issue 30).

Fused, the acoustic TDOAs set the position and the EM readings add next to nothing; a wrong
acoustic solution (a reflection taken for the direct path for seconds, a clock offset) is then
followed, and the EM readings' noise estimate, made from their innovations against that
solution, grows until they agree with it: neither sensor's innovations tell. What still tells
is a solution made from the EM readings alone (a shadow filter beside the fused one, RAIM's
solution separation with one subset): when the two lie further apart than their covariances
allow, one of them is wrong, and which one the data cannot say.

The test is on the mean separation over the last ``window_s`` seconds against the mean of
the readings' joint covariance (fused + EM alone, horizontal), *not* divided by the number of
readings: EM errors are correlated over seconds (fading, a multipath ripple fixed in space),
so the mean is treated as worth one reading -- the window only keeps a single reading's
outlier from deciding. Disagreement: the chi-square(2) point of the risk. The protection level
then covers both hypotheses: if the EM solution is the right one, the fused error is at most
the separation plus the EM solution's own error (HPL >= separation + k sigma_EM).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass(frozen=True)
class Separation:
    distance_m: float      # the mean separation's length over the window
    em_sigma_m: float      # the EM solution's horizontal major sigma (mean over the window)
    test: float            # mean d' S^-1 mean d
    disagree: bool         # beyond the risk's chi-square(2) point


class SensorSeparation:
    MIN_READINGS = 20      # a second of EM readings at their usual 20 Hz

    def __init__(self, risk: float = 1e-3, window_s: float = 5.0):
        self.gate = float(chi2.ppf(1.0 - risk, 2))
        self.window_s = window_s
        self._w: deque = deque()          # (t, d, S, P_em)

    def observe(self, t_s: float, d, S, P_em) -> None:
        """``d``: fused minus EM-alone position (horizontal), ``S``: their joint covariance,
        ``P_em``: the EM solution's own."""
        self._w.append((t_s, np.asarray(d, float), np.asarray(S, float), np.asarray(P_em, float)))
        while self._w and self._w[0][0] < t_s - self.window_s:
            self._w.popleft()

    def result(self) -> Separation | None:
        if len(self._w) < self.MIN_READINGS:
            return None
        d = np.mean([w[1] for w in self._w], axis=0)
        S = np.mean([w[2] for w in self._w], axis=0)
        P = np.mean([w[3] for w in self._w], axis=0)
        if not (np.all(np.isfinite(S)) and np.all(np.isfinite(d))):
            return None
        test = float(d @ np.linalg.solve(S + 1e-12 * np.eye(d.size), d))
        return Separation(float(np.linalg.norm(d)), float(np.sqrt(max(np.linalg.eigvalsh(P)[-1], 0.0))),
                          test, test > self.gate)
