"""One dataset with both sensors of one receiver path, each from a generator that is not
hippoloc's (issue 30): the audio from pyroomacoustics (tests/foreign/room.py), the I/Q from
phase accumulators and the dongle's quantizer (tests/foreign/iq.py's way), EM beacons at the
mid-sides of the tank. The beacon levels follow the bundled calibration's URSM along the
path plus what that model does not have: slow log-normal fading (an AR(1) in dB, 1.5 dB,
0.3 s) and a multipath ripple fixed in space (per beacon a sum of plane waves in dB, 1.2 dB
RMS, 0.15-0.6 m wavelengths), so that consecutive readings share their error as they do in a
real tank. Written as the docs' format says: a raw .cu8, a WAV, one manifest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .iq import FC, FS
from .room import Room, make_room_recording, receiver_path

BUNDLED = Path(__file__).resolve().parents[2] / "datasets" / "em-rectangle-inside"
FREQS_HZ = (433.90e6, 434.05e6, 434.20e6, 434.35e6)


def em_beacons(room: Room) -> np.ndarray:
    """Four EM beacons at the mid-sides, 10 % in from the walls, in the receiver's plane."""
    L, W, _ = room.size_m
    d = room.depth_m()
    return np.array([[0.5 * L, 0.1 * W, d], [0.9 * L, 0.5 * W, d], [0.5 * L, 0.9 * W, d], [0.1 * L, 0.5 * W, d]])


def _ripple(rng, n_beacons: int, n_waves: int = 6, rms_db: float = 1.2):
    """Per beacon a field in dB over the plane: plane waves of random direction, wavelength and
    phase (multipath standing waves, fixed in space)."""
    k = 2 * np.pi / rng.uniform(0.15, 0.6, (n_beacons, n_waves))
    ang = rng.uniform(0, 2 * np.pi, (n_beacons, n_waves))
    ph = rng.uniform(0, 2 * np.pi, (n_beacons, n_waves))
    amp = rms_db * np.sqrt(2.0 / n_waves)

    def field(xy):                          # (T, 2) -> (T, n_beacons)
        proj = xy[:, 0, None, None] * np.cos(ang) + xy[:, 1, None, None] * np.sin(ang)
        return amp * np.sin(k * proj + ph).sum(axis=2)
    return field


