"""Acoustic recordings made the way another tool would make them, not by hippoloc's simulator.

What differs from ``hippoloc.acoustic.simulate`` on purpose (issue 11: test data must not share
the chain's assumptions):

- the burst is a sum of random-phase sinusoids on a 20 Hz grid with JONSWAP amplitudes (peak
  10 kHz), cut hard at both ends (no taper), not FFT-shaped noise; or any waveform given;
- the schedule is gapless (burst = slot, the thesis' design), every beacon the same burst, the
  recording starts mid-slot with an arbitrary beacon, the beacon clock runs ``drift_ppm`` fast;
- propagation: per slot an impulse response from image sources up to ``order`` reflections per
  axis (band-limited fractional delays by a Lanczos-windowed sinc) plus a statistical late tail
  (exponentially decaying Gaussian noise, level and decay from the room's volume, surface and
  reflection coefficient by Eyring), not hippoloc's decay-truncated image set;
- noise shaped like the burst's band (JONSWAP), written as 16-bit PCM by scipy.io.wavfile.

The truth is sampled at 20 Hz; a depth sensor at 10 Hz with 1 cm noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io.wavfile
import scipy.signal

TANK = (2.4, 2.4, 1.0)
SIDE = 1.84                                   # thesis: four speakers on a 1.84 m square
BEACONS = np.array([[0.28, 0.28, 0.3], [0.28 + SIDE, 0.28, 0.3],
                    [0.28 + SIDE, 0.28 + SIDE, 0.3], [0.28, 0.28 + SIDE, 0.3]])
DEPTH_M = 0.5
C_WATER = 1482.0


def jonswap_amplitude(f, peak_hz=10e3, gamma=3.3):
    f = np.maximum(np.asarray(f, float), 1.0)
    sigma = np.where(f <= peak_hz, 0.07, 0.09)
    r = np.exp(-((f - peak_hz) ** 2) / (2 * sigma**2 * peak_hz**2))
    s = f**-5.0 * np.exp(-1.25 * (peak_hz / f) ** 4) * gamma**r
    return np.sqrt(s / s.max())


def sinusoid_burst(fs: float, duration_s: float, rng) -> np.ndarray:
    """A JONSWAP-shaped burst as a sum of sinusoids (random phases), hard-edged, unit RMS."""
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    f = np.arange(2e3, 30e3, 20.0)
    a = jonswap_amplitude(f)
    keep = a > 1e-3
    f, a = f[keep], a[keep]
    ph = rng.uniform(0, 2 * np.pi, f.size)
    x = np.zeros(n)
    for chunk in range(0, f.size, 200):
        sl = slice(chunk, chunk + 200)
        x += (a[sl, None] * np.cos(2 * np.pi * f[sl, None] * t[None] + ph[sl, None])).sum(0)
    return x / np.sqrt(np.mean(x**2))


def receiver_path(t: np.ndarray, speed: float) -> np.ndarray:
    """A rectangle inside the beacon square, driven at constant speed, at DEPTH_M."""
    corners = np.array([[0.7, 0.7], [1.7, 0.7], [1.7, 1.5], [0.7, 1.5], [0.7, 0.7]])
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    s = (speed * t) % cum[-1]
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    u = (s - cum[k]) / seg[k]
    xy = corners[k] + u[:, None] * (corners[k + 1] - corners[k])
    return np.column_stack([xy, np.full(t.size, DEPTH_M)])


def _images(src, order: int, beta_wall: float, beta_surface: float):
    """Image sources of a box [0,L]^3 (z = 0 the surface) up to ``order`` reflections per axis."""
    L = np.array(TANK)
    pts, amps = [], []
    axes = []
    for ax in range(3):
        opts = []
        for m in range(-order, order + 1):
            for q in (0, 1):
                pos = 2 * m * L[ax] + (src[ax] if q == 0 else -src[ax])
                lo_refl = abs(m - q)            # reflections at the 0 plane
                hi_refl = abs(m)                # at the L plane
                if lo_refl + hi_refl > order:
                    continue
                b_lo = beta_surface if ax == 2 else beta_wall
                opts.append((pos, b_lo**lo_refl * beta_wall**hi_refl))
        axes.append(opts)
    for x, ax_ in axes[0]:
        for y, ay in axes[1]:
            for z, az in axes[2]:
                pts.append((x, y, z))
                amps.append(ax_ * ay * az)
    return np.array(pts), np.array(amps)


def _add_fractional(ir: np.ndarray, delay_samples: float, amp: float, half: int = 16) -> None:
    k0 = int(np.floor(delay_samples))
    n = np.arange(k0 - half + 1, k0 + half + 1)
    x = n - delay_samples
    w = np.sinc(x) * np.sinc(x / half)            # Lanczos window
    ok = (n >= 0) & (n < ir.size)
    ir[n[ok]] += amp * w[ok]


def make_recording(out: Path, *, duration_s: float = 20.0, fs: float = 117e3, slot_s: float = 0.075,
                   burst: np.ndarray | None = None, walls: float | None = None,
                   surface: float | None = None, order: int = 2, snr_db: float = 20.0,
                   drift_ppm: float = 20.0, speed: float = 0.1, seed: int = 0,
                   clip: float | None = None, write_tank: bool = True) -> dict:
    """Write ``out/audio.wav``, ``truth.csv``, ``depth.csv`` (and a tank.toml / dataset.toml with
    a gapless thesis schedule, no schedule start and no first beacon). ``walls``/``surface``:
    pressure reflection coefficients (None: anechoic). Returns what a user would know and what
    only the generator knows (the true schedule)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    if burst is None:
        burst = sinusoid_burst(fs, slot_s, rng)
    n_total = int(duration_s * fs)
    y = np.zeros(n_total + int(fs))
    t0 = rng.uniform(0.1, 0.9) * slot_s           # first full slot's emission, receiver clock
    first = int(rng.integers(4))
    period = slot_s * (1 + drift_ppm * 1e-6)      # the beacons' slot in the receiver's clock
    reverb = walls is not None
    V, S = np.prod(TANK), 2 * (TANK[0] * TANK[1] + TANK[0] * TANK[2] + TANK[1] * TANK[2])
    if reverb:
        alpha = 1 - np.mean([walls**2] * 5 + [surface**2])
        t60 = 24 * np.log(10) * V / (C_WATER * S * -np.log(1 - alpha))
        tail_s = min(1.2 * t60, 0.4)
    else:
        tail_s = 0.01
    n_ir = int(tail_s * fs) + 64
    nfft = 1 << int(np.ceil(np.log2(n_ir + burst.size)))
    B = np.fft.rfft(burst, nfft)
    k = 0
    direct_power = []
    while True:
        te = t0 + k * period - slot_s             # slot -1 starts before the recording
        if te > duration_s:
            break
        beacon = (first + k - 1) % 4
        p = receiver_path(np.array([max(te + 0.5 * slot_s, 0.0)]), speed)[0]
        src = BEACONS[beacon]
        ir = np.zeros(n_ir)
        if reverb:
            pts, amps = _images(src, order, walls, surface)
        else:
            pts, amps = src[None], np.array([1.0])
        d = np.linalg.norm(pts - p, axis=1)
        keep = d / C_WATER < tail_s
        base = int(np.floor(te * fs))
        frac = te * fs - base
        for dist, a in zip(d[keep], amps[keep]):
            _add_fractional(ir, frac + dist / C_WATER * fs, a / dist)
        direct = 1 / np.linalg.norm(src - p)
        direct_power.append(direct**2)
        if reverb:
            t_late = d[keep].max() / C_WATER if keep.sum() > 1 else 0.01
            tt = np.arange(n_ir) / fs
            env = np.sqrt(4 * np.pi * C_WATER / V * np.exp(-13.8 * tt / t60) / fs)
            late = rng.standard_normal(n_ir) * env * (tt >= t_late + frac / fs)
            ir += late
        seg = np.fft.irfft(np.fft.rfft(ir, nfft) * B, nfft)[: n_ir + burst.size]
        lo = base
        a, b = max(lo, 0), min(lo + seg.size, y.size)
        if b > a:
            y[a:b] += seg[a - lo: b - lo]
        k += 1
    y = y[:n_total]
    # noise in the burst's band, at the SNR against the mean direct-path power
    white = np.fft.rfft(rng.standard_normal(n_total))
    f = np.fft.rfftfreq(n_total, 1 / fs)
    noise = np.fft.irfft(white * jonswap_amplitude(f), n_total)
    noise *= np.sqrt(np.mean(direct_power) / 10 ** (snr_db / 10) / np.mean(noise**2))
    y = y + noise
    y *= 0.3 / np.percentile(np.abs(y), 99.99)
    if clip is not None:
        y = np.clip(y, -clip, clip) / clip * 0.999
    pcm = np.clip(np.round(y * 32767), -32768, 32767).astype(np.int16)
    scipy.io.wavfile.write(out / "audio.wav", int(fs), pcm)
    tt = np.arange(0, duration_s, 0.05)
    pos = receiver_path(tt, speed)
    with open(out / "truth.csv", "w") as fh:
        fh.write("t_s,x_m,y_m,z_m\n")
        for t, q in zip(tt, pos):
            fh.write(f"{t:.3f},{q[0]:.5f},{q[1]:.5f},{q[2]:.5f}\n")
    td = np.arange(0, duration_s, 0.1)
    with open(out / "depth.csv", "w") as fh:
        fh.write("t_s,depth_m\n")
        for t, z in zip(td, DEPTH_M + 0.01 * rng.standard_normal(td.size)):
            fh.write(f"{t:.3f},{z:.5f}\n")
    if write_tank:
        write_manifest(out, fs, slot_s)
    return {"schedule_start_s": t0 - slot_s, "first_beacon": f"A{(first - 1) % 4 + 1}",
            "drift_ppm": drift_ppm, "burst": burst}


