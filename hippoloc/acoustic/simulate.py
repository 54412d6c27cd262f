"""Acoustic simulator (``hippoloc simulate acoustic``): beacons send their bursts in the
schedule, sound travels to a moving receiver with fractional delays and spherical spreading,
optionally reverberates in the tank, and the receiver records it with noise at a given SNR and
a clock that drifts against the beacon controller's.

Reverberation: image sources of the rectangular tank (Allen & Berkley 1979) with signed
pressure reflection coefficients: walls and floor sqrt(0.84) (an energy reflection like
concrete or glass), the water surface -0.95. Images are kept up to the path length over which
the reverberant energy decays by 40 dB (Eyring's reverberation time, scaled), so the tail of
one burst reaches into the next slot as it does in a real tank.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from .. import __version__
from ..atomic import atomic_path
from ..config import TankConfig
from ..csvio import write_csv_atomic
from ..errors import HippolocError
from ..tomlcheck import load_toml
from ..simulation.receiver_paths import Path as TrajPath, rectangle, waypoint_path
from .bursts import make_burst
from .sound_speed import air_sound_speed, water_sound_speed

SCENARIOS = ("rectangle", "static")
DEPTH_SIGMA_M = 0.01


@dataclass(frozen=True)
class AcousticSimSettings:
    scenario: str = "rectangle"
    seed: int = 1
    medium: str = "water"
    reverb: bool = False
    burst: str | None = None              # default: the tank config's schedule
    sample_rate_hz: float | None = None   # default 117 kHz in water, 47 kHz in air
    snr_db: float = 20.0
    drift_ppm: float = 5.0                # beacon controller clock against the receiver's
    duration_s: float | None = None       # default: one lap / the static points
    wall_energy_reflection: float = 0.84
    surface_reflection: float = -0.95
    reverb_decay_db: float = 40.0
    receiver_depth_m: float | None = None  # default: 0.2 m below the beacons

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise HippolocError(f"unknown scenario {self.scenario!r} (choose from {', '.join(SCENARIOS)})")
        if self.medium not in ("water", "air"):
            raise HippolocError(f"medium must be 'water' or 'air', got {self.medium!r}")


def sound_speed_for(tank: TankConfig, medium: str, depth_m: float = 0.5) -> float:
    if medium == "air":
        return air_sound_speed(tank.water.temperature_c)
    return water_sound_speed(tank.water.temperature_c, tank.water.salinity_psu, depth_m)


def image_sources(src, size, max_dist: float, beta_walls: float, beta_surface: float,
                  beta_floor: float):
    """Image positions (M, 3) and their signed reflection products (M,) for a source in the box
    [0, Lx] x [0, Ly] x [0, Lz] (z = 0 the surface), out to ``max_dist`` from the source."""
    src = np.asarray(src, float)
    L = np.asarray(size, float)
    nmax = np.ceil(max_dist / (2 * L)).astype(int) + 1
    coords, gains = [], []
    for axis in range(3):
        n = np.arange(-nmax[axis], nmax[axis] + 1)
        c0 = 2 * n * L[axis] + src[axis]          # q = 0: even number of reflections
        c1 = 2 * n * L[axis] - src[axis]          # q = 1: odd
        # reflections at the wall at 0 (|n - q|) and at the wall at L (|n|)
        b0 = beta_surface if axis == 2 else beta_walls
        b1 = beta_floor if axis == 2 else beta_walls
        g0 = b0 ** np.abs(n) * b1 ** np.abs(n)
        g1 = b0 ** np.abs(n - 1) * b1 ** np.abs(n)
        coords.append(np.concatenate([c0, c1]))
        gains.append(np.concatenate([g0, g1]))
    X, Y, Z = np.meshgrid(*coords, indexing="ij")
    G = gains[0][:, None, None] * gains[1][None, :, None] * gains[2][None, None, :]
    pos = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    g = G.ravel()
    keep = np.linalg.norm(pos - src, axis=1) <= max_dist + np.linalg.norm(L)
    return pos[keep], g[keep]


def eyring_rt60(size, energy_reflection: float, c: float) -> float:
    L = np.asarray(size, float)
    V = L.prod()
    S = 2 * (L[0] * L[1] + L[0] * L[2] + L[1] * L[2])
    return 24 * np.log(10) * V / (c * S * -np.log(energy_reflection))


def _sinc_taps(frac: np.ndarray, half: int = 8):
    """Windowed-sinc fractional-delay taps (K, 2 half) for delays frac in [0, 1)."""
    n = np.arange(-half + 1, half + 1)
    t = n[None, :] - frac[:, None]
    w = 0.5 + 0.5 * np.cos(np.pi * t / (half + 1))
    return np.sinc(t) * w, n


def scenario_path(tank: TankConfig, name: str, z: float, duration_s: float | None) -> TrajPath:
    pos = tank.acoustic and np.array([b.position_m for b in tank.acoustic.beacons])
    lo, hi = pos[:, :2].min(0), pos[:, :2].max(0)
    mid, span = (lo + hi) / 2, hi - lo
    if name == "rectangle":
        # small-scale rectangles like thesis Figs. 3.4/3.6 (O(0.1 m)), 0.06 m/s
        a, b = mid - 0.05 * span, mid + 0.05 * span
        lap = 2 * ((b - a).sum())
        laps = max(1.0, (duration_s or 0) * 0.06 / lap)
        return waypoint_path(rectangle(a[0], a[1], b[0], b[1], z, laps=laps), 0.06, start_dwell_s=1.0)
    if name == "static":
        frac = np.array([[0.5, 0.5], [0.3, 0.35], [0.7, 0.35], [0.7, 0.65], [0.3, 0.65]])
        pts = np.column_stack([lo + frac * span, np.full(len(frac), z)])
        dwell = max(8.0, (duration_s or 0) / len(frac))
        return waypoint_path(pts, 0.1, dwell_s=dwell)
    raise HippolocError(f"unknown scenario {name!r}")


def simulate_acoustic(out_dir: str | Path, settings: AcousticSimSettings, tank_path=None,
                      progress=None) -> Path:
    from ..simulation.output import prepare

    out_dir, tank_path, tank = prepare(out_dir, tank_path, "acoustic")
    ac = tank.acoustic
    sched = ac.schedule
    design = settings.burst or sched.burst
    fs = settings.sample_rate_hz or (117e3 if settings.medium == "water" else 47e3)
    rng = np.random.default_rng(settings.seed)
    beacons = np.array([b.position_m for b in ac.beacons])
    z_r = settings.receiver_depth_m if settings.receiver_depth_m is not None else min(
        float(beacons[:, 2].mean()) + 0.2, tank.tank.size_m[2] - 0.05)
    c = sound_speed_for(tank, settings.medium, z_r)
    path = scenario_path(tank, settings.scenario, z_r, settings.duration_s)
    duration = settings.duration_s or path.duration_s
    burst = make_burst(design, fs, sched.burst_duration_s, sched.burst_seed)
    id_index = {b.id: i for i, b in enumerate(ac.beacons)}
    order = [id_index[b] for b in sched.order]
    n_order = len(order)
    shift = int(rng.integers(n_order))            # which beacon sends in the first slot
    t_start = 0.05 + 0.01 * rng.random()          # unknown to the receiver
    rate = 1.0 + settings.drift_ppm * 1e-6        # beacon clock against the receiver's
    n_total = int(duration * fs)
    y = np.zeros(n_total + int(fs))

    if settings.reverb:
        rt60 = eyring_rt60(tank.tank.size_m, settings.wall_energy_reflection, c)
        max_dist = c * rt60 * settings.reverb_decay_db / 60.0
        bw = np.sqrt(settings.wall_energy_reflection)
        images = [image_sources(b, tank.tank.size_m, max_dist, bw, settings.surface_reflection, bw)
                  for b in beacons]
    else:
        rt60, max_dist = 0.0, np.inf
        images = [(b[None, :], np.ones(1)) for b in beacons]

    slot = 0
    n_slots = int((duration - t_start - sched.slot_s) / (sched.slot_s * rate))
    ranges = []
    while slot < n_slots:
        b = order[(slot + shift) % n_order]
        t_emit = t_start + slot * sched.slot_s * rate
        p = path.position(t_emit + 0.5 * sched.burst_duration_s)[0]
        pos, gain = images[b]
        d = np.linalg.norm(pos - p, axis=1)
        keep = d <= max_dist
        d, g = d[keep], gain[keep] / np.maximum(d[keep], 0.05)
        ranges.append(np.linalg.norm(beacons[b] - p))
        delay = (t_emit + d / c) * fs                 # samples, absolute
        base = int(np.floor(delay.min())) - 8
        rel = delay - base
        ints = np.floor(rel).astype(int)
        taps, n = _sinc_taps(rel - ints)
        idx = (ints[:, None] + n[None, :]).ravel()
        rir = np.bincount(idx, (taps * g[:, None]).ravel(), minlength=idx.max() + 1)
        m = burst.size + rir.size - 1
        nfft = 1 << int(np.ceil(np.log2(m)))
        sig = np.fft.irfft(np.fft.rfft(burst, nfft) * np.fft.rfft(rir, nfft), nfft)[:m]
        end = min(base + m, y.size)
        if base < y.size:
            y[base:end] += sig[: end - base]
        slot += 1
        if progress:
            progress(slot, n_slots)
    y = y[:n_total]
    r_med = float(np.median(ranges))
    p_signal = float(np.mean(burst**2)) / r_med**2
    y += rng.standard_normal(y.size) * np.sqrt(p_signal / 10 ** (settings.snr_db / 10))
    y *= 0.5 / np.max(np.abs(y))                   # half full scale: no clipping

    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        from .audio import write_wav

        write_wav(tmp / "audio.wav", Path(out_dir) / "audio.wav", y.astype(np.float32), int(round(fs)),
                  subtype="PCM_16")
        cfg = load_toml(tank_path)
        cfg["acoustic"]["schedule"]["burst"] = design
        (tmp / "tank.toml").write_text(tomli_w.dumps(cfg))
        t_truth = np.arange(0.0, duration, 0.05)
        write_csv_atomic(tmp / "truth.csv", ["t_s", "x_m", "y_m", "z_m"],
                         np.column_stack([t_truth, path.position(t_truth)]))
        t_depth = np.arange(0.0, duration, 0.1)
        depth = path.position(t_depth)[:, 2] + DEPTH_SIGMA_M * rng.standard_normal(t_depth.size)
        write_csv_atomic(tmp / "depth.csv", ["t_s", "depth_m"], np.column_stack([t_depth, depth]))
        manifest = {
            "format_version": 1,
            "name": f"acoustic-{settings.scenario}-{settings.medium}" + ("-reverb" if settings.reverb else ""),
            "description": (f"Simulated acoustic dataset: {design} burst, {settings.medium}, "
                            f"{fs / 1e3:g} kHz, SNR {settings.snr_db:g} dB, "
                            + ("reverberant tank" if settings.reverb else "no reflections")),
            "tank": "tank.toml",
            "audio": {"path": "audio.wav", "sample_rate_hz": float(fs),
                      "medium": settings.medium,
                      # the beacon controller's log: when slot 0 began and who sent in it
                      "schedule_start_s": float(t_start),
                      "first_beacon": ac.beacons[order[shift % n_order]].id},
            "ground_truth": {"path": "truth.csv"},
            "depth": {"path": "depth.csv", "sigma_m": DEPTH_SIGMA_M},
            "estimation": {"dimensions": 2, "plane_depth_m": float(z_r)},
            "provenance": {
                "made_by": "hippoloc simulate acoustic", "hippoloc_version": __version__,
                "scenario": settings.scenario, "seed": settings.seed, "medium": settings.medium,
                "burst": design, "sound_speed_m_per_s": c, "snr_db": settings.snr_db,
                "drift_ppm": settings.drift_ppm, "reverb": settings.reverb,
                "rt60_s": rt60, "wall_energy_reflection": settings.wall_energy_reflection,
                "surface_reflection": settings.surface_reflection,
            },
        }
        (tmp / "dataset.toml").write_text(tomli_w.dumps(manifest))
    return out_dir
