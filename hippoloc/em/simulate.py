"""EM simulator: RSS from the URSM along a scenario path, turned into RTL-SDR-like I/Q.

Per reading: RSS_i = URSM(R_i; alpha_i, Gamma_i) + wall bias + sigma_i(R_i) n (fading; the
true model is recorded in the dataset as true-model.toml, in the calibration format). The
burst is the sum of tones at the beacon offsets shifted by the tuner's crystal error (ppm),
with random phases, complex Gaussian receiver noise, a DC offset, 8-bit quantization with
clipping at full scale, stored as cu8 SigMF with one capture per burst.
"""

from __future__ import annotations

import datetime as _dt
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from .. import __version__
from ..atomic import atomic_path
from ..calibration.file import BeaconRangeModel, RangeCalibration, write_calibration
from ..config import TankConfig
from ..csvio import write_csv_atomic
from ..errors import HippolocError
from ..iq.writer import SigmfWriter
from ..simulation.receiver_paths import Path as TrajPath, random_walk_path, rectangle, waypoint_path
from . import ursm
from .model import RssModel

SCENARIOS = ("static", "rectangle-inside", "rectangle-outside", "calibration-grid", "random-walk")
TRUTH_RATE_HZ = 20.0
DEPTH_RATE_HZ = 10.0
DEPTH_SIGMA_M = 0.01
START_TIME = _dt.datetime(2026, 1, 1, 12, 0, 0, tzinfo=_dt.timezone.utc)


@dataclass(frozen=True)
class EMSimSettings:
    scenario: str = "rectangle-inside"
    seed: int = 1
    reading_rate_hz: float = 5.0      # bursts per second
    burst_samples: int = 8192         # samples per burst (4 ms at 2.048 MS/s)
    ppm_error: float = 20.0           # tuner crystal error left after ppm_correction
    noise_dbfs: float = -50.0         # receiver noise over the whole band, dB full scale
    dc_offset: complex = 0.01 + 0.005j
    wall_bias_db: float = 0.0         # reflection bias at a wall, decaying over 0.3 m
    gamma_spread_db: float = 1.5      # per-beacon spread of the true Gamma around the prior
    alpha_spread: float = 0.05        # relative per-beacon spread of the true alpha
    reflection_fraction: float = 0.0  # share of the path's waypoints corrupted by a reflection
    reflection_bias_db: float = 6.0   # RSS bias at those waypoints, every beacon
    true_model_path: str | None = None  # use this calibration file as the truth instead of drawing one

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise HippolocError(f"unknown scenario {self.scenario!r} (choose from {', '.join(SCENARIOS)})")
        if self.reading_rate_hz <= 0 or self.burst_samples <= 0:
            raise HippolocError("reading rate and burst length must be > 0")
        if not 0.0 <= self.reflection_fraction <= 1.0:
            raise HippolocError(f"reflection fraction must be in [0, 1], got {self.reflection_fraction}")


def true_range_model(tank: TankConfig, settings: EMSimSettings, rng: np.random.Generator) -> RangeCalibration:
    em = tank.em
    freqs = np.array([b.frequency_hz for b in em.beacons])
    alpha = ursm.plane_wave_alpha(tank.water.conductivity_s_per_m, freqs, tank.water.relative_permittivity)
    alpha = alpha * (1 + settings.alpha_spread * rng.standard_normal(alpha.size))
    gamma = em.prior.gamma_db + settings.gamma_spread_db * rng.standard_normal(alpha.size)
    beacons = tuple(BeaconRangeModel(b.id, float(a), float(g), em.prior.noise_sigma0_db,
                                     em.prior.noise_slope_db_per_m)
                    for b, a, g in zip(em.beacons, alpha, gamma))
    return RangeCalibration(beacons, {"source": "simulation truth", "seed": settings.seed})