def write_manifest(out: Path, fs: float, slot_s: float, burst_file: str | None = None,
                   extra_audio: str = "", *, size_m=TANK, beacons=BEACONS, burst_s: float | None = None,
                   plane_depth_m: float = DEPTH_M, name: str = "foreign-gapless",
                   tank_name: str = "thesis-square") -> None:
    """tank.toml and dataset.toml for a recording in ``out``: a gapless thesis schedule
    (``burst_s`` defaults to the slot) of the four ``beacons`` in a tank of ``size_m``, no
    schedule start and no first beacon; the receiver's plane at ``plane_depth_m``. Also
    tests/foreign/room.py's (the format, not the physics, is shared)."""
    lines = "\n".join(f'[[acoustic.beacons]]\nid = "A{i + 1}"\nposition_m = [{b[0]:.6g}, {b[1]:.6g}, {b[2]:.6g}]\n'
                      for i, b in enumerate(beacons))
    burst_line = f'burst_file = "{burst_file}"\n' if burst_file else ""
    L, W, H = size_m
    (out / "tank.toml").write_text(f"""[tank]
name = "{tank_name}"
size_m = [{L}, {W}, {H}]

[water]
temperature_c = 20.0
salinity_psu = 0.0

[acoustic]
channel = 0

{lines}
[acoustic.schedule]
slot_s = {slot_s}
order = ["A1", "A2", "A3", "A4"]
burst = "thesis"
burst_s = {slot_s if burst_s is None else f"{burst_s:.6g}"}
{burst_line}""")
    (out / "dataset.toml").write_text(f"""format_version = 1
name = "{name}"
tank = "tank.toml"

[audio]
path = "audio.wav"
sample_rate_hz = {fs}
medium = "water"
{extra_audio}
[ground_truth]
path = "truth.csv"

[depth]
path = "depth.csv"
sigma_m = 0.01

[estimation]
dimensions = 2
plane_depth_m = {plane_depth_m}
""")
