"""Beacon burst designs and their autocorrelation (``hippoloc burst``).

- ``thesis``: colored noise with a JONSWAP-shaped spectrum peaking at 10 kHz (thesis 3.2.2),
  about 2 kHz wide. Its autocorrelation main lobe is ~0.5 ms wide, ~0.7 m of path in water,
  so a surface echo a few tens of centimetres longer, with inverted sign, merges with the
  direct path and partly cancels it.
- ``wideband``: flat-spectrum noise over 5 kHz to min(40 kHz, 0.4 fs). Its main lobe is a few
  tens of microseconds: the direct path and the surface echo stay apart.

Both are generated from a seed, so a receiver that knows the seed knows the burst (the
known-burst mode of hippoloc.acoustic.tdoa). Beacons that send another waveform give it as a
WAV (``acoustic.schedule.burst_file``, read by ``load_burst_file``); ``hippoloc burst --write``
exports these designs as WAV for programming beacons.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HippolocError

DESIGNS = ("thesis", "wideband")


def _shape_noise(n: int, fs: float, amplitude_of_f, rng: np.random.Generator) -> np.ndarray:
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1 / fs)
    x = np.fft.irfft(spec * amplitude_of_f(f), n)
    taper = min(n // 10, int(0.001 * fs))          # 1 ms raised-cosine edges: no clicks
    if taper > 1:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(taper) / taper)
        x[:taper] *= ramp
        x[-taper:] *= ramp[::-1]
    return x / np.sqrt(np.mean(x**2))


def jonswap(f: np.ndarray, peak_hz: float, gamma: float = 3.3) -> np.ndarray:
    """JONSWAP spectral shape (unnormalized): f^-5 exp(-5/4 (fp/f)^4) gamma^r."""
    f = np.maximum(f, 1e-9)
    sigma = np.where(f <= peak_hz, 0.07, 0.09)
    r = np.exp(-((f - peak_hz) ** 2) / (2 * sigma**2 * peak_hz**2))
    return f**-5.0 * np.exp(-1.25 * (peak_hz / f) ** 4) * gamma**r


def make_burst(design: str, fs: float, duration_s: float, seed: int = 0) -> np.ndarray:
    """The burst samples (unit RMS) of a design at sample rate fs."""
    n = int(round(duration_s * fs))
    rng = np.random.default_rng(seed)
    if design == "thesis":
        peak = 10e3
        return _shape_noise(n, fs, lambda f: np.sqrt(jonswap(f, peak) / jonswap(np.array([peak]), peak)), rng)
    if design == "wideband":
        lo, hi = 5e3, min(40e3, 0.4 * fs)

        def amp(f):
            edge = 0.05 * (hi - lo)                 # smooth band edges: low sidelobes
            up = np.clip((f - lo) / edge + 0.5, 0, 1)
            down = np.clip((hi - f) / edge + 0.5, 0, 1)
            return np.sin(0.5 * np.pi * up) * np.sin(0.5 * np.pi * down)

        return _shape_noise(n, fs, amp, rng)
    raise ValueError(f"unknown burst design {design!r} (expected one of {DESIGNS})")


@dataclass(frozen=True)
class AutocorrelationStats:
    mainlobe_s: float            # full width at half maximum of |autocorrelation|
    sidelobe_db: float           # highest |autocorrelation| outside the main lobe, dB re peak
    bandwidth_hz: float          # RMS bandwidth about the mean frequency


def autocorrelation_stats(burst: np.ndarray, fs: float) -> AutocorrelationStats:
    n = burst.size
    spec = np.fft.rfft(burst, 2 * n)
    ac = np.fft.irfft(np.abs(spec) ** 2)[:n]
    env = np.abs(ac / ac[0])
    # |autocorrelation| of a bandpass burst oscillates at its carrier; its envelope (via the
    # analytic signal) gives the main-lobe width that matters for path separation.
    from scipy.signal import hilbert

    full = np.concatenate([ac[:0:-1], ac])
    envelope = np.abs(hilbert(full))
    envelope /= envelope.max()
    centre = n - 1
    half = np.flatnonzero(envelope[centre:] < 0.5)
    width = 2 * (half[0] if half.size else n) / fs
    first_null = np.flatnonzero(np.diff(envelope[centre:]) > 0)
    start = first_null[0] if first_null.size else n - 1
    side = envelope[centre + start:].max() if start < n - 1 else 1e-6
    f = np.fft.rfftfreq(2 * n, 1 / fs)
    p = np.abs(spec) ** 2
    fm = (f * p).sum() / p.sum()
    bw = np.sqrt(((f - fm) ** 2 * p).sum() / p.sum())
    del env
    return AutocorrelationStats(width, 20 * np.log10(max(side, 1e-12)), float(bw))


def burst_file_duration_s(path: Path) -> float:
    """The duration of a burst WAV from its header; an unreadable file is one error line."""
    import soundfile

    try:
        info = soundfile.info(str(path))
    except (RuntimeError, soundfile.LibsndfileError) as exc:
        raise HippolocError(f"burst_file: not a readable WAV ({exc})", path) from None
    if info.frames < 16 or info.samplerate <= 0:
        raise HippolocError(f"burst_file: {info.frames} samples, too short for a burst", path)
    return info.frames / info.samplerate


def load_burst_file(path: Path, fs: float, channel: int = 0) -> np.ndarray:
    """The burst in a WAV (first channel), at the recording's rate ``fs`` (resampled by a
    polyphase filter when the file's rate differs), unit RMS. A silent or non-finite burst is
    one error line."""
    import soundfile
    from fractions import Fraction

    try:
        x, rate = soundfile.read(str(path), dtype="float64", always_2d=True)
    except (RuntimeError, soundfile.LibsndfileError) as exc:
        raise HippolocError(f"burst_file: not a readable WAV ({exc})", path) from None
    x = x[:, channel]
    if rate != fs:
        from scipy.signal import resample_poly

        ratio = Fraction(fs / rate).limit_denominator(1000)
        if abs(float(ratio) - fs / rate) > 1e-6 * fs / rate:
            raise HippolocError(f"burst_file: its rate {rate} Hz is no simple ratio to the "
                                f"recording's {fs:g} Hz; write it at {fs:g} Hz", path)
        x = resample_poly(x, ratio.numerator, ratio.denominator)
    rms = float(np.sqrt(np.mean(x**2))) if x.size else 0.0
    if not np.isfinite(rms) or rms == 0:
        raise HippolocError("burst_file: the burst is silent or not finite", path)
    return x / rms


def schedule_burst(schedule, fs: float) -> np.ndarray | None:
    """The burst a tank's [acoustic.schedule] says its beacons send, at sample rate ``fs``: its
    burst_file, else its design from its seed; None where it is to be learned from the
    recording (burst = "learned")."""
    if schedule.burst_file is not None:
        return load_burst_file(schedule.burst_file, fs)
    if schedule.burst == "learned":
        return None
    return make_burst(schedule.burst, fs, schedule.burst_duration_s, schedule.burst_seed)


def write_burst_file(path: Path, burst: np.ndarray, fs: float) -> None:
    """A burst as a 32-bit float WAV scaled to a 0.9 peak (the beacons' gain sets the level),
    written under a temporary name and renamed."""
    from ..atomic import atomic_path
    from .audio import write_wav

    peak = float(np.max(np.abs(burst)))
    with atomic_path(Path(path)) as tmp:
        write_wav(tmp, Path(path), (0.9 * burst / peak).astype(np.float32), int(round(fs)),
                  subtype="FLOAT", format="WAV")


BURST_MATCH_MIN = 1.3


def match_spectra(burst: np.ndarray, n: int, surrogates: int = 4) -> np.ndarray:
    """The matched filters of burst_match at window length ``n``: row 0 the burst's conjugate
    spectrum, then ``surrogates`` of it (the same spectrum with random phases, seeded)."""
    b = np.asarray(burst, np.float64)
    rng = np.random.default_rng(0)
    B = np.abs(np.fft.rfft(b))
    rows = [b] + [np.fft.irfft(B * np.exp(2j * np.pi * rng.uniform(size=B.size)), b.size)
                  for _ in range(surrogates)]
    return np.conj(np.fft.rfft(np.stack(rows), n, axis=1))


def match_peaks(window_specs: np.ndarray, filters: np.ndarray, valid: int) -> np.ndarray:
    """The highest matched-filter envelope (lags 0..valid-1) of each filter of match_spectra
    over the windows whose rfft are the rows of ``window_specs``: one value per filter. The
    envelope is the magnitude of the inverse FFT of the one-sided cross spectrum (the analytic
    signal's spectrum up to the factor 2 that the ratio cancels)."""
    import scipy.fft

    n = 2 * (window_specs.shape[1] - 1)
    product = window_specs[:, None, :] * filters[None, :, :]
    env = np.abs(scipy.fft.ifft(product, n, axis=2, workers=1)[..., :valid])
    return env.max(axis=(0, 2))


def burst_match(peaks: np.ndarray) -> float:
    """Is this burst in the audio? The highest matched-filter envelope with the burst over the
    highest with its surrogates (match_peaks over the slot windows of the first two seconds).
    A burst that is there stands out of what its spectrum alone explains; another burst of the
    same band does not. Measured on pyroomacoustics rooms (4 x 3 x 1.5 m, JONSWAP bursts, seed
    3): the beacons' burst 6.4 anechoic, 6.0 walls 0.32, 3.1 walls 0.84; another JONSWAP burst
    1.10 / 1.25 / 0.87 (the whole-recording form this replaced: 6.8 / 6.1 / 3.1 and 1.00 /
    1.12 / 0.91). Below BURST_MATCH_MIN replay warns."""
    other = float(np.max(peaks[1:]))
    return float(peaks[0]) / other if other > 0 else float("nan")
