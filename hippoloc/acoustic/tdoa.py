"""From audio to TDOAs (thesis 3.2, eq. 3.17), with the slot schedule tracked over time.

The beacons send the same burst one after another, beacon ``order[(k + shift) % N]`` in slot k
of length T (the schedule). The receiver cuts one window per slot, at the tracked slot start
minus a margin for the propagation delays, and gets the TDOA of the two beacons of
consecutive slots (or of the next slot that was heard) from

    tau = (arrival in window k') - (arrival in window k) + (window spacing) - (k' - k) T'

where T' is the slot period in the receiver's clock. T' differs from T by the relative clock
drift; it is tracked from the cycle closure (over a full cycle the TDOAs sum to zero for a
receiver that stands still), so drift never accumulates into the windows or the TDOAs.

Two ways to get the arrival difference:

- ``xcorr`` (the thesis): cross-correlation of consecutive windows with real FFTs (eq. 3.17),
  each window's FFT computed once and used for both of its pairs; optionally PHAT-weighted
  over the burst band. The peak is sought only where the geometry allows,
  |tau| <= d_ij / c + clock tolerance. With ``direct_path`` the earliest peak above half the
  highest is taken instead of the highest.
- ``known`` (beyond the thesis): the burst is known (generated from the schedule's seed), so
  each window is matched-filtered into an estimate of its impulse response and the earliest
  arrival above half the strongest, i.e. the direct path, gives the arrival time.
  Reverberation only ever comes later, so it cannot move it. With an echo model (the
  surface echo's extra delay and gain from the geometry and the depth sensor), the direct
  path and the echo are fitted jointly: the matched filter output is combined with itself
  shifted by the echo delay.

Sub-sample peak positions come from a parabola through the three samples at the peak.
Every TDOA carries a quality figure (normalized correlation peak, 0..1); TDOAs that are poor,
outside the recent confidence interval of their pair, from clipped or silent slots, are
flagged and not used.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import scipy.fft

from .audio import AudioRecording
from .drift import EmissionLog

MODES = ("xcorr", "known")
BATCH = 32   # windows per batched FFT


@dataclass(frozen=True)
class TdoaSettings:
    mode: str = "known"
    phat: bool = False
    direct_path: bool = True
    # xcorr: the earliest peak above peak_fraction instead of the highest. On pyroomacoustics
    # rooms (studies/room_family.py) the highest was far better in every reverberant member
    # (walls 0.24: 0.58 cm against 55 cm; walls 0.58: 8.3 against 189 cm)
    xcorr_direct_path: bool = False
    # known mode, envelope detector: the matched filter output taken apart into paths (CLEAN)
    # before the direct path is chosen, instead of the earliest envelope peak
    clean: bool = True
    clock_tolerance_s: float = 2e-4       # added to d_ij / c in the lag search
    margin_s: float = 5e-4                # window guard beyond the largest delay spread
    min_quality: float = 0.15             # below: the TDOA is flagged poor and not used (xcorr)
    min_quality_known: float = 0.05       # the same for the known-burst mode's normalized peak
    sigma_floor_s: float = 1e-6           # smallest noise the filter is told a TDOA has ...
    sigma_floor_m: float = 8e-4           # ... and as path length (motion and skew errors scale
                                          # with 1 / c, so in air this floor is the larger)
    history: int = 9                      # TDOAs per pair in the confidence interval
    reject_sigmas: float = 5.0
    max_speed_m_per_s: float = 0.25       # receiver speed allowed for in the interval
    peak_fraction: float = 0.5            # direct path: earliest peak above this share of the highest
    known_peak_fraction: float = 0.5      # the same in the known-burst mode's envelope
    clip_fraction: float = 1e-3           # share of samples at full scale that marks a slot clipped
    track_arrivals: bool = True           # known mode: gate the direct path by the prediction
    gate_s: float = 1.5e-4                # half width of that gate (22 cm of path in water)
    gate_release_slots: int = 3           # poor slots in the gate in a row before it is released
    drift_gain: float = 0.03              # per-cycle gain of the slot-period tracker (slow: the
                                          # closure also carries the receiver's motion, which averages out)
    batch_windows: int = BATCH            # windows per batched FFT: fewer when live, since a
                                          # TDOA waits for its whole batch (32 slots = 2.4 s)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")


@dataclass
class TdoaMeasurement:
    t_s: float          # time of the later burst's energy centroid at the receiver (see centroid_s)
    slot: int           # slot index of the later burst
    prev_slot: int
    i: int              # beacon index of the earlier slot
    j: int              # beacon index of the later slot: tau = t_j - t_i
    tau_s: float
    sigma_s: float
    quality: float
    flag: str = "ok"    # ok, poor, outlier, clipped, silent


@dataclass
class ExtractorStats:
    slots: int = 0
    silent_slots: int = 0
    clipped_slots: int = 0
    tdoas: int = 0
    poor: int = 0
    outliers: int = 0
    # which direct-path detector ran (known mode: once, from the burst; xcorr: per batch, from
    # the pairs' spectrum) and the evidence: the largest side peak of the correlation's shape
    detector: str = ""
    side_peak: float | None = None
    envelope_batches: int = 0
    raw_batches: int = 0
    closures: int = 0              # cycle closures the slot-period tracker took
    closures_implausible: int = 0  # ... refused: a drift far beyond what two crystals have
    closures_at_bound: int = 0     # ... that left the period at the bound (MAX_DRIFT_PPM)
    arrivals_before_gate: int = 0  # direct paths taken before the tracking gate (_first_arrival)
    gates_released: int = 0        # beacons searched ungated again after poor slots in the gate


# The beacons' and the receiver's clocks are crystals, each within +-100 ppm of nominal: their
# relative drift is within +-200 ppm. The tracked period is kept within that bound (it ran to
# -8020 ppm in a reverberant room, following biased TDOAs), and a cycle closure implying three
# times as much is refused outright as biased TDOAs (a reflection taken for the direct path, a
# wrong schedule), not a drift.
MAX_DRIFT_PPM = 200.0
DRIFT_WARN_SHARE = 0.2     # cycles at the bound or refused beyond this share: said (replay)


def drift_implausible(closures: int, refused: int, at_bound: int) -> bool:
    """The clock-drift tracker spent more than DRIFT_WARN_SHARE of its cycles at its bound or
    refusing closures: the drift it would follow is one no pair of crystals has."""
    return bool(closures) and refused + at_bound > DRIFT_WARN_SHARE * closures


# The direct path is the earliest local maximum above peak_fraction of the strongest. On the raw
# correlation that rule holds only where the correlation's own shape (the burst's
# autocorrelation) has no side peak near that share: a thesis burst's first carrier cycle sat at
# 0.501 of the main peak, so the rule took it (94 us, 14 cm early) while a bandwidth threshold
# (0.35 of the centre) said "wide-band". The envelope has no cycle peaks and works for any burst;
# the raw correlation (half the cost) is kept for shapes whose every side peak is below this
# share of the fraction, a margin that noise and a room's echoes do not cross.
RAW_SIDE_PEAK_MARGIN = 0.7

# CLEAN (known mode, envelope detector): a narrow-band burst's correlation lobe is wide (the
# thesis' burst: ~0.3 ms, 45 cm of path), so the direct path and the first reflections merge in
# the envelope and its "earliest peak above half" lands on their sum, late, or on a carrier
# cycle of it (pyroomacoustics, walls 0.84: TDOA errors in steps of ~190 us). The output is
# taken apart into paths instead: the strongest is found, its share (the burst's own analytic
# autocorrelation, scaled and shifted to it) subtracted, and so on, until what is left is below
# CLEAN_STOP of the first; the direct path is then the earliest path of at least CLEAN_FRACTION
# of the strongest (in the tracking gate once there is one). The surface echo is one of those
# paths (no echo model needed: a path is fitted only where the recording shows one).
CLEAN_MAX_PATHS = 12
CLEAN_STOP = 0.15
CLEAN_FRACTION = 0.3
CLEAN_LOBES = 3.0           # the template's half width, in envelope widths (1 / bandwidth)


def envelope_from_side_peak(settings: "TdoaSettings") -> float:
    """The side-peak share from which the envelope detector runs (RAW_SIDE_PEAK_MARGIN)."""
    return RAW_SIDE_PEAK_MARGIN * settings.peak_fraction


def side_peak_ratio(power: np.ndarray, win: int) -> float:
    """The largest positive local maximum of the autocorrelation of a signal with half-spectrum
    power ``power`` (length win // 2 + 1) outside its main lobe, as a share of the main peak;
    1.0 for a shape with no main lobe at all (no zero crossing)."""
    ac = scipy.fft.irfft(np.asarray(power, np.float64), win)
    if not ac[0] > 0:
        return 1.0
    half = ac[: win // 2] / ac[0]
    below = np.flatnonzero(half <= 0.0)
    if not below.size:
        return 1.0
    seg = half[below[0]:]
    if seg.size < 3:
        return 0.0
    mid = seg[1:-1]
    peaks = mid[(mid >= seg[:-2]) & (mid >= seg[2:]) & (mid > 0)]
    return float(peaks.max()) if peaks.size else 0.0


def fft_size(n: int) -> int:
    """The smallest 2^k or 3 * 2^k >= n: pocketfft's fastest lengths (a 5-smooth length such as
    8000 takes about twice as long as 8192 here)."""
    p = 1 << max(int(np.ceil(np.log2(n))), 1)
    return min(p, 3 * p // 4) if 3 * p // 4 >= n else p


def envelope_phase(x: np.ndarray, fs: float, slot_s: float, burst_s: float) -> float:
    """Start of the bursts within a slot (s), from the signal energy folded modulo the slot:
    the burst_s-long stretch of most energy."""
    n_slot = int(round(slot_s * fs))
    k = x.size // n_slot
    if k < 2:
        raise ValueError("need at least two slots of audio to find the schedule")
    e = (x[: k * n_slot].astype(np.float64) ** 2).reshape(k, n_slot).sum(0)
    nb = int(round(burst_s * fs))
    c = np.concatenate([[0.0], np.cumsum(np.concatenate([e, e]))])
    energy = c[nb: nb + n_slot] - c[:n_slot]
    return float(np.argmax(energy) / fs)


PHASE_SEARCH_SPREADS = 3.0     # burst_phase looks back this many beacon delay spreads


def burst_phase(x: np.ndarray, fs: float, slot_s: float, burst: np.ndarray, spread_s: float,
                narrowband: bool) -> float:
    """Blind schedule search with a known burst: the phase (s, modulo the slot) of the earliest
    arrival. The matched filter's envelope, folded modulo the slot over the audio given, has one
    peak per beacon at (slot start + its delay); the earliest significant one within the delay
    spread before the highest is the phase. Unlike the energy envelope this finds gapless
    schedules, where the energy is the same all through the slot. "Within the delay spread"
    is within PHASE_SEARCH_SPREADS of it (a reflection can be the strongest arrival)."""
    n_slot = int(round(slot_s * fs))
    nb = burst.size
    k = (x.size - nb) // n_slot
    if k < 2:
        raise ValueError("need at least two slots of audio to find the schedule")
    n = k * n_slot
    nfft = fft_size(n + nb)
    z = scipy.fft.irfft(scipy.fft.rfft(x[: n + nb - 1].astype(np.float64), nfft)
                        * np.conj(scipy.fft.rfft(burst.astype(np.float64), nfft)), nfft)[:n]
    if narrowband:
        from scipy.signal import hilbert

        z = np.abs(hilbert(z))
    folded = (z.reshape(k, n_slot) ** 2).sum(0)
    top = int(np.argmax(folded))
    # In a reverberant tank the strongest arrival may be a reflection, whose path exceeds the
    # direct one by up to about twice the tank's diagonal (the beacons' spread its proxy):
    # walls 0.95 (pyroomacoustics, 4 x 3 x 1.5 m) 6.5 ms after the first direct path, which a
    # search over the spread alone missed (5.5 ms late, the replay 90 cm off). So the search
    # goes back three spreads; the folded envelope's decayed tails and a wide-band burst's
    # sidelobes stay far below half of its peak there (0.02-0.05 measured).
    span = int(np.ceil(PHASE_SEARCH_SPREADS * spread_s * fs)) + 1
    idx = (top - span + np.arange(span + 1)) % n_slot           # the spread before the peak
    seg = folded[idx]
    thresh = 0.5 * folded[top]
    cand = np.flatnonzero((seg[1:-1] >= thresh) & (seg[1:-1] >= seg[:-2]) & (seg[1:-1] >= seg[2:])) + 1
    pick = int(idx[cand[0]]) if cand.size else top
    return pick / fs


def pair_phase(x: np.ndarray, fs: float, slot_s: float, max_lag_s: float, max_pairs: int = 24) -> float:
    """Blind schedule search without the burst, for schedules with little or no gap between
    bursts (where the energy envelope is flat): the phase at which windows of one slot, cut
    back to back, correlate best with their neighbours. A window that straddles a slot boundary
    holds two beacons' bursts and its correlation with the next splits into two peaks, so the
    mean normalized peak is highest with windows on the slots (to within the delay spread).
    Coarse scan in 1 ms steps, then 0.1 ms around the best."""
    n_slot = int(round(slot_s * fs))
    k = min(x.size // n_slot - 1, max_pairs + 1)
    if k < 3:
        raise ValueError("need at least four slots of audio to find the schedule")
    nfft = fft_size(2 * n_slot)
    L = int(np.ceil(max_lag_s * fs)) + 1
    x = x.astype(np.float64)

    def score(phase_s: float) -> float:
        o = int(round(phase_s * fs))
        W = x[o: o + k * n_slot].reshape(k, n_slot)
        F = scipy.fft.rfft(W, nfft, axis=1)
        R = scipy.fft.irfft(np.conj(F[:-1]) * F[1:], nfft, axis=1)
        peak = np.concatenate([R[:, -L:], R[:, :L + 1]], axis=1).max(axis=1)
        e = np.einsum("ij,ij->i", W, W)
        return float(np.mean(peak / np.sqrt(e[:-1] * e[1:] + 1e-30)))

    coarse = np.arange(0, slot_s, 1e-3)
    best = coarse[int(np.argmax([score(p) for p in coarse]))]
    fine = best + np.arange(-1e-3, 1.0001e-3, 1e-4)
    best = fine[int(np.argmax([score(p % slot_s) for p in fine]))]
    return float(best % slot_s)


LEARN_CYCLES = 12          # schedule cycles of audio the burst is learned from


def learned_burst(x: np.ndarray, fs: float, slot_s: float, burst_s: float, gapless: bool,
                  max_lag_s: float, phase_s: float | None = None, iterations: int = 3) -> np.ndarray:
    """The beacons' burst learned from the recording (they all send the same one): slots cut
    at the schedule's phase (given, or found by pair correlation on gapless schedules, by the
    energy envelope otherwise), each aligned to the running mean by the peak of its
    cross-correlation within the delay spread (to a sample, then a sub-sample phase ramp), and
    averaged. The delays differ from slot to slot by at most the spread, so the mean is the
    burst as it leaves the beacons up to a common delay, which no TDOA sees. Unit RMS."""
    n = int(round(slot_s * fs))
    nb = int(round(burst_s * fs))
    if phase_s is None:
        phase_s = pair_phase(x, fs, slot_s, max_lag_s) if gapless else envelope_phase(x, fs, slot_s, burst_s)
    o = int(round(phase_s * fs))
    k = (x.size - o) // n - 1
    if k < 4:
        raise ValueError("need at least five slots of audio to learn the burst")
    segs = x[o: o + k * n].astype(np.float64).reshape(k, n)[:, :nb]
    nfft = fft_size(2 * nb)
    S = np.fft.rfft(segs, nfft, axis=1)
    f = np.fft.rfftfreq(nfft)
    lag_max = int(np.ceil(max_lag_s * fs)) + 2
    template = S[0].copy()
    for _ in range(iterations):
        r = np.fft.irfft(S * np.conj(template)[None], nfft, axis=1)
        lags = np.concatenate([np.arange(0, lag_max + 1), np.arange(-lag_max, 0)])
        vals = np.concatenate([r[:, :lag_max + 1], r[:, -lag_max:]], axis=1)
        best = np.argmax(vals, axis=1)
        y0 = vals[np.arange(k), np.clip(best - 1, 0, vals.shape[1] - 1)]
        y1 = vals[np.arange(k), best]
        y2 = vals[np.arange(k), np.clip(best + 1, 0, vals.shape[1] - 1)]
        den = y0 - 2 * y1 + y2
        frac = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
        shift = lags[best] + frac                       # each slot's delay against the template
        aligned = S * np.exp(2j * np.pi * f[None] * shift[:, None])
        template = aligned.mean(axis=0)
    burst = np.fft.irfft(template, nfft)[:nb]
    return burst / np.sqrt(np.mean(burst**2))


MATCH_SECONDS = 2.0     # the burst check's share of the recording (bursts.burst_match)


class TdoaExtractor:
    """Streams TDOAs out of an audio recording (see the module docstring)."""

    def __init__(self, rec: AudioRecording, slot_s: float, burst_s: float, n_beacons: int,
                 beacons_m: np.ndarray, sound_speed: float, settings: TdoaSettings,
                 burst: np.ndarray | None = None, schedule_start_s: float | None = None,
                 shift: int = 0, burst_band_hz: tuple[float, float] | None = None,
                 echo_model: Callable[[int, float], tuple[float, float]] | None = None,
                 range_of: Callable[..., float | None] | None = None,
                 learn_burst: bool = False):
        self.rec = rec
        self.fs = rec.sample_rate_hz
        self.T = slot_s
        self.period = slot_s                    # T', tracked
        self.burst_s = burst_s
        # A TDOA is stamped at the later burst's energy centroid, not its start: a correlation
        # peak measures the delay averaged over the burst's energy, so for a moving receiver
        # it is the range at that instant (with the thesis' 75 ms bursts at 0.1 m/s the start
        # is 3.8 mm off, as much as the whole error budget in a clean room)
        self.centroid_s = 0.5 * burst_s
        self.n = n_beacons
        self.beacons = np.asarray(beacons_m, float)
        self.c = sound_speed
        self.s = settings
        self.shift = shift
        self.echo_model = echo_model
        self.range_of = range_of
        self.sigma_floor_s = max(settings.sigma_floor_s, settings.sigma_floor_m / sound_speed)
        d = np.linalg.norm(self.beacons[:, None] - self.beacons[None], axis=2)
        self.max_lag_s = d / self.c + settings.clock_tolerance_s     # per pair
        spread = float(d.max()) / self.c
        self.max_spread_s = spread
        # Where slot k's burst can arrive, relative to the tracked slot time: from
        # arrival_lo_s after it to burst + arrival_hi_s. With the schedule's start known (or
        # found as the earliest arrival with the burst known), arrivals come 0 .. spread after
        # it. Without the burst, the start is found from the energy envelope (the burst-long
        # stretch of most energy, which reverberation pulls later than the direct paths' onset:
        # 5 ms in the bundled reverberant tank, twice the spread, so a quarter burst more is
        # allowed before it), or on gapless schedules from the pair correlation (to within the
        # spread either way).
        self.gapless = (slot_s - burst_s) < 0.1 * slot_s
        self.blind = schedule_start_s is None
        if not self.blind or (settings.mode == "known" and (burst is not None or learn_burst)):
            self.arrival_lo_s, self.arrival_hi_s = 0.0, spread
        elif self.gapless:
            self.arrival_lo_s, self.arrival_hi_s = -spread, spread
        else:
            self.arrival_lo_s, self.arrival_hi_s = -(spread + 0.25 * burst_s), spread
        m = settings.margin_s
        self.margin = m - self.arrival_lo_s
        post = self.arrival_hi_s + m
        self.win = fft_size(int(np.ceil((burst_s + self.margin + post) * self.fs)))
        # A window never takes in a neighbour's burst: where the guard between bursts is
        # shorter than the delay spread (the thesis' gapless schedule), the part of the window
        # the previous slot's burst can still reach, and the part the next slot's burst can
        # already reach, are zeroed. (Within the slot the burst loses at most the spread at
        # each end; the TDOA comes from what both windows of a pair keep.)
        keep_lo = max(-self.margin, burst_s - slot_s + self.arrival_hi_s + m)
        keep_hi = min(burst_s + post, slot_s + self.arrival_lo_s - m)
        lo_n = int(np.ceil((keep_lo + self.margin) * self.fs))
        hi_n = int(np.floor((keep_hi + self.margin) * self.fs))
        self.keep = None if lo_n <= 0 and hi_n >= self.win else (max(lo_n, 0), min(hi_n, self.win))
        self.phase = schedule_start_s
        self.burst_match: float | None = None       # known mode: bursts.burst_match on the start
        self._match_filters = None
        self._match_windows = 0
        self.t_origin: float | None = None      # time of the recording's first sample
        self.stats = ExtractorStats()
        self._burst = None
        self.learn = learn_burst
        if settings.mode == "known":
            if burst is None and not learn_burst:
                raise ValueError("known-burst mode needs the burst")
            if burst is not None:
                self._set_burst(burst)
        f = np.fft.rfftfreq(self.win, 1 / self.fs)
        lo, hi = burst_band_hz or (0.0, self.fs / 2)
        self.band = ((f >= lo) & (f <= hi)).astype(np.float32)
        self._hist: dict[tuple[int, int], deque] = {}
        self._pending: dict[tuple[int, int], list] = {}
        self._offsets: deque = deque(maxlen=4 * n_beacons)   # emission offsets for the gate
        self._leads: dict = {}             # beacon -> whether its last slots had a path before the gate
        self._poor_in_gate: dict = {}      # beacon -> its consecutive slots with no arrival in the gate
        self._released: set = set()        # beacons searched ungated until they meet the gate again
        self._recent: deque = deque(maxlen=n_beacons)   # consecutive TDOAs for the cycle closure
        self.emissions = EmissionLog()     # the usable arrivals, for the run's drift (drift.py)
        self._closures_used = 0
        self.period_closures: list[float] = []      # each accepted closure's own period estimate

    def _set_burst(self, burst: np.ndarray) -> None:
        """The known-burst mode's matched filter and what follows from the burst's spectrum."""
        self._burst = burst
        self.burst_spec = np.conj(scipy.fft.rfft(burst.astype(np.float32), self.win))
        energy = burst.astype(np.float64) ** 2
        self.burst_norm = float(np.sqrt(energy.sum()))
        self.centroid_s = float(np.sum(np.arange(burst.size) * energy) / max(energy.sum(), 1e-300)) / self.fs
        self.burst_ac = scipy.fft.irfft(np.abs(self.burst_spec.astype(np.complex128)) ** 2, self.win)
        power = np.abs(self.burst_spec) ** 2
        f = np.fft.rfftfreq(self.win, 1 / self.fs)
        self.carrier_hz = float((f * power).sum() / power.sum())
        bandwidth = float(np.sqrt(((f - self.carrier_hz) ** 2 * power).sum() / power.sum()))
        # The detector from the burst's own autocorrelation (RAW_SIDE_PEAK_MARGIN): a burst
        # whose correlation has carrier-cycle peaks near the direct-path share is searched on
        # the envelope; one with a sharp peak on the real matched filter output (half the cost)
        self.narrowband = self._decide_detector(power)
        self.bandwidth_hz = bandwidth
        if self.narrowband:
            # CLEAN's template: the burst's analytic autocorrelation, 1 at lag 0, lags -H..H
            aa = self._analytic(power.astype(np.complex128), np.complex128)
            aa /= aa[0].real
            half = min(int(np.ceil(CLEAN_LOBES / max(bandwidth, 1.0) * self.fs)), self.win // 2 - 1)
            self._clean_half = half
            self._clean_template = np.concatenate([aa[-half:], aa[:half + 1]])     # lag -half .. half

    def _decide_detector(self, power: np.ndarray) -> bool:
        """True (envelope) where the correlation shape of this half-spectrum power has a side
        peak of at least envelope_from_side_peak; the evidence goes into the stats."""
        side = side_peak_ratio(power, self.win)
        narrow = side >= envelope_from_side_peak(self.s)
        self.stats.side_peak = side
        self.stats.detector = "envelope" if narrow else "raw"
        return narrow

    def beacon_of(self, slot: int) -> int:
        return (slot + self.shift) % self.n

    # -- windows -----------------------------------------------------------------------
    def _windows(self, block_frames: int = 1 << 16) -> Iterator[tuple[int, int, np.ndarray]]:
        """(slot k, first sample, window samples) for every slot fully inside the recording.
        Slot starts advance by the tracked period one slot at a time, so a change of the
        period estimate moves later windows gradually, never by a jump."""
        buf = np.empty(0, np.float32)
        buf_start = 0
        k = 0
        slot_t = None
        for blk in self.rec.iter_blocks(block_frames):
            if self.t_origin is None:
                # sample 0's time: TDOAs are stamped on the recording's (or the live run's)
                # clock, shared with the other sources, not on a count from the first sample
                self.t_origin = blk.t0_s
            buf = np.concatenate([buf, blk.samples])
            if self._burst is None and self.learn:
                if buf.size < LEARN_CYCLES * self.n * self.T * self.fs:
                    continue
                self._set_burst(learned_burst(buf, self.fs, self.T, self.burst_s, self.gapless,
                                              float(self.max_lag_s.max()), self.phase))
            if self.phase is None:
                if buf.size < 4 * self.n * self.T * self.fs:
                    continue
                self.phase = self._find_phase(buf)
            if slot_t is None:
                slot_t = self.phase
            while True:
                start = int(round((slot_t - self.margin) * self.fs))
                if start < buf_start:           # before the recording began
                    k += 1
                    slot_t += self.period
                    continue
                if start + self.win > buf_start + buf.size:
                    break
                off = start - buf_start
                w = buf[off:off + self.win]
                if self.keep is not None:
                    w = w.copy()
                    w[: self.keep[0]] = 0.0
                    w[self.keep[1]:] = 0.0
                yield k, start, w
                k += 1
                slot_t += self.period
            # keep a slot of slack: the period estimate may still shrink a little
            keep_from = int(round((slot_t - self.margin - self.T) * self.fs)) - buf_start
            if keep_from > 0:
                buf = buf[keep_from:]
                buf_start += keep_from

    def _check_burst(self, specs: np.ndarray) -> None:
        """bursts.burst_match over the slot windows of the first two seconds, from the
        windows' spectra the chain computes anyway (on the whole 2 s of audio at once it cost
        twice the rest of a known-burst replay, bench_tdoa)."""
        from .bursts import burst_match, match_peaks, match_spectra

        if self._match_filters is None:
            self._match_filters = match_spectra(self._burst, self.win)
            self._match_peaks = np.zeros(self._match_filters.shape[0])
        valid = max(self.win - self._burst.size + 1, 1)
        self._match_peaks = np.maximum(self._match_peaks,
                                       match_peaks(specs, self._match_filters, valid))
        self._match_windows += specs.shape[0]
        self.burst_match = burst_match(self._match_peaks)

    def _find_phase(self, buf: np.ndarray) -> float:
        """The schedule's phase from the first cycles of audio (see the window margins)."""
        x = buf[: int(8 * self.n * self.T * self.fs)]
        if self.s.mode == "known" and self._burst is not None:
            return burst_phase(x, self.fs, self.T, self._burst, self.max_spread_s, self.narrowband)
        if self.gapless:
            return pair_phase(x, self.fs, self.T, float(self.max_lag_s.max()))
        return envelope_phase(x, self.fs, self.T, self.burst_s)

    # -- per window --------------------------------------------------------------------
    def _peak(self, r: np.ndarray, lo: int, hi: int) -> tuple[float, float] | None:
        """Sub-sample position (in samples, relative index) and height of the chosen peak of
        r over lags lo..hi (inclusive; negative lags wrap)."""
        lags = np.arange(lo, hi + 1)
        vals = np.concatenate([r[lo:], r[:hi + 1]]) if lo < 0 else r[lo:hi + 1]
        top = int(np.argmax(vals))
        if self.s.direct_path:
            # earliest local maximum above the share of the highest
            thresh = self.s.peak_fraction * vals[top]
            cand = np.flatnonzero((vals[1:-1] >= thresh) & (vals[1:-1] >= vals[:-2]) & (vals[1:-1] >= vals[2:])) + 1
            if cand.size:
                top = int(cand[0])
        if top == 0 or top == vals.size - 1:
            return None
        y0, y1, y2 = vals[top - 1], vals[top], vals[top + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
        return float(lags[top] + frac), float(y1 + 0.25 * (y0 - y2) * frac)

    def _arrival(self, spec: np.ndarray, k: int, t_window: float) -> tuple[float, float] | None:
        """Known-burst mode: direct-path arrival (samples into the window) and its normalized
        peak height.

        The matched filter output is formed as an analytic signal: its envelope finds the
        direct path (the earliest envelope peak above ``peak_fraction`` of the strongest, at
        most the largest delay spread before it), free of the carrier's cycle ambiguity that
        makes a narrow-band burst's correlation peaks one period apart; the carrier peak nearest
        to the envelope peak then gives the fine time. With an echo model, the two-path
        template (direct path, then the surface echo ``delay`` later with relative pressure
        ``-gain``) is tried too and kept when its normalized peak is higher: where there is no
        echo the single path wins.
        """
        product = spec * self.burst_spec
        if self.narrowband:
            z = self._analytic(product)
        else:
            z = scipy.fft.irfft(product, self.win, workers=1)
        valid = max(self.win - int(round(self.burst_s * self.fs)) + 1, 3)  # lags where the burst fits
        beacon = self.beacon_of(k)
        predicted = self._gate(k, t_window, valid)
        gate = None if beacon in self._released else predicted
        cleaned = self.narrowband and self.s.clean and self.s.direct_path
        if cleaned:
            best = self._clean_arrival(z, valid, gate, beacon)
        else:
            best = self._envelope_arrival(z, valid, gate) if self.narrowband else self._peak(z, *(gate or (0, valid - 1)))
        if best is not None:
            best = (best[0], best[1] / self.burst_norm)
        self._release_gate(beacon, predicted, best)
        if self.echo_model is not None and not cleaned:
            delay_s, gain = self.echo_model(beacon, t_window)
            # an echo further behind than a few correlation widths cannot move the direct peak
            if 0 < delay_s < 1.5 / self.bandwidth_hz and gain != 0:
                shift = delay_s * self.fs
                n = np.arange(z.size, dtype=np.float64)
                later = np.interp(n + shift, n, z.real, right=0.0)
                if self.narrowband:
                    later = later + 1j * np.interp(n + shift, n, z.imag, right=0.0)
                z2 = z - gain * later
                ac_d = float(np.interp(shift, n, self.burst_ac))
                norm = np.sqrt(max(self.burst_ac[0] * (1 + gain**2) - 2 * gain * ac_d, 1e-30))
                two = self._envelope_arrival(z2, valid, gate) if self.narrowband else self._peak(z2, *(gate or (0, valid - 1)))
                if two is not None and (best is None or two[1] / norm > best[1]):
                    best = (two[0], two[1] / norm)
        if best is not None and self.range_of is not None:
            r = self.range_of(self.beacon_of(k), t_window)
            if r is not None and best[1] * self.burst_norm > 0:
                # where this slot's emission sat in the window: tracked for the gate
                self._offsets.append(best[0] / self.fs - self.margin - r / self.c)
        return best

    def _release_gate(self, beacon: int, gate, best) -> None:
        """A tracking gate put where the estimate is wrong holds no direct path: the beacon's
        arrivals are poor there, no TDOA of it reaches the localizer, and nothing corrects the
        estimate (walls 0.95, seed 8: from the fourth second two beacons' slots poor for the
        rest of the run, the estimate 0.9 m off along the one pair left). After
        ``gate_release_slots`` such slots in a row the beacon is searched ungated, as before
        the estimate existed, until its arrival falls inside the predicted gate again."""
        if gate is None or not self.s.gate_release_slots:
            self._released.discard(beacon)
            return
        if beacon in self._released:
            if best is not None and gate[0] <= best[0] <= gate[1]:
                self._released.discard(beacon)
                self._poor_in_gate[beacon] = 0
            return
        floor = self.s.min_quality_known
        poor = best is None or best[1] < floor
        n = self._poor_in_gate.get(beacon, 0) + 1 if poor else 0
        self._poor_in_gate[beacon] = n
        if n >= self.s.gate_release_slots:
            self._released.add(beacon)
            self.stats.gates_released += 1

    def _gate(self, k: int, t_window: float, valid: int):
        """Once the localizer has a position, the direct path of slot k is expected at the
        tracked emission offset plus the predicted range over c: search only within
        ``gate_s`` of that (a tracking gate), so that a reflection stronger than a direct
        path weakened by the surface echo cannot be taken for it."""
        if not self.s.track_arrivals or self.range_of is None or len(self._offsets) < 2 * self.n:
            return None
        r = self.range_of(self.beacon_of(k), t_window)
        if r is None:
            return None
        offset = float(np.median(self._offsets))
        centre = (self.margin + offset + r / self.c) * self.fs
        half = self.s.gate_s * self.fs
        lo, hi = int(max(1, centre - half)), int(min(valid - 2, centre + half))
        return (lo, hi) if hi - lo >= 4 else None

    def _analytic(self, half_spectrum: np.ndarray, dtype=np.complex64) -> np.ndarray:
        """The analytic signal of a real signal given by its half spectrum (along the last
        axis; several rows at once)."""
        full = np.zeros(half_spectrum.shape[:-1] + (self.win,), dtype)
        n = half_spectrum.shape[-1]
        full[..., 0] = half_spectrum[..., 0]
        full[..., 1:n] = 2 * half_spectrum[..., 1:n]
        if self.win % 2 == 0:
            full[..., n - 1] = half_spectrum[..., n - 1]
        return scipy.fft.ifft(full, axis=-1, workers=1)

    def _envelope_arrival(self, z: np.ndarray, valid: int, gate=None) -> tuple[float, float] | None:
        env = np.abs(z[:valid])
        if gate is not None:
            lo_g, hi_g = gate
            top = lo_g + int(np.argmax(env[lo_g:hi_g + 1]))
        else:
            top = int(np.argmax(env))
        pick = top
        if self.s.direct_path:
            lo = max(0, top - int(np.ceil((self.max_spread_s + self.s.margin_s) * self.fs)))
            seg = env[lo:top + 1]
            thresh = self.s.known_peak_fraction * env[top]
            cand = np.flatnonzero((seg[1:-1] >= thresh) & (seg[1:-1] >= seg[:-2]) & (seg[1:-1] >= seg[2:])) + 1
            if cand.size:
                pick = lo + int(cand[0])
        if pick == 0 or pick >= valid - 1:
            return None
        t_env = pick + self._parabola(env[pick - 1], env[pick], env[pick + 1])
        # fine time: the carrier (real part) peak nearest to the envelope peak
        real = z.real
        c0 = int(round(t_env))
        half = max(2, int(round(0.5 * self.fs / max(self.carrier_hz, 1.0))))
        lo, hi = max(1, c0 - half), min(valid - 2, c0 + half)
        if hi > lo:
            local = lo + int(np.argmax(real[lo:hi + 1]))
            if 0 < local < valid - 1 and real[local] > 0:
                t = local + self._parabola(real[local - 1], real[local], real[local + 1])
                if abs(t - t_env) <= half:
                    return t, float(env[pick])
        return t_env, float(env[pick])

    def _clean_arrival(self, z: np.ndarray, valid: int, gate=None, beacon: int | None = None) -> tuple[float, float] | None:
        """The direct path of an analytic matched-filter output ``z`` by CLEAN (see
        CLEAN_MAX_PATHS): (arrival in samples into the window, its path's peak height)."""
        env = np.abs(z[:valid])
        if gate is not None:
            top = gate[0] + int(np.argmax(env[gate[0]:gate[1] + 1]))
        else:
            top = int(np.argmax(env))
        H = self._clean_half
        spread = int(np.ceil((self.max_spread_s + self.s.margin_s) * self.fs))
        lo, hi = max(0, top - spread - H), min(valid, top + H + 1)
        r = z[lo:hi].astype(np.complex128)
        n = r.size
        if n < 3:
            return None
        tpl = self._clean_template
        lags = np.arange(-H, H + 1, dtype=np.float64)

        def template_at(shifts):                    # the template between its lags
            return np.interp(shifts, lags, tpl.real) + 1j * np.interp(shifts, lags, tpl.imag)

        paths = []                                  # (position in r, complex gain)
        first = None
        for _ in range(CLEAN_MAX_PATHS):
            a = np.abs(r)
            k = int(np.argmax(a))
            if first is None:
                first = a[k]
            elif a[k] < CLEAN_STOP * first:
                break
            frac = self._parabola(a[k - 1], a[k], a[k + 1]) if 0 < k < n - 1 else 0.0
            # the template at the path's sub-sample position: r[k] = g * tpl(-frac)
            at0 = template_at(-frac)
            g = r[k] / at0 if abs(at0) > 1e-9 else r[k]
            paths.append((k + frac, g))
            j0, j1 = max(0, k - H), min(n, k + H + 1)
            r[j0:j1] -= g * template_at(np.arange(j0, j1) - k - frac)
        if not paths:
            return None
        # where the direct path may be: inside the tracking gate once there is one, else
        # within the delay spread before the strongest path; the earliest path there of at
        # least CLEAN_FRACTION of the strongest path there (paths taken apart: the direct path
        # is the strongest single path but for reflections that arrive together and merge)
        if gate is not None:
            region = (gate[0] - lo, gate[1] - lo)
        else:
            t_top = max(paths, key=lambda p: abs(p[1]))[0]
            region = (t_top - spread, t_top)
        inside = [p for p in paths if region[0] <= p[0] <= region[1]]
        if not inside:
            return None
        ref = max(abs(g) for _, g in inside)
        if gate is not None and beacon is not None:
            inside = self._first_arrival(paths, inside, region, ref, beacon)
        pos, g = min((p for p in inside if abs(p[1]) >= CLEAN_FRACTION * ref), key=lambda p: p[0])
        # the fine time: the carrier peak nearest to it of the output with the other paths
        # taken out (what is left plus this path alone)
        k = int(round(pos))
        j0, j1 = max(0, k - H), min(n, k + H + 1)
        alone = r[j0:j1] + g * template_at(np.arange(j0, j1) - pos)
        half = max(2, int(round(0.5 * self.fs / max(self.carrier_hz, 1.0))))
        c0 = k - j0
        a0, a1 = max(1, c0 - half), min(alone.size - 2, c0 + half)
        t = pos
        if a1 > a0:
            re = alone.real
            local = a0 + int(np.argmax(re[a0:a1 + 1]))
            if re[local] > 0:
                tc = local + self._parabola(re[local - 1], re[local], re[local + 1])
                if abs(tc - c0 - (pos - k)) <= half:
                    t = j0 + tc
        t_win = lo + t
        if t_win <= 0 or t_win >= valid - 1:
            return None
        return float(t_win), float(abs(g))

    def _first_arrival(self, paths, inside, region, ref: float, beacon: int):
        """The paths the direct path is chosen from, given a tracking gate: the gate's own, or,
        where a path before the gate is as strong as the direct-path rule asks of one
        (CLEAN_FRACTION of the gate's strongest) in this slot and in one of this beacon's two
        slots before, every path up to the gate's end. The direct path is the first to
        arrive: a gate with such a path before it, slot after slot, sits on a reflection
        (the estimate it was placed from is off, and the filter fed the reflection's TDOAs
        stays there). One such slot alone (a noise peak, the last slot's tail) leaves the
        gate's choice alone: taken at every slot, it moved image-source walls-0.95
        recordings from 1.2-2.2 cm to 29-104 cm. (Asking the lead to repeat to half a carrier
        period as well lost a pyroomacoustics walls-0.95 recording entirely, exit 2.)"""
        earlier = any(p[0] < region[0] and abs(p[1]) >= CLEAN_FRACTION * ref for p in paths)
        seen = self._leads.setdefault(beacon, deque(maxlen=2))
        steady = earlier and any(seen)
        seen.append(earlier)
        if not steady:
            return inside
        self.stats.arrivals_before_gate += 1
        return [p for p in paths if p[0] <= region[1]]

    @staticmethod
    def _parabola(y0: float, y1: float, y2: float) -> float:
        den = y0 - 2 * y1 + y2
        return 0.5 * (y0 - y2) / den if den < 0 else 0.0

    def run(self) -> Iterator[TdoaMeasurement]:
        """TDOAs in slot order. Windows are processed in batches of ``BATCH``: one batched FFT
        per step instead of one call per window (the per-call overhead was a third of the
        time); the slot-period tracker then acts a batch later, which its slow gain allows."""
        self._prev = None          # (k, start, spectrum, energy, arrival) of the last good window
        self._rms_hist = deque(maxlen=4 * self.n)
        # The tracking gate and the echo model need the localizer's latest estimate: with them
        # the batches are small, so that the estimate they use is at most a few slots old.
        # (a burst still to be learned may turn out narrow-band: small batches then too)
        narrow = self.narrowband if self._burst is not None else True
        per_window = self.s.mode == "known" and (narrow or self.echo_model is not None) \
            and self.range_of is not None
        size = min(4, self.s.batch_windows) if per_window else self.s.batch_windows
        batch = []
        for item in self._windows():
            batch.append(item)
            if len(batch) == size:
                yield from self._process(batch)
                batch = []
        if batch:
            yield from self._process(batch)

    def _process(self, batch) -> Iterator[TdoaMeasurement]:
        s = self.s
        X = np.stack([x for _, _, x in batch])
        energy = np.einsum("ij,ij->i", X, X, dtype=np.float64)
        hi_, lo_ = X.max(axis=1), X.min(axis=1)
        keep = []
        for r, (k, start, _) in enumerate(batch):
            self.stats.slots += 1
            rms = (energy[r] / X.shape[1]) ** 0.5
            hist = self._rms_hist
            med = sorted(hist)[len(hist) // 2] if len(hist) >= self.n else rms
            hist.append(rms)
            if rms < 0.25 * med or rms < 1e-6:     # quieter than the others, or no signal at all
                self.stats.silent_slots += 1
                continue
            if (hi_[r] >= 0.999 or lo_[r] <= -0.999) and \
                    np.count_nonzero(np.abs(X[r]) >= 0.999) > s.clip_fraction * X.shape[1]:
                self.stats.clipped_slots += 1
                keep.append(None)           # a clipped slot breaks the chain of pairs
                continue
            keep.append(r)
        rows = [r for r in keep if r is not None]
        if not rows:
            if None in keep:
                self._prev = None
            return
        specs = scipy.fft.rfft(X[rows], axis=1, workers=1)
        if s.mode == "known" and not self.learn and self._match_windows * self.T < MATCH_SECONDS:
            self._check_burst(specs)
        spec_of = {r: specs[i] for i, r in enumerate(rows)}
        arrivals = {}
        if s.mode == "known":
            arrivals = self._arrivals(batch, rows, specs, energy)
        # the chain of windows: each good window pairs with the last good one before it
        pairs = []
        prev = self._prev
        for r in keep:
            if r is None:
                prev = None
                continue
            k, start, _ = batch[r]
            if s.mode == "known" and arrivals.get(r) is None:
                continue
            cur = (k, start, spec_of[r], float(energy[r]), arrivals.get(r))
            if prev is not None and k - prev[0] <= self.n - 1 and \
                    self.beacon_of(k) != self.beacon_of(prev[0]):
                pairs.append((prev, cur))
            prev = cur
        self._prev = prev
        if s.mode == "known":
            for a, b in pairs:
                m = self._pair_known(a, b)
                if m is not None:
                    yield m
        elif pairs:
            yield from self._pairs_xcorr(pairs)

    def _arrivals(self, batch, rows, specs, energy) -> dict:
        """Known-burst mode: direct-path arrival (samples, normalized peak) of every window."""
        out = {}
        valid = max(self.win - int(round(self.burst_s * self.fs)) + 1, 3)
        if self.narrowband or self.echo_model is not None:
            for i, r in enumerate(rows):
                k, start, _ = batch[r]
                a = self._arrival(specs[i], k, self.t_origin + start / self.fs)
                out[r] = None if a is None else (a[0], a[1] / np.sqrt(energy[r]))
            self._log_emissions(batch, out)
            return out
        M = scipy.fft.irfft(specs * self.burst_spec, self.win, axis=1, workers=1)[:, :valid]
        picks, heights = self._peaks_rows(M)
        for i, r in enumerate(rows):
            if picks[i] is not None:
                out[r] = (picks[i], heights[i] / (self.burst_norm * np.sqrt(energy[r])))
        self._log_emissions(batch, out)
        return out

    def _log_emissions(self, batch, arrivals: dict) -> None:
        """Every arrival good enough for a TDOA, on the recording's clock, for the run's drift
        from the emission times (acoustic/drift.py)."""
        floor = self.s.min_quality_known
        for r, a in arrivals.items():
            if a is not None and a[1] >= floor:
                k, start, _ = batch[r]
                self.emissions.append(k, self.t_origin + (start + a[0]) / self.fs, self.beacon_of(k))

    def _peaks_rows(self, V: np.ndarray, allowed: np.ndarray | None = None, earliest: bool | None = None):
        """Row-wise ``_peak``: sub-sample position and height of the chosen peak of each row
        (the highest, or with ``earliest`` (default: ``direct_path``) the earliest local
        maximum above the share of the highest within the largest delay spread before it);
        ``allowed`` masks lags."""
        s = self.s
        W = V if allowed is None else np.where(allowed, V, -np.inf)
        top = np.argmax(W, axis=1)
        n_rows, n = W.shape
        rows = np.arange(n_rows)
        pick = top.copy()
        if s.direct_path if earliest is None else earliest:
            frac = s.known_peak_fraction if s.mode == "known" else s.peak_fraction
            thresh = frac * W[rows, top]
            mid = W[:, 1:-1]
            local = (mid >= thresh[:, None]) & (mid >= W[:, :-2]) & (mid >= W[:, 2:])
            span = int(np.ceil((self.max_spread_s + s.margin_s) * self.fs))
            idx = np.arange(1, n - 1)[None, :]
            local &= (idx >= (top - span)[:, None]) & (idx <= top[:, None])
            has = local.any(axis=1)
            first = np.argmax(local, axis=1) + 1
            pick = np.where(has, first, top)
        ok = (pick > 0) & (pick < n - 1)
        p = np.clip(pick, 1, n - 2)
        y0, y1, y2 = V[rows, p - 1], V[rows, p], V[rows, p + 1]   # unmasked: finite
        with np.errstate(invalid="ignore", divide="ignore"):
            den = y0 - 2 * y1 + y2
            frac_ = np.where((den < 0) & np.isfinite(den), 0.5 * (y0 - y2) / den, 0.0)
        pos = p + frac_
        height = y1 + 0.25 * (y0 - y2) * frac_
        return ([float(pos[i]) if ok[i] else None for i in range(n_rows)],
                [float(height[i]) for i in range(n_rows)])

    def _pair_known(self, a, b) -> TdoaMeasurement | None:
        ka, start_a, _, _, arr_a = a
        kb, start_b, _, _, arr_b = b
        i, j = self.beacon_of(ka), self.beacon_of(kb)
        spacing = (start_b - start_a) / self.fs - (kb - ka) * self.period
        tau = (arr_b[0] - arr_a[0]) / self.fs + spacing
        quality = min(arr_a[1], arr_b[1])
        if abs(tau) > self.max_lag_s[i, j]:
            quality = 0.0
        return self._finish(ka, kb, i, j, start_b, tau, quality)

    def _pairs_xcorr(self, pairs) -> Iterator[TdoaMeasurement]:
        s = self.s
        A = np.stack([a[2] for a, _ in pairs])
        B = np.stack([b[2] for _, b in pairs])
        cross = np.conj(A) * B
        plain = scipy.fft.irfft(cross, self.win, axis=1, workers=1)
        if s.phat:
            weighted = cross / (np.abs(cross) + 1e-20) * self.band
            R = scipy.fft.irfft(weighted, self.win, axis=1, workers=1)
        else:
            R = plain
        L = int(np.ceil((self.max_lag_s.max()) * self.fs)) + 3
        slab = np.concatenate([R[:, -L:], R[:, :L + 1]], axis=1)       # lags -L .. L
        lags = np.arange(-L, L + 1)
        info = []
        allowed = np.zeros(slab.shape, bool)
        for r, (a, b) in enumerate(pairs):
            i, j = self.beacon_of(a[0]), self.beacon_of(b[0])
            spacing = (b[1] - a[1]) / self.fs - (b[0] - a[0]) * self.period
            limit = self.max_lag_s[i, j]
            lo = (-limit - spacing) * self.fs - 1
            hi = (limit - spacing) * self.fs + 1
            allowed[r] = (lags >= lo) & (lags <= hi)
            info.append((i, j, spacing))
        narrow = self._narrowband_cross(cross)
        if narrow:
            self.stats.envelope_batches += 1
        else:
            self.stats.raw_batches += 1
        # the earliest peak is the direct path of a matched filter, not of a cross-correlation
        # of two reverberant slots, whose earliest peaks are cross terms (the direct path of
        # one against a reflection in the other): off by default (xcorr_direct_path)
        earliest = s.direct_path and s.xcorr_direct_path
        if narrow:
            picks, heights = self._envelope_peaks_rows(cross, slab, L, allowed, narrow, earliest)
        else:
            picks, heights = self._peaks_rows(slab, allowed, earliest)
        for r, (a, b) in enumerate(pairs):
            i, j, spacing = info[r]
            if picks[r] is None:
                continue
            lag = picks[r] - L
            height = heights[r] if not s.phat else float(plain[r, int(round(lag)) % self.win])
            quality = float(height / np.sqrt(a[3] * b[3]))
            m = self._finish(a[0], b[0], i, j, b[1], lag / self.fs + spacing, quality)
            if m is not None:
                yield m

    def _narrowband_cross(self, cross: np.ndarray) -> float:
        """The carrier (Hz, the pairs' spectral centre) when the correlation's shape, from the
        pairs' mean spectrum, has side peaks near the direct-path share (side_peak_ratio,
        RAW_SIDE_PEAK_MARGIN): its direct path is then found on the envelope; else 0."""
        power = np.abs(cross).mean(axis=0) * self.band
        total = float(power.sum())
        if total <= 0:
            return 0.0
        f = np.fft.rfftfreq(self.win, 1 / self.fs)
        centre = float((f * power).sum() / total)
        return max(centre, 1.0) if self._decide_detector(power) else 0.0

    def _envelope_peaks_rows(self, cross, slab, L, allowed, carrier_hz, earliest: bool = True):
        """Direct path of narrow-band correlations: the earliest envelope peak above
        ``peak_fraction`` of the highest (within the delay spread before it), then the carrier
        peak of the correlation nearest to it for the fine lag."""
        z = self._analytic(cross, np.complex128)
        zs = np.concatenate([z[:, -L:], z[:, :L + 1]], axis=1)
        env = np.abs(zs)
        # the envelope's pick, as _peaks_rows does it on the envelope
        env_pick, _ = self._peaks_rows(env, allowed, earliest)
        half = max(2, int(round(0.5 * self.fs / carrier_hz)))
        picks, heights = [], []
        for r, pe in enumerate(env_pick):
            if pe is None:
                picks.append(None)
                heights.append(0.0)
                continue
            c0 = int(round(pe))
            lo, hi = max(1, c0 - half), min(slab.shape[1] - 2, c0 + half)
            row = slab[r]
            local = lo + int(np.argmax(row[lo:hi + 1]))
            if not (0 < local < slab.shape[1] - 1):
                picks.append(None)
                heights.append(0.0)
                continue
            frac = self._parabola(row[local - 1], row[local], row[local + 1])
            picks.append(float(local + frac))
            heights.append(float(row[local]))
        return picks, heights

    def _finish(self, ka, kb, i, j, start_b, tau, quality) -> TdoaMeasurement:
        s = self.s
        self.stats.tdoas += 1
        m = TdoaMeasurement(self.t_origin + start_b / self.fs + self.margin + self.centroid_s, kb, ka, i, j, float(tau),
                            self.sigma_floor_s, float(quality))
        self._track_period(m)
        if quality < (s.min_quality_known if s.mode == "known" else s.min_quality):
            m.flag = "poor"
            self.stats.poor += 1
            return m
        self._confidence(m)
        return m

    def _track_period(self, m: TdoaMeasurement) -> None:
        """Cycle closure: over N consecutive TDOAs the ranges cancel but for the range change
        of the first beacon over one cycle, so the sum is N times the error of the tracked slot
        period plus that motion term; ``range_of`` (the localizer's estimate) removes the
        latter, else the slow gain averages it out."""
        floor = self.s.min_quality_known if self.s.mode == "known" else self.s.min_quality
        if m.slot - m.prev_slot != 1 or m.quality < floor:
            self._recent.clear()
            return
        self._recent.append(m)
        if len(self._recent) == self.n:
            closure = sum(r.tau_s for r in self._recent)
            first = self._recent[0]
            if self.range_of is not None:
                r0 = self.range_of(first.i, first.t_s - self.period)
                r1 = self.range_of(first.i, m.t_s, True)     # carried on past the last estimate
                if r0 is None or r1 is None:
                    self._recent.clear()
                    return
                closure -= (r1 - r0) / self.c
            self._recent.clear()
            self.stats.closures += 1
            # closure / n is this cycle's estimate of the period's error: one that puts the
            # period far beyond what crystals allow is refused; the period itself is kept
            # within MAX_DRIFT_PPM (counted: a tracker at its bound is reported)
            bound = MAX_DRIFT_PPM * 1e-6 * self.T
            if abs(self.period + closure / self.n - self.T) > 3 * bound:
                self.stats.closures_implausible += 1
                return
            self.period_closures.append(self.period + closure / self.n)
            # a running mean over the first cycles (the drift found within seconds, not the
            # 33 cycles of the slow gain's time constant), then the slow gain for tracking
            self._closures_used += 1
            gain = max(1.0 / (self._closures_used + 1), self.s.drift_gain)
            period = self.period + gain * closure / self.n
            if abs(period - self.T) > bound:
                period = self.T + np.sign(period - self.T) * bound
                self.stats.closures_at_bound += 1
            self.period = period

    # the closures of the first cycles are left out of the run's drift (the start's TDOAs and
    # positions still settling), and the error is taken over batches of this many closures
    DRIFT_SETTLE_CLOSURES = 10
    DRIFT_BATCH = 10

    def drift_estimate(self) -> tuple[float, float]:
        """The run's clock drift (ppm) and its standard error: the mean of every accepted
        closure's own period estimate after the first cycles. The tracked period follows the
        last ~33 cycles (what the windows need) and with them what the motion correction
        missed there (on tests/foreign/room.py's recordings it ended at 11-28 ppm for a true
        20); over the run, consecutive closures share their arrivals and the range changes
        add up to the path's net change, so their mean is the drift (20.0-20.3 on four of six
        recordings of 40 s). The error: the spread of batch means (closures are correlated
        by the motion). NaN without closures; the error NaN with fewer than two batches."""
        est = np.array(self.period_closures[self.DRIFT_SETTLE_CLOSURES:] or self.period_closures)
        if est.size == 0:
            return float("nan"), float("nan")
        ppm = (est / self.T - 1) * 1e6
        k = ppm.size // self.DRIFT_BATCH
        if k < 2:
            return float(ppm.mean()), float("nan")
        means = ppm[: k * self.DRIFT_BATCH].reshape(k, self.DRIFT_BATCH).mean(axis=1)
        return float(ppm.mean()), float(means.std(ddof=1) / np.sqrt(k))

    def _confidence(self, m: TdoaMeasurement) -> None:
        """The thesis' confidence interval: a TDOA far from what the recent TDOAs of its pair
        predict (a line through them, for motion) is an outlier. The interval is the scatter
        about that line (``reject_sigmas`` of it) plus what a receiver turning at
        ``max_speed_m_per_s`` can change in the meantime; the scatter is also the noise the
        filter is told. Three outliers in a row that agree with each other are a real change
        (a fast turn, a wrong start) and restart the pair's history, so it never locks out.
        """
        s = self.s
        key = (m.i, m.j)
        hist = self._hist.setdefault(key, deque(maxlen=s.history))
        pending = self._pending.setdefault(key, [])
        if len(hist) >= 5:
            # a robust line through the history (Theil-Sen: the median of the pairwise slopes,
            # the median intercept), in plain Python: nine points, and numpy's per-call
            # overhead would be most of this function's cost. The scatter about it is a
            # robust one (the median absolute residual); about a least-squares line one wrong
            # TDOA of a reflection 1.9 m off among five right ones tilted the line so that the
            # right ones scattered by 35-270 cm, and that was the noise the filter was told for
            # the next seconds (pyroomacoustics walls 0.95, seed 3, 2.5-5 s: the filter right
            # to 2-6 mm, its protection level a metre)
            t_last = hist[-1][0]
            n = len(hist)
            ts = [h[0] - t_last for h in hist]
            vs = [h[1] for h in hist]
            slopes = sorted((vs[b] - vs[a]) / (ts[b] - ts[a]) for a in range(n) for b in range(a + 1, n)
                            if ts[b] != ts[a])
            slope = slopes[len(slopes) // 2] if slopes else 0.0
            icpts = sorted(b - slope * a for a, b in zip(ts, vs))
            icpt = icpts[n // 2]
            res = sorted(abs(b - icpt - slope * a) for a, b in zip(ts, vs))
            sigma = max(1.4826 * res[n // 2] * (n / (n - 2)) ** 0.5, self.sigma_floor_s)
            m.sigma_s = sigma
            t = [t_last]
            coef = (icpt, slope)
            horizon = m.t_s - t[-1]
            tol = s.reject_sigmas * sigma + 4 * s.max_speed_m_per_s * horizon / self.c
            if abs(m.tau_s - (coef[0] + coef[1] * horizon)) > tol:
                m.flag = "outlier"
                self.stats.outliers += 1
                pending.append((m.t_s, m.tau_s))
                if len(pending) >= 3:
                    (ta, va), (tb, vb), (tc, vc) = pending[-3:]
                    step = 4 * s.max_speed_m_per_s * (tc - ta) / self.c + s.reject_sigmas * sigma
                    if abs(vb - (va + (vc - va) * (tb - ta) / max(tc - ta, 1e-9))) < step:
                        hist.clear()
                        hist.extend(pending[-3:])
                        pending.clear()
                return
        pending.clear()
        hist.append((m.t_s, m.tau_s))
