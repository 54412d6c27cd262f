"""Acoustic recordings from pyroomacoustics, the field's room-acoustics library (issue 19): a
third source of test data beside hippoloc's simulator and the image-source generator in
``foreign/acoustic.py``, sharing none of their signal code (only the latter's writer of the
dataset's manifest).

- Rooms: ``pyroomacoustics.ShoeBox`` with its image-source model and its own fractional-delay
  RIR synthesis (tanks of any size; the walls' and floor's pressure reflection coefficient
  ``walls``, the water surface's ``surface``). pyroomacoustics' walls reflect with a positive
  sign (an energy absorption); a water surface is pressure-release (a negative coefficient),
  so the sign of every image with an odd number of surface reflections is flipped on the
  library's own damping before it builds the RIR. The image order is capped at ``max_order``
  (the late tail beyond it is not modelled; say so where a figure depends on it).
- The schedule: the beacons take turns in slots of ``slot_s`` (gapless when the burst fills
  the slot), the beacons' clock ``drift_ppm`` fast against the receiver's, the recording
  starting mid-slot with any beacon; per slot one RIR at the receiver's position then.
- Bursts of several families (``burst_family``): sums of sinusoids with a JONSWAP-like
  spectrum of chosen relative width, linear chirps, MLS-coded BPSK, or any array.
- Noise: white, band-passed by a Butterworth filter (not the burst's shape), at ``snr_db``
  against the direct path's mean power; 16-bit PCM, optional clipping.

The truth at 20 Hz; a depth sensor at 10 Hz with 1 cm noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io.wavfile
import scipy.signal

C_WATER = 1482.0
FDL_DELAY = None           # pyroomacoustics' RIRs start fdl // 2 samples late (read at run time)


@dataclass(frozen=True)
class Room:
    size_m: tuple = (2.4, 2.4, 1.0)
    walls: float | None = None        # pressure reflection of walls and floor; None: anechoic
    surface: float = -0.95            # of the water surface (pressure release: negative)
    max_order: int = 12

    def beacons(self) -> np.ndarray:
        """Four beacons near the corners, 12 % in from the walls, at 30 % of the depth."""
        L, W, H = self.size_m
        m = 0.12
        return np.array([[m * L, m * W, 0.3 * H], [(1 - m) * L, m * W, 0.3 * H],
                         [(1 - m) * L, (1 - m) * W, 0.3 * H], [m * L, (1 - m) * W, 0.3 * H]])

    def depth_m(self) -> float:
        return 0.5 * self.size_m[2]


def burst_family(kind: str, fs: float, duration_s: float, rng, **kw) -> np.ndarray:
    """A unit-RMS burst: ``jonswap`` (sinusoids on a 20 Hz grid, random phases, a peaked
    spectrum about ``peak_hz`` whose relative RMS width is about ``width``), ``chirp`` (linear,
    ``f0``..``f1``, 5 % cosine taper), ``mls`` (an order-``order`` MLS as BPSK at ``chip_hz`` on
    ``carrier_hz``, tapered)."""
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    if kind == "jonswap":
        peak, width = kw.get("peak_hz", 10e3), kw.get("width", 0.3)
        f = np.arange(1e3, min(0.45 * fs, peak * (1 + 6 * width)), 20.0)
        # a peaked spectrum: Gaussian in f about the peak with a f^-5 high-frequency skirt,
        # the Gaussian's width setting the burst's relative bandwidth
        a = np.exp(-0.5 * ((f - peak) / (width * peak)) ** 2) * np.minimum(1.0, (peak / f) ** 2.5)
        keep = a > 1e-3
        f, a = f[keep], a[keep]
        ph = rng.uniform(0, 2 * np.pi, f.size)
        x = np.zeros(n)
        for c in range(0, f.size, 256):
            s = slice(c, c + 256)
            x += (a[s, None] * np.cos(2 * np.pi * f[s, None] * t[None] + ph[s, None])).sum(0)
    elif kind == "chirp":
        x = scipy.signal.chirp(t, kw.get("f0", 5e3), duration_s, kw.get("f1", 30e3), method="linear")
        x *= scipy.signal.windows.tukey(n, 0.05)
    elif kind == "mls":
        order = kw.get("order", 9)
        state = rng.integers(0, 2, order)
        state[0] = 1                                   # a register of zeros stays zero
        chips = scipy.signal.max_len_seq(order, state=state)[0]
        chip_hz, carrier = kw.get("chip_hz", 10e3), kw.get("carrier_hz", 20e3)
        idx = np.minimum((t * chip_hz).astype(int) % chips.size, chips.size - 1)
        x = (2.0 * chips[idx] - 1.0) * np.cos(2 * np.pi * carrier * t)
        x *= scipy.signal.windows.tukey(n, 0.05)
    else:
        raise ValueError(f"unknown burst family {kind!r}")
    return x / np.sqrt(np.mean(x ** 2))


def receiver_path(room: Room, t: np.ndarray, speed: float) -> np.ndarray:
    """A rectangle inside the beacons' square (30 % in from each wall), at constant speed, at
    the room's receiver depth."""
    L, W, _ = room.size_m
    x0, x1, y0, y1 = 0.3 * L, 0.7 * L, 0.3 * W, 0.7 * W
    per = 2 * (x1 - x0 + y1 - y0)
    s = np.mod(np.asarray(t, float) * speed, per)
    p = np.empty((s.size, 3))
    p[:, 2] = room.depth_m()
    a, b, c = x1 - x0, x1 - x0 + y1 - y0, 2 * (x1 - x0) + y1 - y0
    for i, si in enumerate(s):
        if si < a:
            p[i, :2] = (x0 + si, y0)
        elif si < b:
            p[i, :2] = (x1, y0 + si - a)
        elif si < c:
            p[i, :2] = (x1 - (si - b), y1)
        else:
            p[i, :2] = (x0, y1 - (si - c))
    return p


