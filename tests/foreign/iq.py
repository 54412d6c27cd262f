"""RTL-SDR captures of the 433 MHz ISM band made the way the band is, not by hippoloc's I/Q
simulator (issue 11): CW beacons from phase accumulators with oscillator phase noise and a
common tuner offset, 2-FSK key fobs (continuous-phase, tones 77 kHz apart, 4.8 kbaud, in
bursts), OOK sensors (Manchester, 2 kbaud), complex noise, and the dongle's 8-bit quantizer,
which clips what is too strong. Written as a raw .cu8 with a manifest, as rtl_sdr makes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FS = 2.048e6
FC = 433.75e6


@dataclass
class Fsk:
    centre_hz: float              # absolute
    level_dbfs: float
    bursts: list = field(default_factory=list)   # [(t0, t1)] seconds
    deviation_hz: float = 38.5e3
    baud: float = 4800.0


@dataclass
class Ook:
    carrier_hz: float
    level_dbfs: float
    bursts: list = field(default_factory=list)
    baud: float = 2000.0


def _gate(t, bursts):
    g = np.zeros(t.size, bool)
    for a, b in bursts:
        g |= (t >= a) & (t < b)
    return g


def make_capture(out: Path, duration_s: float, beacons_hz, beacon_dbfs, *, fsk=(), ook=(),
                 noise_dbfs: float = -55.0, tuner_offset_hz: float = 2.7e3, seed: int = 0,
                 extra_manifest: str = "", iq_extra: str = "") -> Path:
    """Write ``out/capture.cu8`` (and ``dataset.toml`` pointing at ``tank.toml``, which the
    caller provides). ``beacon_dbfs``: per beacon, None for a beacon that is off, a level in
    dBFS, or ``f(t, beacon)`` giving the level per sample."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    n = int(duration_s * FS)
    t = np.arange(n) / FS
    x = np.zeros(n, np.complex128)
    for b, (f, lvl) in enumerate(zip(beacons_hz, beacon_dbfs)):
        if lvl is None:
            continue
        # phase accumulator with a random-walk phase noise (a crystal oscillator, ~1 Hz wide)
        phase = 2 * np.pi * (f - FC + tuner_offset_hz) * t
        phase += np.cumsum(rng.standard_normal(n)) * np.sqrt(2 * np.pi * 1.0 / FS)
        # a level in dBFS, or a function of time giving it per sample (a moving receiver)
        level = lvl(t, b) if callable(lvl) else lvl
        x += 10 ** (np.asarray(level) / 20) * np.exp(1j * (phase + rng.uniform(0, 2 * np.pi)))
    for d in fsk:
        bits = rng.integers(0, 2, int(duration_s * d.baud) + 2)
        sym = bits[(t * d.baud).astype(int)] * 2 - 1
        inst = (d.centre_hz - FC + tuner_offset_hz) + d.deviation_hz * sym
        phase = 2 * np.pi * np.cumsum(inst) / FS
        x += _gate(t, d.bursts) * 10 ** (d.level_dbfs / 20) * np.exp(1j * phase)
    for o in ook:
        bits = rng.integers(0, 2, int(duration_s * o.baud) + 2)
        half = ((t * o.baud * 2).astype(int)) % 2             # Manchester: bit then its inverse
        on = np.where(half == 0, bits[(t * o.baud).astype(int)], 1 - bits[(t * o.baud).astype(int)])
        x += (_gate(t, o.bursts) * on) * 10 ** (o.level_dbfs / 20) * \
            np.exp(1j * 2 * np.pi * (o.carrier_hz - FC + tuner_offset_hz) * t)
    sigma = 10 ** (noise_dbfs / 20) / np.sqrt(2)
    x += sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    iq = np.empty(2 * n, np.float64)
    iq[0::2], iq[1::2] = x.real, x.imag
    (np.clip(np.round(127.5 + 127.5 * iq), 0, 255).astype(np.uint8)).tofile(out / "capture.cu8")
    (out / "dataset.toml").write_text(f"""format_version = 1
name = "foreign-ism"
tank = "tank.toml"
{extra_manifest}
[iq]
path = "capture.cu8"
sample_rate_hz = {FS}
center_frequency_hz = {FC}
{iq_extra}

[estimation]
dimensions = 2
plane_depth_m = 0.4
""")
    return out


