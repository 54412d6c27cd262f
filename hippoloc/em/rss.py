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
Speed (bench/bench_rss.py): bytes are converted with one ufunc pass, 64 segments at a time so
that the work stays in cache, transformed in single precision, and only search-window bins
are squared and summed.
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


class RssExtractor:
    """Turns I/Q blocks into :class:`RssReading` for the beacons of ``em``."""

    def __init__(self, em: EMConfig):
        self.em = em
        self.nfft = em.processing.fft_size
        self.window = np.hanning(self.nfft).astype(np.float32)
        self._window_iq = np.repeat(self.window, 2)   # interleaved I, Q
        self._win_power = float(np.sum(self.window.astype(np.float64) ** 2))
        self._buf = np.empty((SEGMENTS_PER_CHUNK, 2 * self.nfft), np.float32)
        self._layout_cache: dict[tuple[float, float], list[tuple[int, int, int]]] = {}

    def block_samples(self, sample_rate_hz: float) -> int:
        """Samples per reading at the configured measurement rate (whole segments)."""
        n = int(round(sample_rate_hz / self.em.processing.measurement_rate_hz))
        return max(self.nfft, n - n % self.nfft)

    def _layout(self, fs: float, fc: float) -> list[tuple[int, int, int]]:
        """For each beacon: (first FFT bin of its search window, number of bins, nominal bin)."""
        key = (fs, fc)
        if key not in self._layout_cache:
            bin_hz = fs / self.nfft
            half = int(np.ceil(self.em.processing.search_window_hz / bin_hz))
            layout = []
            for b in self.em.beacons:
                k0 = int(round((b.frequency_hz - fc) / bin_hz))
                lo = (k0 - half) % self.nfft
                if lo + 2 * half + 1 > self.nfft or abs(k0) + half >= self.nfft // 2:
                    raise ValueError(f"beacon {b.id} search window leaves the band")
                layout.append((lo, 2 * half + 1, k0))
            self._layout_cache[key] = layout
        return self._layout_cache[key]

    def window_power(self, block: IQBlock) -> tuple[list[np.ndarray], int]:
        """Mean power per bin (full-scale units) in each beacon's search window, and the number
        of segments averaged."""
        layout = self._layout(block.sample_rate_hz, block.center_frequency_hz)
        n_seg = block.n_samples // self.nfft
        raw = block.data[: n_seg * 2 * self.nfft].reshape(n_seg, 2 * self.nfft)
        acc = [np.zeros(n, np.float64) for _, n, _ in layout]
        for s in range(0, n_seg, SEGMENTS_PER_CHUNK):
            chunk = raw[s:s + SEGMENTS_PER_CHUNK]
            buf = self._buf[: chunk.shape[0]]
            np.subtract(chunk, np.float32(127.5), out=buf)
            buf *= self._window_iq
            spec = scipy.fft.fft(buf.view(np.complex64), axis=1, overwrite_x=True, workers=1)
            for (lo, n, _), a in zip(layout, acc):
                part = spec[:, lo:lo + n]
                a += np.einsum("ij,ij->j", part.real, part.real)
                a += np.einsum("ij,ij->j", part.imag, part.imag)
        scale = 1.0 / (max(n_seg, 1) * self.nfft * self._win_power * 127.5**2)
        return [a * scale for a in acc], n_seg

    def process(self, block: IQBlock) -> RssReading | None:
        """One reading from one block; None if the block is shorter than one segment."""
        n_seg = block.n_samples // self.nfft
        if n_seg == 0:
            return None
        powers, n_seg = self.window_power(block)
        layout = self._layout(block.sample_rate_hz, block.center_frequency_hz)
        bin_hz = block.sample_rate_hz / self.nfft
        n = len(powers)
        rss = np.full(n, np.nan)
        snr = np.full(n, -np.inf)
        offset = np.full(n, np.nan)
        correction = _median_to_mean(n_seg)
        threshold = 10 ** (self.em.processing.snr_threshold_db / 10)
        for i, (p, (_, nb, _)) in enumerate(zip(powers, layout)):
            half = (nb - 1) // 2
            peak = int(np.argmax(p))
            lo, hi = max(0, peak - CHANNEL_HALF_BINS), min(nb, peak + CHANNEL_HALF_BINS + 1)
            outside = np.concatenate([p[:lo], p[hi:]])
            noise_per_bin = float(np.median(outside)) * correction
            channel_noise = noise_per_bin * (hi - lo)
            signal = float(p[lo:hi].sum()) - channel_noise
            offset[i] = (peak - half) * bin_hz
            if signal > 0 and channel_noise > 0:
                ratio = signal / channel_noise
                snr[i] = 10 * np.log10(ratio)
                if ratio >= threshold:
                    rss[i] = 10 * np.log10(signal)
        used = block.data[: n_seg * 2 * self.nfft]
        clipped = (np.count_nonzero(used == 0) + np.count_nonzero(used == 255)) / used.size
        t_mid = block.t0_s + 0.5 * n_seg * self.nfft / block.sample_rate_hz
        return RssReading(t_mid, rss, snr, offset, clipped)