def room_rir(room: Room, src: np.ndarray, mic: np.ndarray, fs: int) -> tuple[np.ndarray, int]:
    """pyroomacoustics' RIR from ``src`` to ``mic`` (tank frame, z down from the surface) and
    the library's delay in samples (its RIR's time zero)."""
    import pyroomacoustics as pra

    pra.constants.set("c", C_WATER)
    L, W, H = room.size_m
    to_pra = lambda p: [p[0], p[1], H - p[2]]          # noqa: E731  pra: z up from the floor
    if room.walls is None:
        r = pra.ShoeBox([L, W, H], fs=fs, max_order=0, air_absorption=False)
    else:
        a_w = 1.0 - room.walls ** 2
        mats = {w: pra.Material(a_w) for w in ("east", "west", "north", "south", "floor")}
        mats["ceiling"] = pra.Material(1.0 - room.surface ** 2)
        r = pra.ShoeBox([L, W, H], fs=fs, materials=mats, max_order=room.max_order, air_absorption=False)
    r.add_source(to_pra(src))
    r.add_microphone(to_pra(mic))
    r.image_source_model()
    if room.walls is not None and room.surface < 0:
        s = r.sources[0]
        z0 = H - src[2]
        zi = s.images[2]
        q_even = (zi - z0) / (2 * H)
        q = np.where(np.abs(q_even - np.round(q_even)) < 1e-6, q_even, (zi + z0) / (2 * H))
        surface_hits = np.abs(np.round(q)).astype(int)   # reflections off z = H (the surface)
        s.damping = s.damping * np.where(surface_hits % 2 == 1, -1.0, 1.0)[None, :]
    r.compute_rir()
    return np.asarray(r.rir[0][0], float), pra.constants.get("frac_delay_length") // 2


