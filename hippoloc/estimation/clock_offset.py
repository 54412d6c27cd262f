"""Whether two sensors' clocks agree, told from the vehicle's motion (issue 30).

Fused, the acoustic TDOAs (millimetres) set the track and the EM readings (centimetres) ride
on it. If the audio's clock is off against the I/Q's by delta seconds (a wrong
``audio.start_s``, a capture latency), the track is the vehicle's path shifted in time, and
each EM reading is compared with where the vehicle was delta seconds earlier or later: its
residual is r = z - h(x_est) ~ (dh/dx . v) * delta, the beacon's level changing along the
estimated motion, times the offset. Neither sensor alone can tell (each is consistent in its
own time); together, a least-squares fit of the residuals on that rate estimates delta.

The fit takes a level of its own per component (a bias of the calibration is not a clock
offset) over the whole run, and its standard error comes from the scatter of the fit's scores
over blocks of ``block_s`` seconds (the cluster-robust, "batch means" error: the readings'
fading and multipath are correlated over fractions of a second to seconds, a per-reading
error would be far too small). (Centring each block on its own was tried: on a straight leg
the rate hardly changes within a block, and centring took the signal out with the bias.) The
first block after the track starts is left out (a converging filter's track moves by what it
learns, not by the vehicle). The offset is taken as real when it lies beyond the two-sided t
point of the risk with (blocks - 1) degrees of freedom, with at least ``MIN_BLOCKS`` blocks
that carried motion. A vehicle that holds still tells nothing (the rate is zero): no verdict,
not a pass.

Sign: ``offset_s`` > 0 means the EM reading at t fits the acoustic track at t + offset_s:
the audio's time stamps run late by that much against the I/Q's (the audio's ``start_s``
would be ``offset_s`` smaller to agree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import t as student_t


@dataclass(frozen=True)
class ClockOffset:
    offset_s: float        # the audio's time stamps run this much late against the I/Q's
    sigma_s: float         # its standard error (from the blocks' scatter)
    blocks: int            # blocks that carried motion
    significant: bool      # beyond the risk's t point


class ClockOffsetCheck:
    # Blocks of 2.5 s: on tests/foreign/fused.py's recordings (0.1 m/s, fading of 0.3 s, a
    # ripple of 0.15-0.6 m) 5 s blocks gave the same offsets with 4-6 blocks a run, whose t
    # point (12.9 at 3 degrees of freedom) found no 1.5 s offset in 30 s; at 2.5 s the
    # correct runs' t stayed at 1.1-1.7 and 1.5 s was found on every recording
    BLOCK_S = 2.5
    MIN_BLOCKS = 4
    # a block whose rates carry less than this information (sum of w g^2, 1/s^2) held still
    MIN_BLOCK_INFORMATION = 1e-3

    def __init__(self, risk: float = 1e-3, block_s: float = BLOCK_S):
        self.risk = risk
        self.block_s = block_s
        self._first_t: float | None = None
        self._block_start: float | None = None
        self._sums: np.ndarray | None = None     # this block's, per component: w, wg, wr, wgr, wgg
        self._blocks: list[np.ndarray] = []      # the closed blocks' sums

    def track_restarted(self) -> None:
        """The track starts anew (a new filter): its first block is left out again and the
        open block closed; the blocks before stay."""
        if self._sums is not None:
            self._blocks.append(self._sums)
        self._first_t, self._block_start, self._sums = None, None, None

    def observe(self, t_s: float, residual, rate, weight) -> None:
        """One reading: ``residual`` z - h(x_est) per component, ``rate`` dh/dx . v (the
        component's change per second along the estimated motion), ``weight`` 1/variance;
        NaN where a component is missing."""
        r, g, w = (np.asarray(a, float) for a in (residual, rate, weight))
        if self._first_t is None:
            self._first_t = t_s
        if t_s - self._first_t < self.block_s:
            return                                  # the track's start
        if self._sums is None or self._sums.shape[1] != r.size:
            self._block_start, self._sums = t_s, np.zeros((5, r.size))
        elif t_s - self._block_start >= self.block_s:
            self._blocks.append(self._sums)
            self._block_start, self._sums = t_s, np.zeros((5, r.size))
        ok = np.isfinite(r) & np.isfinite(g) & np.isfinite(w) & (w > 0)
        w, g, r = np.where(ok, w, 0.0), np.where(ok, g, 0.0), np.where(ok, r, 0.0)
        self._sums += np.array([w, w * g, w * r, w * g * r, w * g * g])

    def result(self) -> ClockOffset | None:
        """The offset from the closed blocks, or None before MIN_BLOCKS blocks carried motion."""
        if len(self._blocks) < self.MIN_BLOCKS:
            return None
        B = np.array(self._blocks)                  # (blocks, 5, components)
        w, wg, wr, wgr, wgg = B.sum(axis=0)
        seen = w > 0
        g_mean = np.where(seen, wg / np.where(seen, w, 1.0), 0.0)
        r_mean = np.where(seen, wr / np.where(seen, w, 1.0), 0.0)
        # per block: sum of w (g - g_mean)^2 and w (g - g_mean)(r - r_mean), the run's means
        bw, bwg, bwr, bwgr, bwgg = (B[:, i] for i in range(5))
        s_gg = (bwgg - 2 * g_mean * bwg + g_mean ** 2 * bw).sum(axis=1)
        s_gr = (bwgr - g_mean * bwr - r_mean * bwg + g_mean * r_mean * bw).sum(axis=1)
        moving = s_gg > self.MIN_BLOCK_INFORMATION
        k = int(moving.sum())
        if k < self.MIN_BLOCKS:
            return None
        offset = s_gr.sum() / s_gg.sum()
        e = (s_gr - offset * s_gg)[moving]
        sigma = float(np.sqrt(k / (k - 1) * np.sum(e * e)) / s_gg.sum())
        threshold = student_t.ppf(1 - self.risk / 2, k - 1)
        return ClockOffset(float(offset), sigma, k, bool(abs(offset) > threshold * sigma))
