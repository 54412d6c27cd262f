"""Received signal strength per beacon from RTL-SDR I/Q blocks (thesis 3.3.2, channel allocation).

For each block: the samples are cut into segments of ``fft_size``, Hann-windowed and
transformed; |X|^2 is averaged over the segments (Welch without overlap) but only in the
beacons' search windows, the part of the spectrum that is used. In each search window (the
nominal beacon offset +- ``search_window_hz``, which covers the tuner's crystal error) the
peak bin is the beacon; its channel is the peak +- 3 bins (the Hann main lobe wherever the tone
falls within its bin); the noise floor is the median of the other window bins, corrected to a
mean. A reading whose SNR in the channel is below ``snr_threshold_db`` is missing (NaN), never a
number. The DC spike of the dongle never enters a search window: the tank configuration rejects
beacons whose window would reach it.

A reading is a beacon's only if it looks like one: a CW tone. Other devices in the 433 MHz ISM
band (2-FSK key fobs with tones ~77 kHz apart, OOK sensors) and ADC clipping products put
power into the search windows that a plain peak-over-median SNR takes for a beacon. So:

- the noise floor is the lower quartile of the window's bins outside the channel, corrected to
  a mean, and at most the lower quartile of that over the last 64 readings: a wide signal must
  fill three quarters of the window for three quarters of 3 s to lift it (the old median was
  lifted by anything covering half the window in one reading);
- the tone must be narrow: power above the floor in the ring just outside the channel (4 to 12
  bins from the peak; a Hann-windowed CW tone has sidelobes below -31 dB there) must stay under
  ``RING_MAX`` of the channel's (``reason = "wide"``);
- one tone: no second peak within ``SECOND_PEAK_DB`` of it elsewhere in the window (an FSK
  pair; ``"two tones"``);
- stable over the reading: its power from one FFT segment to the next varies no more than the
  noise explains (plus ``STABLE_SHARE``; successive differences, so a slow change of level is
  no keying), and in each quarter of the reading the peak stays
  within a bin (an OOK, a keyed FSK tone or a burst does not; ``"unstable"``);
- not clipped: a reading with more than ``CLIP_MAX`` of its bytes at 0 or 255 is rejected for
  every beacon (``"clipped"``): clipping products are everywhere in its spectrum.

A flagged reading is missing (NaN) for the filters and carries its reason (``reasons``).

Power is in dB relative to full scale (a full-scale complex tone is 0 dB), the unit of Gamma.
Speed (bench/bench_rss.py): bytes are converted and windowed in one ufunc pass, 64 segments
at a time so that the work stays in cache, transformed in single precision, and only the bins
of the search windows are squared (compiled); the per-beacon statistics are compiled too.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft
from scipy.stats import gamma as gamma_dist

from numba import njit

from ..config import EMConfig
from ..iq.blocks import IQBlock

CHANNEL_HALF_BINS = 3
SEGMENTS_PER_CHUNK = 64
RING = (4, 12)              # bins from the peak: just outside the channel
RING_MAX = 0.03             # ring power above the floor, as a share of the channel's
CORE_MIN = 0.93             # share of the channel's power within a bin of the peak: a CW tone
                            # under a Hann window puts >= 0.98 there wherever it falls in its
                            # bin; a keyed carrier (OOK, one FSK tone) spreads sidebands
SECOND_PEAK_DB = 10.0       # a second peak this close to the first is another transmitter
STABLE_SHARE = 0.2          # segment-to-segment std of a tone's power, as a share of it, that
                            # is not yet keying (on-off keying gives 0.6-1)
CLIP_MAX = 1e-3             # share of bytes at 0 or 255 that marks a reading clipped
QUARTERS = 4
FLOOR_QUANTILE = 0.25
FLOOR_HISTORY = 64          # readings (3.2 s at 20 Hz) the noise floor is tracked over


@dataclass(frozen=True)
class RssReading:
    t_s: float
    rss_db: np.ndarray        # (N,) dB full scale; NaN where missing
    snr_db: np.ndarray        # (N,) SNR in the channel; -inf where no power above the floor
    offset_hz: np.ndarray     # (N,) measured peak offset from the nominal beacon frequency
    clipped_fraction: float   # share of I/Q bytes at 0 or 255 (ADC clipping)
    reasons: tuple = ()       # (N,) "ok", or why the reading is missing: "low snr", "wide",
                              # "two tones", "unstable", "clipped"
    power_db: np.ndarray | None = None   # (N,) the channel's power above the floor (dBFS) as
                              # measured, flagged or not: what a user looks at when a reading
                              # was rejected; NaN where nothing was above the floor

    @property
    def valid(self) -> np.ndarray:
        return ~np.isnan(self.rss_db)


@lru_cache(maxsize=64)
def _quantile_to_mean(n_segments: int, q: float = FLOOR_QUANTILE) -> float:
    # A bin averaged over K segments is Gamma(K, mean/K) distributed; mean / its q-quantile.
    return float(n_segments / gamma_dist.ppf(q, n_segments))


class RssExtractor:
    """Turns I/Q blocks into :class:`RssReading` for the beacons of ``em``."""

    def __init__(self, em: EMConfig):
        self.em = em
        self.nfft = em.processing.fft_size
        self.window = np.hanning(self.nfft).astype(np.float32)
        self._window_iq = np.repeat(self.window, 2)   # interleaved I, Q
        self._win_power = float(np.sum(self.window.astype(np.float64) ** 2))
        self._buf = np.empty((SEGMENTS_PER_CHUNK, 2 * self.nfft), np.float32)
        self._layout_cache: dict = {}
        self._floors: deque = deque(maxlen=FLOOR_HISTORY)

    def block_samples(self, sample_rate_hz: float) -> int:
        """Samples per reading at the configured measurement rate (whole segments)."""
        n = int(round(sample_rate_hz / self.em.processing.measurement_rate_hz))
        return max(self.nfft, n - n % self.nfft)

    def _layout(self, fs: float, fc: float):
        """Each beacon's search window: its first FFT bin (FFT order) and the common ``width``
        in bins, with the nominal bin in the middle."""
        key = (fs, fc)
        if key not in self._layout_cache:
            bin_hz = fs / self.nfft
            half = int(np.ceil(self.em.processing.search_window_hz / bin_hz))
            width = 2 * half + 1
            starts = []
            for b in self.em.beacons:
                k0 = int(round((b.frequency_hz - fc) / bin_hz))
                if abs(k0) + half >= self.nfft // 2:
                    raise ValueError(f"beacon {b.id} search window leaves the band")
                starts.append((k0 - half) % self.nfft)   # in FFT order; windows never straddle DC
            self._layout_cache[key] = (np.array(starts, np.int64), width)
        return self._layout_cache[key]

    def _segments(self, block: IQBlock) -> int:
        """Whole segments of the block that are used (em.processing.segments_per_reading)."""
        n = block.n_samples // self.nfft
        limit = self.em.processing.segments_per_reading
        return min(n, limit) if limit else n

    def window_power(self, block: IQBlock) -> tuple[tuple[np.ndarray, np.ndarray], int]:
        """Power per bin (full-scale units) in each beacon's search window: the mean over the
        segments (N, width), the power of every segment (segments, N, width) for the tests of
        a tone's stability, and the number of segments."""
        starts, width = self._layout(block.sample_rate_hz, block.center_frequency_hz)
        n_seg = self._segments(block)
        raw = block.data[: n_seg * 2 * self.nfft].reshape(n_seg, 2 * self.nfft)
        unit = 1.0 / (self.nfft * self._win_power * 127.5**2)
        per = np.empty((n_seg, starts.size, width), np.float32)
        for s in range(0, n_seg, SEGMENTS_PER_CHUNK):
            chunk = raw[s:s + SEGMENTS_PER_CHUNK]
            c = chunk.shape[0]
            buf = self._buf[:c]
            # The 127.5 offset of the bytes is not removed: it only adds to the DC bin and its
            # two Hann neighbours, which no search window reaches, and one pass is saved.
            np.multiply(chunk, self._window_iq, out=buf)
            spec = scipy.fft.fft(buf.view(np.complex64), axis=1, overwrite_x=True, workers=1)
            _square_windows(spec, starts, width, per[s:s + c])
        powers = per.sum(axis=0, dtype=np.float64) * (unit / max(n_seg, 1))
        per *= np.float32(unit)
        return (powers, per), n_seg

    def process(self, block: IQBlock) -> RssReading | None:
        """One reading from one block; None if the block is shorter than one segment."""
        n_seg = self._segments(block)
        if n_seg == 0:
            return None
        (p, P), n_seg = self.window_power(block)      # (N, width), (segments, N, width)
        n, width = p.shape
        half = (width - 1) // 2
        peak = np.argmax(p, axis=1)
        floor_now = _window_floor(p, peak, _quantile_to_mean(n_seg))
        # ... and over time: the lower quartile of the last FLOOR_HISTORY readings' floors, so
        # that a wide transmitter filling most of the window for a while lifts neither.
        self._floors.append(floor_now)
        past = np.sort(np.array(self._floors), axis=0)      # (readings, N); sort: cheaper than quantile
        floor = np.minimum(floor_now, past[int((len(past) - 1) * FLOOR_QUANTILE)])
        signal, snr, code = _tone_tests(p, P, peak, floor, 10 ** (self.em.processing.snr_threshold_db / 10))
        used = block.data[: n_seg * 2 * self.nfft]
        clipped = 0.0
        if used.min() == 0 or used.max() == 255:   # count only when there is something to count
            clipped = (np.count_nonzero(used == 0) + np.count_nonzero(used == 255)) / used.size
        if clipped > CLIP_MAX:
            code[:] = CLIPPED
        # the power as measured, and the RSS: the same where the reading is valid (a valid
        # reading has its SNR above the threshold, so power above the floor)
        power = np.where(signal > 0, 10 * np.log10(np.maximum(signal, 1e-30)), np.nan)
        rss = np.where(code == OK, power, np.nan)
        t_mid = block.t0_s + 0.5 * n_seg * self.nfft / block.sample_rate_hz
        bin_hz = block.sample_rate_hz / self.nfft
        return RssReading(t_mid, rss, snr, (peak - half + _peak_fraction(p, peak)) * bin_hz, clipped,
                          tuple(REASONS[c] for c in code), power)