def make_room_recording(out: Path, room: Room, burst: np.ndarray, *, fs: int = 117000,
                        slot_s: float = 0.075, duration_s: float = 8.0, snr_db: float = 20.0,
                        drift_ppm: float = 20.0, speed: float = 0.1, seed: int = 0,
                        clip: float | None = None, burst_file: bool = True) -> dict:
    """Write ``out/audio.wav``, ``truth.csv``, ``depth.csv``, ``tank.toml`` and ``dataset.toml``
    (no schedule start, no first beacon; with ``burst_file`` the burst as ``burst.wav``, given
    to the chain as the beacons' own). Returns what only the generator knows."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    beacons = room.beacons()
    n_total = int(duration_s * fs)
    y = np.zeros(n_total + int(0.5 * fs))
    t0 = rng.uniform(0.1, 0.9) * slot_s
    first = int(rng.integers(4))
    period = slot_s * (1 + drift_ppm * 1e-6)
    direct_power = []
    k = 0
    while True:
        te = t0 + (k - 1) * period                    # slot -1 began before the recording
        if te > duration_s:
            break
        beacon = (first + k - 1) % 4
        p = receiver_path(room, np.array([max(te, 0.0) + 0.5 * slot_s]), speed)[0]
        rir, lag = room_rir(room, beacons[beacon], p, fs)
        seg = scipy.signal.fftconvolve(burst, rir)
        start = te * fs - lag                          # the library's RIR starts lag samples late
        base = int(np.floor(start))
        frac = start - base
        if frac > 1e-9:                                # the sub-sample part of the emission time
            n = np.arange(seg.size + 1, dtype=float)
            seg = np.interp(n - frac, np.arange(seg.size), seg, left=0.0, right=0.0)
        a, b = max(base, 0), min(base + seg.size, y.size)
        if b > a:
            y[a:b] += seg[a - base: b - base]
        direct_power.append(float(np.max(np.abs(rir))) ** 2)
        k += 1
    y = y[:n_total]
    sos = scipy.signal.butter(4, [1e3, min(45e3, 0.45 * fs)], "bandpass", fs=fs, output="sos")
    noise = scipy.signal.sosfilt(sos, rng.standard_normal(n_total))
    # the SNR against the burst's mean power at the direct path's level
    signal_power = np.mean(direct_power) * np.mean(burst ** 2)
    noise *= np.sqrt(signal_power / 10 ** (snr_db / 10) / np.mean(noise ** 2))
    y = y + noise
    y *= 0.3 / np.percentile(np.abs(y), 99.99)
    if clip is not None:
        y = np.clip(y, -clip, clip) / clip * 0.999
    pcm = np.clip(np.round(y * 32767), -32768, 32767).astype(np.int16)
    scipy.io.wavfile.write(out / "audio.wav", fs, pcm)
    tt = np.arange(0, duration_s, 0.05)
    with open(out / "truth.csv", "w") as fh:
        fh.write("t_s,x_m,y_m,z_m\n")
        for t, q in zip(tt, receiver_path(room, tt, speed)):
            fh.write(f"{t:.3f},{q[0]:.5f},{q[1]:.5f},{q[2]:.5f}\n")
    td = np.arange(0, duration_s, 0.1)
    with open(out / "depth.csv", "w") as fh:
        fh.write("t_s,depth_m\n")
        for t, z in zip(td, room.depth_m() + 0.01 * rng.standard_normal(td.size)):
            fh.write(f"{t:.3f},{z:.5f}\n")
    if burst_file:
        pcm_b = np.clip(np.round(burst / np.max(np.abs(burst)) * 32767 * 0.9), -32768, 32767).astype(np.int16)
        scipy.io.wavfile.write(out / "burst.wav", fs, pcm_b)
    from .acoustic import write_manifest       # the dataset format, shared; nothing of its physics

    write_manifest(out, fs, slot_s, "burst.wav" if burst_file else None, size_m=room.size_m, beacons=beacons,
                   burst_s=burst.size / fs, plane_depth_m=room.depth_m(), name="pyroomacoustics-room",
                   tank_name="pyroomacoustics-room")
    return {"schedule_start_s": t0 - period, "first_beacon": f"A{(first - 1) % 4 + 1}", "drift_ppm": drift_ppm}


BURST_KINDS = ("jonswap", "thesis", "chirp", "mls", "wideband")


def family_member(seed: int) -> dict:
    """One member of the test family (issue 19), drawn from ``seed``: a burst design (JONSWAP-
    like sums of sinusoids of relative width 0.2-0.6, hippoloc's thesis design of any seed,
    linear chirps, MLS-BPSK, hippoloc's wide-band design), a room (anechoic or walls 0.1-0.95,
    surface -0.7 to -0.98, tanks from 2 x 1 x 1 to 10 x 5 x 3 m), SNR 10-30 dB, drift -50..+50
    ppm, speed 0-0.3 m/s. The recording starts mid-slot (make_room_recording)."""
    rng = np.random.default_rng(10_000 + seed)
    kind = BURST_KINDS[seed % len(BURST_KINDS)]
    L = float(rng.uniform(2.0, 10.0))
    size = (round(L, 2), round(float(rng.uniform(1.0, min(5.0, L))), 2), round(float(rng.uniform(1.0, 3.0)), 2))
    walls = None if rng.random() < 0.2 else round(float(rng.uniform(0.1, 0.95)), 2)
    room = Room(size_m=size, walls=walls, surface=round(float(rng.uniform(-0.98, -0.7)), 2),
                max_order=12 if max(size) < 5 else 8)
    spec = {"kind": kind}
    if kind == "jonswap":
        spec["width"] = round(float(rng.uniform(0.2, 0.6)), 2)
    elif kind == "chirp":
        f0 = float(rng.uniform(3e3, 10e3))
        spec.update(f0=f0, f1=float(rng.uniform(f0 + 5e3, 40e3)))
    elif kind == "mls":
        spec.update(chip_hz=float(rng.uniform(4e3, 15e3)), carrier_hz=float(rng.uniform(15e3, 30e3)))
    elif kind in ("thesis", "wideband"):
        spec["seed"] = int(rng.integers(0, 1000))
    return {"seed": seed, "room": room, "burst": spec, "snr_db": round(float(rng.uniform(10, 30)), 1),
            "drift_ppm": round(float(rng.uniform(-50, 50)), 1), "speed": round(float(rng.uniform(0.0, 0.3)), 3),
            "burst_s": 0.075 if kind != "wideband" else 0.03}


def member_burst(member: dict, fs: int = 117000) -> np.ndarray:
    """The member's burst; hippoloc's own designs (thesis, wideband) from hippoloc itself, as a
    user of them would make them, the others from this module."""
    spec = dict(member["burst"])
    kind = spec.pop("kind")
    if kind in ("thesis", "wideband"):
        from hippoloc.acoustic.bursts import make_burst

        b = make_burst(kind, fs, member["burst_s"], spec["seed"])
        return b / np.sqrt(np.mean(b ** 2))
    return burst_family(kind, fs, member["burst_s"], np.random.default_rng(member["seed"]), **spec)
