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

Power is in dB relative to full scale (a full-scale complex tone is 0 dB), the unit of Gamma.
Speed (bench/bench_rss.py): bytes are converted and windowed in one ufunc pass, 64 segments
at a time so that the work stays in cache, transformed in single precision, and only the bins
of the search windows are squared and summed; the per-beacon statistics are vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft
from scipy.stats import gamma as gamma_dist

from ..config import EMConfig
from ..iq.blocks import IQBlock

CHANNEL_HALF_BINS = 3
SEGMENTS_PER_CHUNK = 64


@dataclass(frozen=True)
class RssReading:
    t_s: float
    rss_db: np.ndarray        # (N,) dB full scale; NaN where missing
    snr_db: np.ndarray        # (N,) SNR in the channel; -inf where no power above the floor
    offset_hz: np.ndarray     # (N,) measured peak offset from the nominal beacon frequency
    clipped_fraction: float   # share of I/Q bytes at 0 or 255 (ADC clipping)

    @property
    def valid(self) -> np.ndarray:
        return ~np.isnan(self.rss_db)


@lru_cache(maxsize=64)
def _median_to_mean(n_segments: int) -> float:
    # A bin averaged over K segments is Gamma(K, mean/K) distributed; mean / median.
    return float(n_segments / gamma_dist.ppf(0.5, n_segments))


def _merge_runs(windows: list[tuple[int, int]], max_gap: int = 64) -> list[tuple[int, int]]:
    """Contiguous FFT-bin runs [lo, hi) covering every search window; windows less than
    ``max_gap`` bins apart share a run, so that a few large slices replace many small ones."""
    runs: list[list[int]] = []
    for lo, hi in sorted(windows):
        if runs and lo - runs[-1][1] < max_gap:
            runs[-1][1] = max(runs[-1][1], hi)
        else:
            runs.append([lo, hi])
    return [(a, b) for a, b in runs]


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

    def block_samples(self, sample_rate_hz: float) -> int:
        """Samples per reading at the configured measurement rate (whole segments)."""
        n = int(round(sample_rate_hz / self.em.processing.measurement_rate_hz))
        return max(self.nfft, n - n % self.nfft)

    def _layout(self, fs: float, fc: float):
        """FFT-bin runs to accumulate, and for each beacon (run, offset in the run) of the start
        of its search window; every window is ``width`` bins with the nominal bin in the middle."""
        key = (fs, fc)
        if key not in self._layout_cache:
            bin_hz = fs / self.nfft
            half = int(np.ceil(self.em.processing.search_window_hz / bin_hz))
            width = 2 * half + 1
            windows = []
            for b in self.em.beacons:
                k0 = int(round((b.frequency_hz - fc) / bin_hz))
                if abs(k0) + half >= self.nfft // 2:
                    raise ValueError(f"beacon {b.id} search window leaves the band")
                lo = (k0 - half) % self.nfft   # in FFT order; windows never straddle DC
                windows.append((lo, lo + width))
            runs = _merge_runs(windows)
            where = []
            for lo, _ in windows:
                r = next(i for i, (a, b) in enumerate(runs) if a <= lo < b)
                where.append((r, lo - runs[r][0]))
            self._layout_cache[key] = (runs, where, width)
        return self._layout_cache[key]

    def window_power(self, block: IQBlock) -> tuple[np.ndarray, int]:
        """Mean power per bin (full-scale units) in each beacon's search window, (N, width),
        and the number of segments averaged."""
        runs, where, width = self._layout(block.sample_rate_hz, block.center_frequency_hz)
        n_seg = block.n_samples // self.nfft
        raw = block.data[: n_seg * 2 * self.nfft].reshape(n_seg, 2 * self.nfft)
        acc = [np.zeros(b - a, np.float64) for a, b in runs]
        for s in range(0, n_seg, SEGMENTS_PER_CHUNK):
            chunk = raw[s:s + SEGMENTS_PER_CHUNK]
            buf = self._buf[: chunk.shape[0]]
            # The 127.5 offset of the bytes is not removed: it only adds to the DC bin and its
            # two Hann neighbours, which no search window reaches, and one pass is saved.
            np.multiply(chunk, self._window_iq, out=buf)
            spec = scipy.fft.fft(buf.view(np.complex64), axis=1, overwrite_x=True, workers=1)
            for (lo, hi), a in zip(runs, acc):
                part = spec[:, lo:hi]
                a += np.einsum("ij,ij->j", part.real, part.real)
                a += np.einsum("ij,ij->j", part.imag, part.imag)
        scale = 1.0 / (max(n_seg, 1) * self.nfft * self._win_power * 127.5**2)
        powers = np.array([acc[r][o:o + width] for r, o in where]) * scale
        return powers, n_seg

    def process(self, block: IQBlock) -> RssReading | None:
        """One reading from one block; None if the block is shorter than one segment."""
        n_seg = block.n_samples // self.nfft
        if n_seg == 0:
            return None
        p, n_seg = self.window_power(block)          # (N, width)
        n, width = p.shape
        half = (width - 1) // 2
        bin_hz = block.sample_rate_hz / self.nfft
        rows = np.arange(n)
        peak = np.argmax(p, axis=1)
        cols = np.arange(width)
        in_channel = np.abs(cols[None, :] - peak[:, None]) <= CHANNEL_HALF_BINS
        n_channel = in_channel.sum(axis=1)
        # Median of the bins outside the channel: channel bins sort to the end as +inf.
        outside = np.sort(np.where(in_channel, np.inf, p), axis=1)
        n_out = width - n_channel
        lo_i, hi_i = (n_out - 1) // 2, n_out // 2
        median = 0.5 * (outside[rows, lo_i] + outside[rows, hi_i])
        channel_noise = median * _median_to_mean(n_seg) * n_channel
        signal = np.where(in_channel, p, 0.0).sum(axis=1) - channel_noise
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where((signal > 0) & (channel_noise > 0), signal / channel_noise, 0.0)
            snr = 10 * np.log10(ratio)
            ok = ratio >= 10 ** (self.em.processing.snr_threshold_db / 10)
            rss = np.where(ok, 10 * np.log10(np.where(ok, signal, 1.0)), np.nan)
        used = block.data[: n_seg * 2 * self.nfft]
        clipped = 0.0
        if used.min() == 0 or used.max() == 255:   # count only when there is something to count
            clipped = (np.count_nonzero(used == 0) + np.count_nonzero(used == 255)) / used.size
        t_mid = block.t0_s + 0.5 * n_seg * self.nfft / block.sample_rate_hz
        return RssReading(t_mid, rss, snr, (peak - half) * bin_hz, clipped)
