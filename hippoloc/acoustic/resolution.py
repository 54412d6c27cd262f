"""Whether a TDOA's scatter is that of one arrival.

The extractor tells the filter each TDOA's noise as the scatter of its pair's recent TDOAs about
a line through them (tdoa.TdoaExtractor._confidence). While the detector follows the direct
path, that scatter is the arrival's own precision (a few millimetres at 20 dB) plus what the
line misses of the vehicle's motion. Where reflections are as strong as the direct path, the
detector takes now one path, now another, or another cycle of the carrier: the pair's TDOAs then
scatter over the distance between matched-filter peaks, at least half a carrier wavelength
(lambda / 2 = c / (2 f_carrier), 6.3 cm for the thesis' 11.8 kHz burst). A filter fed such TDOAs
with that scatter as their noise stays consistent with them while following none of the paths:
on a pyroomacoustics walls-0.95 recording (thesis burst, seed 2) 55 % of the TDOAs scatter by
more than 10 cm from the sixth second on, the filter is 0.5-1.3 m off, and its innovations and
the fix from the same TDOAs agree with it. The two rooms of that family that hold (seeds 1, 3,
0.5-0.6 cm RMSE) have no 5 s window in which half their TDOAs scatter beyond lambda / 2.

The motion allowance: over the pair's history span T the range to a beacon at distance R bends
by up to v^2 / R (the receiver passing it at speed v), a TDOA by v^2 (1/R_i + 1/R_j) / c; the
robust scatter (1.4826 x the median absolute residual, small-sample corrected, as the extractor
computes it) of a parabola of that curvature about its least-squares line over T is 0.0546 a T^2.
"""

from __future__ import annotations

import numpy as np

# 1.4826 * sqrt(9 / 7) * median |u^2 - 1/3| / 8 for u uniform in [-1, 1] (0.26): the robust
# scatter of a t^2 / 2 about its line over a span of 1, times the span squared
PARABOLA_SCATTER = 0.0546
NEAREST_BEACON_M = 0.3          # a receiver is never closer to a beacon than this (its hull)


def motion_scatter_m(speed_m_s: float, r_i_m: float, r_j_m: float, span_s: float) -> float:
    """The scatter a pair's TDOAs (as path length) show about a line over ``span_s`` from the
    receiver's motion alone, at ``speed_m_s`` and ``r_i_m``, ``r_j_m`` from the two beacons."""
    ri, rj = max(r_i_m, NEAREST_BEACON_M), max(r_j_m, NEAREST_BEACON_M)
    return PARABOLA_SCATTER * speed_m_s ** 2 * (1 / ri + 1 / rj) * span_s ** 2


def one_arrival_scatter_m(carrier_hz: float, c_m_s: float, motion_m: float = 0.0) -> float:
    """The largest scatter (path length) of TDOAs that follow one arrival: half a carrier
    wavelength (the nearest other peak of the matched filter) plus the motion's."""
    return 0.5 * c_m_s / max(carrier_hz, 1.0) + motion_m


def resolved(sigma_s: float, c_m_s: float, limit_m: float) -> bool:
    """True when a TDOA's stated scatter ``sigma_s`` is that of one arrival: within ``limit_m``
    (one_arrival_scatter_m) as path length."""
    return bool(np.isfinite(sigma_s)) and sigma_s * c_m_s <= limit_m