def scenario_path(tank: TankConfig, name: str, rng: np.random.Generator) -> tuple[TrajPath, float]:
    """The receiver path of a scenario and its (constant) depth. Geometry is set from the
    beacons' bounding box and the tank, so every scenario fits any tank."""
    pos = tank.em.positions
    lo, hi = pos[:, :2].min(0), pos[:, :2].max(0)
    mid, span = (lo + hi) / 2, hi - lo
    size = np.asarray(tank.tank.size_m[:2])
    z = float(pos[:, 2].mean())
    if name == "rectangle-inside":
        a, b = mid - 0.25 * span, mid + 0.25 * span
        return waypoint_path(rectangle(a[0], a[1], b[0], b[1], z, laps=1.25), 0.1, start_dwell_s=1.0), z
    if name == "rectangle-outside":
        a, b = 0.1 * size, 0.9 * size
        return waypoint_path(rectangle(a[0], a[1], b[0], b[1], z), 0.25, start_dwell_s=1.0), z
    if name == "static":
        frac = np.array([[.1, .15], [.35, .15], [.5, .5], [.62, .42], [.88, .15], [.88, .85],
                         [.62, .62], [.38, .62], [.12, .85], [.5, .33]])
        pts = np.column_stack([frac * size, np.full(len(frac), z)])
        return waypoint_path(pts, 0.2, dwell_s=4.0), z
    if name == "calibration-grid":
        xs = np.linspace(0.12, 0.88, 9) * size[0]
        ys = np.linspace(0.12, 0.88, 7) * size[1]
        pts = [(x, y, z) for j, y in enumerate(ys) for x in (xs if j % 2 == 0 else xs[::-1])]
        return waypoint_path(np.array(pts), 0.3, dwell_s=1.0), z
    if name == "random-walk":
        return random_walk_path(0.1 * size, 0.9 * size, 120.0, 0.05, 2e-3, rng, z_m=z), z
    raise HippolocError(f"unknown scenario {name!r}")