def _peak_fraction(p: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """Sub-bin position of each window's peak: a parabola through the log powers of the peak
    bin and its neighbours (a Hann-windowed tone's main lobe is close to a Gaussian, whose log
    is exactly a parabola); 0 at a window's edge or where a neighbour holds no power."""
    n, width = p.shape
    rows = np.arange(n)
    inner = (peak > 0) & (peak < width - 1)
    k = np.clip(peak, 1, width - 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        y0, y1, y2 = (np.log(np.maximum(p[rows, k + d], 1e-300)) for d in (-1, 0, 1))
        den = y0 - 2 * y1 + y2
        frac = np.where(inner & (den < 0), 0.5 * (y0 - y2) / den, 0.0)
    return np.clip(np.nan_to_num(frac), -0.5, 0.5)


OK, LOW_SNR, WIDE, TWO_TONES, UNSTABLE, CLIPPED = range(6)
REASONS = ("ok", "low snr", "wide", "two tones", "unstable", "clipped")


@njit(cache=True)
def _square_windows(spec, starts, width, out):
    """|spec|^2 of each window's bins, segment by segment, into out (segments, N, width)."""
    for g in range(spec.shape[0]):
        for k in range(starts.size):
            lo = starts[k]
            for c in range(width):
                z = spec[g, lo + c]
                out[g, k, c] = z.real * z.real + z.imag * z.imag


@njit(cache=True)
def _window_floor(p, peak, to_mean):
    """Per beacon: the lower quartile of the window's bins outside the channel, as a mean."""
    n, width = p.shape
    out = np.empty(n)
    for b in range(n):
        vals = np.empty(width)
        m = 0
        for c in range(width):
            if abs(c - peak[b]) > CHANNEL_HALF_BINS:
                vals[m] = p[b, c]
                m += 1
        srt = np.sort(vals[:m])
        out[b] = srt[max(int((m - 1) * FLOOR_QUANTILE), 0)] * to_mean
    return out


@njit(cache=True)
def _tone_tests(p, P, peak, floor, snr_min_ratio):
    """Per beacon: signal power in the channel above the floor, SNR (dB) and a reason code
    (module docstring). Compiled: on 4 x 51 bins numpy's per-call cost was most of a reading's
    time (0.71 against 0.46 ms, bench/bench_rss.py). Long (89 lines) on purpose: one compiled
    loop over the beacons whose tests run in order and stop at the first that fails (SNR,
    narrow, one tone, stable), each commented where it stands; split, the steps would pass
    each beacon's sums from kernel to kernel for nothing."""
    n_seg, n, width = P.shape
    signal = np.empty(n)
    snr = np.empty(n)
    code = np.empty(n, np.int64)
    u = 3.0 / np.sqrt(n_seg)
    for b in range(n):
        k, f = peak[b], floor[b]
        chan = core = ring = second = 0.0
        n_chan = n_core = n_ring = 0
        for c in range(width):
            d = abs(c - k)
            if d <= CHANNEL_HALF_BINS:
                chan += p[b, c]
                n_chan += 1
                if d <= 1:
                    core += p[b, c]
                    n_core += 1
            elif RING[0] <= d <= RING[1]:
                ring += p[b, c] - f
                n_ring += 1
            elif d > RING[1] and p[b, c] > second:
                second = p[b, c]
        noise = f * n_chan
        s = chan - noise
        signal[b] = s
        ratio = s / noise if (s > 0 and noise > 0) else 0.0
        snr[b] = 10 * np.log10(ratio) if ratio > 0 else -np.inf
        if ratio < snr_min_ratio:
            code[b] = LOW_SNR
            continue
        # narrow: the ring just outside the channel holds little power above the floor, and
        # the channel's power sits in the Hann main lobe (peak bin and neighbours). Both allow
        # for the noise: 3 sigma of the bins' own noise (1/sqrt(segments) of the floor per bin)
        # and of the floor's estimate (about 0.2/sqrt(segments) of it)
        ring_tol = u * f * (np.sqrt(n_ring) + 0.2 * n_ring)
        n_side = n_chan - n_core
        core_tol = u * f * (np.sqrt(n_side) + 0.2 * n_side)
        if ring > RING_MAX * s + ring_tol or s - (core - n_core * f) > (1 - CORE_MIN) * s + core_tol:
            code[b] = WIDE
            continue
        # one tone: no second peak close in height away from the first
        if second > p[b, k] * 10 ** (-SECOND_PEAK_DB / 10):
            code[b] = TWO_TONES
            continue
        code[b] = OK
        if n_seg < 2 * QUARTERS:
            continue
        # stable: a CW tone's main-lobe power varies from segment to segment only by what the
        # noise adds (var ~ 2 S N + 3 N^2); keying (OOK, one tone of an FSK pair) or a burst
        # far more. From successive differences (a slow change of level is no keying) and
        # their median scaled to a variance (one odd segment does not count either).
        lo, hi = max(k - 1, 0), min(k + 1, width - 1)
        cs = np.empty(n_seg)
        for g in range(n_seg):
            acc = 0.0
            for c in range(lo, hi + 1):
                acc += P[g, b, c]
            cs[g] = acc - (hi - lo + 1) * f
        s_core = max(cs.mean(), 0.0)
        d2 = np.sort((cs[1:] - cs[:-1]) ** 2)
        jitter = 0.5 * d2[d2.size // 2] / 0.455
        expected = 2 * s_core * f + 3 * f * f
        varies = jitter > 8 * expected + (STABLE_SHARE * s_core) ** 2
        # Not caught: keying slower than the segments (a 300-baud FSK tone on the beacon's
        # carrier) leaves most successive differences zero; at the beacon's own level 12 of
        # 20 readings passed, within 1.9 dB (tests/test_foreign_ism.py). A spread test over the
        # whole reading caught most of them but also flagged 72 of 76 live readings of
        # hippoloc's simulated dataset, whose level steps within a live block; a slow fade of a
        # moving receiver must stay a valid reading.
        # and in each quarter of the reading the peak stays within a bin of the reading's
        m = n_seg // QUARTERS
        moved = False
        for q in range(QUARTERS):
            best, arg = -1.0, 0
            for c in range(width):
                acc = 0.0
                for g in range(q * m, (q + 1) * m):
                    acc += P[g, b, c]
                if acc > best:
                    best, arg = acc, c
            if abs(arg - k) > 1:
                moved = True
        if varies or moved:
            code[b] = UNSTABLE
    return signal, snr, code