def make_fused_dataset(out: Path, room: Room, burst: np.ndarray, *, duration_s: float = 12.0,
                       snr_db: float = 20.0, drift_ppm: float = 20.0, speed: float = 0.1, seed: int = 0,
                       fading_db: float = 1.5, ripple_db: float = 1.2, noise_dbfs: float = -70.0,
                       audio_start_s: float = 0.0) -> Path:
    """The room recording of make_room_recording plus ``capture.cu8`` along the same path.
    ``audio_start_s``: the WAV starts this late after the I/Q (its first sample is the path at
    that time); the manifest says so in ``audio.start_s``, as a user would write it."""
    from hippoloc.calibration.file import load_calibration, write_calibration
    from hippoloc.config import load_tank_config
    from hippoloc.em.model import RssModel

    out = Path(out)
    make_room_recording(out, room, burst, duration_s=duration_s, snr_db=snr_db, drift_ppm=drift_ppm,
                        speed=speed, seed=seed)
    beacons = em_beacons(room)
    # the tank: the room's, with water's conductivity and the receiver and beacons of the bundled one
    bundled = (BUNDLED / "tank.toml").read_text()
    receiver = bundled[bundled.index("[em.receiver]"):bundled.index("[[em.beacons]]")]
    em = "".join(f'[[em.beacons]]\nid = "B{i + 1}"\nposition_m = [{b[0]:.6g}, {b[1]:.6g}, {b[2]:.6g}]\n'
                 f'frequency_hz = {f:.6g}\n\n' for i, (b, f) in enumerate(zip(beacons, FREQS_HZ)))
    tank = (out / "tank.toml").read_text().replace(
        "salinity_psu = 0.0\n", "salinity_psu = 0.0\nconductivity_s_per_m = 0.06\nrelative_permittivity = 80.0\n")
    tank = tank.replace("[acoustic]\n", receiver + em + "[acoustic]\n", 1)
    (out / "tank.toml").write_text(tank)
    cfg = load_tank_config(out / "tank.toml")
    cal = load_calibration(BUNDLED / "true-model.toml")
    write_calibration(out / "cal.toml", cal)
    model = RssModel.from_config(cfg.em, cfg.water, cal, dims=2, plane_z_m=room.depth_m())

    rng = np.random.default_rng(50_000 + seed)
    total_s = duration_s + audio_start_s
    grid = np.arange(0, total_s + 0.02, 0.01)                  # levels on a 10 ms grid
    # the path at time t of the I/Q is the room path at t - audio_start_s (clamped at its start)
    xy = receiver_path(room, np.maximum(grid - audio_start_s, 0.0), speed)[:, :2]
    mean = np.array([model.h(p) for p in xy])                   # (T, 4) dBFS
    fade = np.zeros_like(mean)
    a = np.exp(-0.01 / 0.3)
    for k in range(1, grid.size):
        fade[k] = a * fade[k - 1] + np.sqrt(1 - a * a) * fading_db * rng.standard_normal(4)
    levels = mean + fade + (_ripple(rng, 4, rms_db=ripple_db)(xy) if ripple_db > 0 else 0.0)

    # CW beacons from phase accumulators (1 Hz random-walk phase noise, a common tuner offset),
    # complex noise, the 8-bit quantizer; written a second at a time
    offset = 2.7e3
    phase = rng.uniform(0, 2 * np.pi, 4)
    n_total = int(total_s * FS)
    chunk = int(FS)
    sigma = 10 ** (noise_dbfs / 20) / np.sqrt(2)
    with open(out / "capture.cu8", "wb") as fh:
        for start in range(0, n_total, chunk):
            n = min(chunk, n_total - start)
            t = (start + np.arange(n)) / FS
            x = sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
            for b, f in enumerate(FREQS_HZ):
                step = 2 * np.pi * (f - FC + offset) / FS
                walk = np.cumsum(rng.standard_normal(n)) * np.sqrt(2 * np.pi * 1.0 / FS)
                ph = phase[b] + step * np.arange(1, n + 1) + walk
                x += 10 ** (np.interp(t, grid, levels[:, b]) / 20) * np.exp(1j * ph)
                phase[b] = ph[-1]
            iq = np.empty(2 * n)
            iq[0::2], iq[1::2] = x.real, x.imag
            fh.write(np.clip(np.round(127.5 + 127.5 * iq), 0, 255).astype(np.uint8).tobytes())
    manifest = (out / "dataset.toml").read_text()
    manifest = manifest.replace('tank = "tank.toml"\n', 'tank = "tank.toml"\ncalibration = "cal.toml"\n'
                                f'\n[iq]\npath = "capture.cu8"\nsample_rate_hz = {FS}\n'
                                f'center_frequency_hz = {FC}\n', 1)
    if audio_start_s:
        manifest = manifest.replace('medium = "water"\n', f'medium = "water"\nstart_s = {audio_start_s}\n', 1)
        # the truth and depth in the I/Q's time: shifted by the audio's start
        for name in ("truth.csv", "depth.csv"):
            lines = (out / name).read_text().splitlines()
            rows = [ln.split(",") for ln in lines[1:]]
            (out / name).write_text(lines[0] + "\n" + "".join(
                f"{float(r[0]) + audio_start_s:.3f}," + ",".join(r[1:]) + "\n" for r in rows))
    (out / "dataset.toml").write_text(manifest)
    return out


def fused_room(out: Path, walls: float | None, seed: int, duration_s: float = 12.0, **kw) -> Path:
    """The thesis design (JONSWAP 75 ms gapless, 117 kHz, 20 ppm, 0.1 m/s) in a 4 x 3 x 1.5 m
    tank with ``walls`` (None: anechoic), both sensors."""
    from .acoustic import sinusoid_burst

    room = Room(size_m=(4.0, 3.0, 1.5), walls=walls, surface=-0.95)
    burst = sinusoid_burst(117000, 0.075, np.random.default_rng(seed))
    return make_fused_dataset(out, room, burst, duration_s=duration_s, seed=seed, **kw)

