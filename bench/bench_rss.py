"""RSS extraction from cu8 I/Q as a multiple of real time at 2.048 MS/s on one core.

Baselines, run side by side on the same 2 s of I/Q and the same readings (20 per second,
102400 samples each, 1024-point Hann segments):
  welch     scipy.signal.welch per block on complex64 samples (two-sided PSD)
  batched   a plain batched windowed FFT: convert, reshape, window, np.fft.fft, mean |X|^2
  hippoloc  hippoloc.em.rss.RssExtractor.process (channel powers, noise floor, SNR included)
Target: hippoloc >= 100x real time.   Run: python bench/bench_rss.py
"""

import sys
from pathlib import Path

import _common  # noqa: F401  (sets single-threaded maths before numpy loads)
from _common import best_time

import numpy as np
import scipy.signal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.config import load_tank_config  # noqa: E402
from hippoloc.em.rss import RssExtractor  # noqa: E402
from hippoloc.config import example_tank_path  # noqa: E402
from hippoloc.em.simulate import synthesize_burst  # noqa: E402
from hippoloc.iq.blocks import IQBlock  # noqa: E402


def main():
    em = load_tank_config(example_tank_path()).em
    fs, fc = em.receiver.sample_rate_hz, em.receiver.center_frequency_hz
    seconds = 2.0
    rng = np.random.default_rng(0)
    offsets = np.array([b.frequency_hz for b in em.beacons]) - fc + 8e3
    data = synthesize_burst(np.array([-25.0, -40.0, -50.0, -35.0]), offsets, fs, int(fs * seconds),
                            rng, -50.0, 0.01 + 0.005j)
    ex = RssExtractor(em)
    n_block = ex.block_samples(fs)
    blocks = [IQBlock(k * n_block / fs, fs, fc, data[2 * k * n_block: 2 * (k + 1) * n_block])
              for k in range(len(data) // (2 * n_block))]
    nfft = em.processing.fft_size
    win = np.hanning(nfft)

    def to_complex(raw):
        return (raw[0::2].astype(np.float32) / 127.5 - 1) + 1j * (raw[1::2].astype(np.float32) / 127.5 - 1)

    def welch():
        for b in blocks:
            scipy.signal.welch(to_complex(b.data), fs, window="hann", nperseg=nfft, noverlap=0,
                               return_onesided=False, detrend=False)

    def batched():
        for b in blocks:
            x = to_complex(b.data).reshape(-1, nfft) * win
            np.mean(np.abs(np.fft.fft(x, axis=1)) ** 2, axis=0)

    def ours():
        for b in blocks:
            ex.process(b)

    stream_s = len(blocks) * n_block / fs
    results = {name: stream_s / best_time(fn, repeat=5) for name, fn in
               (("welch", welch), ("batched", batched), ("hippoloc", ours))}
    print(f"RSS extraction, {len(blocks)} readings of {n_block} samples at {fs / 1e6:g} MS/s, one core")
    for name, x in results.items():
        print(f"  {name:<9} {x:7.1f} x real time")
    print(f"  hippoloc / welch = {results['hippoloc'] / results['welch']:.1f}, "
          f"hippoloc / batched = {results['hippoloc'] / results['batched']:.1f}; "
          f"target >= 100x real time: {'met' if results['hippoloc'] >= 100 else 'NOT met'}")


if __name__ == "__main__":
    main()