def reflection_waypoints(path: TrajPath, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A random share ``fraction`` of the path's distinct waypoints (M, 3)."""
    pts = np.unique(np.round(path.points_m, 6), axis=0)
    n = int(round(fraction * len(pts)))
    return pts[rng.choice(len(pts), n, replace=False)] if n else np.empty((0, 3))


def reflection_bias(p: np.ndarray, corrupted: np.ndarray, bias_db: float) -> np.ndarray:
    """bias_db for readings within 1 cm of a corrupted waypoint, else 0 (K,)."""
    if not len(corrupted):
        return np.zeros(len(p))
    d = np.linalg.norm(p[:, None, :] - corrupted[None], axis=2).min(axis=1)
    return np.where(d < 0.01, bias_db, 0.0)


def wall_bias_db(p: np.ndarray, tank: TankConfig, bias_db: float) -> np.ndarray:
    """Extra RSS (dB) near the side walls from reflections, largest at the wall (Fig. 3.12)."""
    if bias_db == 0:
        return np.zeros(len(p))
    size = np.asarray(tank.tank.size_m[:2])
    d = np.minimum(p[:, :2], size - p[:, :2]).min(axis=1)
    return bias_db * np.exp(-d / 0.3)


def synthesize_burst(rss_db: np.ndarray, offsets_hz: np.ndarray, fs: float, n: int,
                     rng: np.random.Generator, noise_dbfs: float, dc_offset: complex) -> np.ndarray:
    """cu8 bytes (2n,) of tones with power ``rss_db`` (dB full scale) at ``offsets_hz``."""
    t = np.arange(n) / fs
    amp = 10 ** (np.asarray(rss_db) / 20)
    phase = rng.uniform(0, 2 * np.pi, amp.size)
    x = (amp[:, None] * np.exp(1j * (2 * np.pi * np.outer(offsets_hz, t) + phase[:, None]))).sum(0)
    noise_std = np.sqrt(10 ** (noise_dbfs / 10) / 2)
    x = x + dc_offset + noise_std * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    iq = np.empty(2 * n)
    iq[0::2], iq[1::2] = x.real, x.imag
    return np.clip(np.round(127.5 + 127.5 * iq), 0, 255).astype(np.uint8)


def simulate_em(out_dir: str | Path, settings: EMSimSettings, tank_path: str | Path | None = None,
                progress=None) -> Path:
    """Write a simulated EM dataset to ``out_dir`` (which must not exist or be empty)."""
    from ..simulation.output import prepare

    out_dir, tank_path, tank = prepare(out_dir, tank_path, "em")
    rng = np.random.default_rng(settings.seed)
    truth_model = true_range_model(tank, settings, rng)
    if settings.true_model_path:
        from ..calibration.file import load_calibration

        given = load_calibration(settings.true_model_path)
        given.for_ids(tank.em.ids, settings.true_model_path)
        truth_model = RangeCalibration(given.beacons, {"source": str(settings.true_model_path)})
    path, z_plane = scenario_path(tank, settings.scenario, rng)
    corrupted = reflection_waypoints(path, settings.reflection_fraction, rng)
    model = RssModel.from_config(tank.em, tank.water, truth_model, dims=3)
    fs = tank.em.receiver.sample_rate_hz
    fc = tank.em.receiver.center_frequency_hz
    freqs = np.array([b.frequency_hz for b in tank.em.beacons])
    offsets = freqs - fc + settings.ppm_error * 1e-6 * fc

    burst_s = settings.burst_samples / fs
    starts = np.arange(0.0, path.duration_s - burst_s, 1.0 / settings.reading_rate_hz)
    positions = path.position(starts + burst_s / 2)
    rss = (model.sample(positions, rng)
           + wall_bias_db(positions, tank, settings.wall_bias_db)[:, None]
           + reflection_bias(positions, corrupted, settings.reflection_bias_db)[:, None])

    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        shutil.copyfile(tank_path, tmp / "tank.toml")
        write_calibration(tmp / "true-model.toml", truth_model)
        writer = SigmfWriter(tmp / "em", fs, START_TIME,
                             f"hippoloc simulate em, scenario {settings.scenario}, seed {settings.seed}")
        for k, (t0, r) in enumerate(zip(starts, rss)):
            writer.append(float(t0), synthesize_burst(r, offsets, fs, settings.burst_samples, rng,
                                                      settings.noise_dbfs, settings.dc_offset), fc)
            if progress:
                progress(k + 1, len(starts))
        writer.close()
        t_truth = np.arange(0.0, path.duration_s, 1.0 / TRUTH_RATE_HZ)
        write_csv_atomic(tmp / "truth.csv", ["t_s", "x_m", "y_m", "z_m"],
                         np.column_stack([t_truth, path.position(t_truth)]))
        t_depth = np.arange(0.0, path.duration_s, 1.0 / DEPTH_RATE_HZ)
        depth = path.position(t_depth)[:, 2] + DEPTH_SIGMA_M * rng.standard_normal(t_depth.size)
        write_csv_atomic(tmp / "depth.csv", ["t_s", "depth_m"], np.column_stack([t_depth, depth]))
        manifest = {
            "format_version": 1,
            "name": f"em-{settings.scenario}",
            "description": (f"Simulated EM dataset, scenario {settings.scenario}: "
                            f"{len(starts)} bursts of {settings.burst_samples} samples at "
                            f"{settings.reading_rate_hz:g} Hz."),
            "tank": "tank.toml",
            # The simulator knows the tank's true range model, so the dataset is 'calibrated'
            # with it; replay --calibration overrides.
            "calibration": "true-model.toml",
            "iq": {"path": "em.sigmf-meta", "format": "sigmf"},
            "ground_truth": {"path": "truth.csv"},
            "depth": {"path": "depth.csv", "sigma_m": DEPTH_SIGMA_M},
            "estimation": {"dimensions": 2, "plane_depth_m": z_plane},
            "provenance": {
                "made_by": "hippoloc simulate em",
                "hippoloc_version": __version__,
                "scenario": settings.scenario,
                "seed": settings.seed,
                "true_model": "true-model.toml",
                "ppm_error": settings.ppm_error,
                "noise_dbfs": settings.noise_dbfs,
                "dc_offset": [settings.dc_offset.real, settings.dc_offset.imag],
                "wall_bias_db": settings.wall_bias_db,
                "reflection_bias_db": settings.reflection_bias_db if len(corrupted) else 0.0,
                "reflection_waypoints": corrupted.round(4).tolist(),
                "reading_rate_hz": settings.reading_rate_hz,
                "burst_samples": settings.burst_samples,
            },
        }
        (tmp / "dataset.toml").write_text(tomli_w.dumps(manifest))
    return out_dir