def moving_receiver_dataset(d, seconds: float = 20.0, seed: int = 0, depth_m: float | None = None) -> Path:
    """A receiver driven round a rectangle at 0.12 m/s in the bundled tank: beacon levels from
    the bundled calibration's URSM along the path (not hippoloc's simulator) with slow
    log-normal fading (an AR(1) in dB: 1.5 dB, 0.3 s), a continuous capture, truth at 20 Hz.
    The manifest's 2-D plane is at the beacons' 0.4 m; ``depth_m``: the receiver runs at this
    depth instead (off the plane), and a depth sensor's file (1 cm noise at 10 Hz) says so."""
    import shutil

    from hippoloc.calibration.file import load_calibration, write_calibration
    from hippoloc.config import load_tank_config
    from hippoloc.em.model import RssModel

    d = Path(d)
    bundled = Path(__file__).resolve().parents[2] / "datasets" / "em-rectangle-inside"
    tank = load_tank_config(bundled / "tank.toml")
    cal = load_calibration(bundled / "true-model.toml")
    depth = 0.4 if depth_m is None else float(depth_m)
    model = RssModel.from_config(tank.em, tank.water, cal, dims=2, plane_z_m=depth)
    corners = np.array([[1.4, 0.9], [2.6, 0.9], [2.6, 1.5], [1.4, 1.5], [1.4, 0.9]])
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])

    def position(t):
        s = (0.12 * t) % cum[-1]
        k = np.clip(np.searchsorted(cum, s, "right") - 1, 0, 3)
        u = (s - cum[k]) / seg[k]
        return corners[k] + u[:, None] * (corners[k + 1] - corners[k])

    rng = np.random.default_rng(seed)
    grid = np.arange(0, seconds + 0.02, 0.01)                    # levels on a 10 ms grid
    mean = np.array([model.h(p) for p in position(grid)])        # (T, 4) dBFS
    fade = np.zeros_like(mean)
    a = np.exp(-0.01 / 0.3)
    for k in range(1, grid.size):
        fade[k] = a * fade[k - 1] + np.sqrt(1 - a * a) * 1.5 * rng.standard_normal(4)
    levels = mean + fade

    def level(t, b):
        return np.interp(t, grid, levels[:, b])

    extra = 'calibration = "cal.toml"'
    if depth_m is not None:
        extra += '\n[depth]\npath = "depth.csv"\nsigma_m = 0.01\n'
    make_capture(d, seconds, [b.frequency_hz for b in tank.em.beacons], [level] * 4, noise_dbfs=-70,
                 seed=seed, extra_manifest=extra)
    if depth_m is not None:
        td = np.arange(0, seconds, 0.1)
        dd = depth + 0.01 * rng.standard_normal(td.size)
        (d / "depth.csv").write_text("t_s,depth_m\n" + "".join(f"{t:.3f},{z:.4f}\n" for t, z in zip(td, dd)))
    shutil.copy(bundled / "tank.toml", d / "tank.toml")
    write_calibration(d / "cal.toml", cal)
    tt = np.arange(0, seconds, 0.05)
    rows = "".join(f"{t:.3f},{p[0]:.4f},{p[1]:.4f},{depth}\n" for t, p in zip(tt, position(tt)))
    (d / "truth.csv").write_text("t_s,x_m,y_m,z_m\n" + rows)
    text = (d / "dataset.toml").read_text()
    (d / "dataset.toml").write_text(text.replace("[estimation]", '[ground_truth]\npath = "truth.csv"\n\n[estimation]'))
    return d
