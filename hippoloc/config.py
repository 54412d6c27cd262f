"""Tank configuration: geometry, water, EM beacons and receiver, acoustic beacons.

Loaded from TOML (docs/tank-config.md) into frozen dataclasses that validate themselves in
``__post_init__``. Tank frame (DESIGN.md): x along the tank, y across, z positive down from the
water surface; the tank occupies ``[0, size_x] x [0, size_y] x [0, depth]``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import HippolocError
from .tomlcheck import ConfigValueError, TableReader, load_toml


@dataclass(frozen=True)
class Tank:
    size_m: tuple[float, float, float]
    name: str = ""

    def __post_init__(self):
        from .plausible import check

        for s in self.size_m:
            check(s, "tank_size", "tank.size_m")

    def contains(self, p, margin_m: float = 0.0) -> bool:
        p = np.asarray(p, float)
        return bool(np.all(p >= -margin_m) and np.all(p <= np.asarray(self.size_m) + margin_m))


def outside_inner_box(p, size_m, margin_m: float) -> str | None:
    """Why ``p`` lies outside the tank box [0, size] shrunk by ``margin_m`` on every side (where
    setpoints and waypoints must lie), or None when it lies inside."""
    p = np.asarray(p, float)
    lo, hi = np.full(3, margin_m), np.asarray(size_m, float) - margin_m
    if np.all(p >= lo) and np.all(p <= hi):
        return None
    return (f"{p.round(3).tolist()} is outside the tank box less its margin "
            f"[{lo.round(2).tolist()} .. {hi.round(2).tolist()}] m")


@dataclass(frozen=True)
class Water:
    temperature_c: float = 20.0
    salinity_psu: float = 0.0
    conductivity_s_per_m: float = 0.031
    relative_permittivity: float = 80.0

    def __post_init__(self):
        from .plausible import check

        check(self.temperature_c, "water_temperature", "water.temperature_c")
        check(self.salinity_psu, "salinity", "water.salinity_psu")
        check(self.conductivity_s_per_m, "water_conductivity", "water.conductivity_s_per_m")
        if self.relative_permittivity < 1:
            raise ConfigValueError("water.relative_permittivity", "must be >= 1")


@dataclass(frozen=True)
class EMBeacon:
    id: str
    position_m: tuple[float, float, float]
    frequency_hz: float


RTL_SDR_RATE_HZ = (0.2e6, 3.2e6)          # what an RTL-SDR samples at
RTL_SDR_CENTRE_HZ = (24e6, 1.766e9)       # what its R820T tuner reaches


def tuner_gain_problem(gain_db: float) -> str | None:
    """What is wrong with a tuner gain read from a file (None: nothing). The tuner's own steps
    (em/tuner.py) decide what is set; this only refuses what no RTL-SDR tuner has."""
    if not (np.isfinite(gain_db) and -5 <= gain_db <= 60):
        return f"{gain_db} dB is no RTL-SDR tuner gain (0..50 dB)"
    return None


@dataclass(frozen=True)
class EMReceiver:
    center_frequency_hz: float
    sample_rate_hz: float = 2.048e6
    gain_db: float = 20.0
    ppm_correction: float = 0.0

    def __post_init__(self):
        lo, hi = RTL_SDR_RATE_HZ
        if not lo <= self.sample_rate_hz <= hi:
            raise ConfigValueError("em.receiver.sample_rate_hz",
                                   "expected 0.2 to 3.2 MS/s (RTL-SDR range)")
        lo, hi = RTL_SDR_CENTRE_HZ
        if not lo <= self.center_frequency_hz <= hi:
            raise ConfigValueError("em.receiver.center_frequency_hz",
                                   "expected 24 MHz to 1766 MHz (R820T tuner range)")
        problem = tuner_gain_problem(self.gain_db)
        if problem:
            raise ConfigValueError("em.receiver.gain_db", problem)
        from .plausible import check

        check(self.ppm_correction, "crystal_ppm", "em.receiver.ppm_correction")


@dataclass(frozen=True)
class RssProcessing:
    """How RSS readings are made from I/Q (see hippoloc.em.rss)."""

    measurement_rate_hz: float = 20.0
    fft_size: int = 1024
    search_window_hz: float = 50e3
    snr_threshold_db: float = 6.0
    dc_exclusion_hz: float = 10e3
    # Segments of each reading that are transformed (0: all of them). A small computer need not
    # transform all 2.048 MS/s: 16 segments of 1024 at 20 Hz are a sixth of the stream, at the
    # price of a noisier power estimate (docs/raspberry-pi.md, bench/bench_pi_budget.py).
    segments_per_reading: int = 0

    def __post_init__(self):
        if not 0 <= self.segments_per_reading <= 100_000:
            raise ConfigValueError("em.processing.segments_per_reading",
                                   f"{self.segments_per_reading}: expected 0 (all) to 100000")
        from .plausible import check

        check(self.measurement_rate_hz, "reading_rate", "em.processing.measurement_rate_hz")
        # an FFT of 2^20 bins is 8 MB per segment already; 2^40 would need terabytes
        if not 64 <= self.fft_size <= 2 ** 20 or self.fft_size & (self.fft_size - 1):
            raise ConfigValueError("em.processing.fft_size", "expected a power of two from 64 to 2^20")
        if not 0 < self.search_window_hz <= 10e6:
            raise ConfigValueError("em.processing.search_window_hz",
                                   f"{self.search_window_hz:g}: expected > 0 and <= 10 MHz")
        if not -50 <= self.snr_threshold_db <= 100 or not 0 <= self.dc_exclusion_hz <= 10e6:
            raise ConfigValueError("em.processing.snr_threshold_db",
                                   "expected an SNR threshold from -50 to 100 dB and a DC exclusion "
                                   "from 0 to 10 MHz")


@dataclass(frozen=True)
class RangeModelPrior:
    """Range-model parameters used when no calibration file is given.

    alpha comes from the plane-wave attenuation of the water (hippoloc.em.ursm); Gamma and the
    noise model sigma(R) = noise_sigma0_db + noise_slope_db_per_m * R have no physical prior and
    are set here.
    """

    gamma_db: float = -28.0
    noise_sigma0_db: float = 1.0
    noise_slope_db_per_m: float = 0.5

    def __post_init__(self):
        from .plausible import check

        check(self.noise_sigma0_db, "rss_noise_sigma", "em.prior.noise_sigma0_db")
        check(self.noise_slope_db_per_m, "rss_noise_slope", "em.prior.noise_slope_db_per_m")
        check(self.gamma_db, "rss_gamma", "em.prior.gamma_db")


@dataclass(frozen=True)
class EMConfig:
    receiver: EMReceiver
    beacons: tuple[EMBeacon, ...]
    processing: RssProcessing = field(default_factory=RssProcessing)
    prior: RangeModelPrior = field(default_factory=RangeModelPrior)

    def __post_init__(self):
        if len(self.beacons) < 3:
            raise ConfigValueError("em.beacons", "at least 3 beacons are needed to localize")
        check_unique_ids("em.beacons", [b.id for b in self.beacons])
        check_beacon_geometry("em.beacons", [b.position_m for b in self.beacons])
        fc, fs = self.receiver.center_frequency_hz, self.receiver.sample_rate_hz
        win = self.processing.search_window_hz
        guard = 2 * fs / self.processing.fft_size  # Hann main lobe half-width
        for i, b in enumerate(self.beacons):
            key = f"em.beacons[{i}].frequency_hz"
            off = b.frequency_hz - fc
            # The outer ~10 % of an RTL-SDR band roll off in its anti-alias filter.
            if abs(off) + win > 0.45 * fs:
                raise ConfigValueError(key, (
                    f"{b.frequency_hz / 1e6:.3f} MHz (+ search window {win / 1e3:g} kHz) is "
                    f"outside the sampled band {(fc - 0.45 * fs) / 1e6:.3f}-"
                    f"{(fc + 0.45 * fs) / 1e6:.3f} MHz"))
            if abs(off) < win + self.processing.dc_exclusion_hz:
                raise ConfigValueError(key, (
                    f"{b.frequency_hz / 1e6:.3f} MHz is within the search window of the DC spike "
                    f"at the centre frequency {fc / 1e6:.3f} MHz"))
        for (i, a), (j, b) in itertools.combinations(enumerate(self.beacons), 2):
            key = f"em.beacons[{j}].frequency_hz"
            if a.frequency_hz == b.frequency_hz:
                raise ConfigValueError(key, f"duplicate frequency {b.frequency_hz / 1e6:.3f} MHz "
                                            f"(also em.beacons[{i}])")
            if abs(a.frequency_hz - b.frequency_hz) < 2 * win:
                raise ConfigValueError(key, (
                    f"{b.frequency_hz / 1e6:.3f} MHz is closer than two search windows "
                    f"({2 * win / 1e3:g} kHz) to em.beacons[{i}]"))
            # The I/Q image of a at 2 fc - fa must not land in b's search window (FACTS.md).
            if abs(2 * fc - a.frequency_hz - b.frequency_hz) <= win + guard:
                raise ConfigValueError("em.receiver.center_frequency_hz", (
                    f"{fc / 1e6:.3f} MHz puts the I/Q image of beacon {a.id} "
                    f"({a.frequency_hz / 1e6:.3f} MHz) on beacon {b.id} "
                    f"({b.frequency_hz / 1e6:.3f} MHz); move the centre frequency"))

    @property
    def positions(self) -> np.ndarray:
        return np.array([b.position_m for b in self.beacons], float)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(b.id for b in self.beacons)


@dataclass(frozen=True)
class AcousticBeacon:
    id: str
    position_m: tuple[float, float, float]


@dataclass(frozen=True)
class AcousticSchedule:
    """Beacons send one after another in ``order``, each in a slot of ``slot_s`` seconds."""

    slot_s: float
    order: tuple[str, ...]
    burst: str = "wideband"
    burst_s: float | None = None      # default 0.8 slot_s: a guard gap for reverberation tails
    burst_seed: int = 0               # the burst is generated from this seed (hippoloc.acoustic.bursts)
    burst_file: Path | None = None    # the beacons' own burst, a WAV (overrides burst/burst_seed)
    burst_file_s: float | None = None  # its duration

    @property
    def burst_duration_s(self) -> float:
        if self.burst_s is not None:
            return self.burst_s
        if self.burst_file_s is not None:
            return self.burst_file_s
        return 0.8 * self.slot_s

    def __post_init__(self):
        from .plausible import check

        check(self.slot_s, "acoustic_slot", "acoustic.schedule.slot_s")
        if len(self.order) < 2:
            raise ConfigValueError("acoustic.schedule.order", f"{len(self.order)} beacon(s): a TDOA needs at "
                                   "least two beacons in the schedule")
        if self.burst not in ("thesis", "wideband", "learned"):
            raise ConfigValueError("acoustic.schedule.burst", "expected 'thesis', 'wideband' or "
                                   "'learned' (learned from the recording)")
        if self.burst_s is not None and not 0 < self.burst_s <= self.slot_s:
            raise ConfigValueError("acoustic.schedule.burst_s", "must be > 0 and <= slot_s")
        if self.burst_s is not None:
            check(self.burst_s, "acoustic_burst", "acoustic.schedule.burst_s")
        if self.burst_file_s is not None:
            if self.burst_file_s > self.slot_s * (1 + 1e-6):
                raise ConfigValueError("acoustic.schedule.burst_file",
                                       f"the burst is {self.burst_file_s * 1e3:.1f} ms long, longer "
                                       f"than the slot ({self.slot_s * 1e3:.1f} ms)")
            if self.burst_s is not None and abs(self.burst_s - self.burst_file_s) > 1e-3 * self.slot_s:
                raise ConfigValueError("acoustic.schedule.burst_s",
                                       f"{self.burst_s} s, but burst_file is {self.burst_file_s:.6f} s "
                                       "long (leave burst_s out to take the file's length)")


@dataclass(frozen=True)
class AcousticReceiver:
    """The live microphone/hydrophone input (sounddevice): which device, at what rate, with how
    many channels (``acoustic.channel`` picks one of them), in which medium (the speed of sound
    follows it: water from [water], or air for rehearsals on a desk)."""

    device: str = ""                 # sounddevice name or index; "" is the system default input
    sample_rate_hz: float = 96000.0
    channels: int = 1
    medium: str = "water"

    def __post_init__(self):
        if not 8000 <= self.sample_rate_hz <= 384000:
            raise ConfigValueError("acoustic.receiver.sample_rate_hz", "expected 8 kHz to 384 kHz")
        if not 1 <= self.channels <= 32:
            raise ConfigValueError("acoustic.receiver.channels", "expected 1 to 32")
        if self.medium not in ("water", "air"):
            raise ConfigValueError("acoustic.receiver.medium", "expected 'water' or 'air'")


@dataclass(frozen=True)
class AcousticConfig:
    beacons: tuple[AcousticBeacon, ...]
    schedule: AcousticSchedule
    channel: int = 0
    receiver: AcousticReceiver = AcousticReceiver()

    def __post_init__(self):
        if len(self.beacons) < 3:
            raise ConfigValueError("acoustic.beacons", "at least 3 beacons are needed")
        check_unique_ids("acoustic.beacons", [b.id for b in self.beacons])
        check_beacon_geometry("acoustic.beacons", [b.position_m for b in self.beacons])
        ids = {b.id for b in self.beacons}
        for k, bid in enumerate(self.schedule.order):
            if bid not in ids:
                raise ConfigValueError(f"acoustic.schedule.order[{k}]", f"unknown beacon id {bid!r}")
        if len(set(self.schedule.order)) != len(self.schedule.order):
            raise ConfigValueError("acoustic.schedule.order", "a beacon appears twice")
        if self.channel < 0:
            raise ConfigValueError("acoustic.channel", "must be >= 0")
        if self.channel >= self.receiver.channels:
            raise ConfigValueError("acoustic.channel", f"channel {self.channel} does not exist: "
                                   f"acoustic.receiver.channels is {self.receiver.channels}")


SETTLE_TIMEOUT_MAX_S = 3600.0   # a sweep point's dwell and settle are capped at an hour too
RESPONSE_TIMEOUT_MAX_S = 60.0


@dataclass(frozen=True)
class GantryConfig:
    """A two-axis (x, y) gantry on a CAN bus, carrying the receiver at ``mount_depth_m``.

    Frames (docs/gantry-can.md): the host sends ``command_id`` with the target x and y as two
    signed 32-bit integers in ``position_scale_m`` units; the gantry reports its encoder
    position the same way in ``status_id`` frames.
    """

    interface: str = "socketcan"
    command_id: int = 0x100
    status_id: int = 0x101
    position_scale_m: float = 1e-4
    byte_order: str = "little"
    mount_depth_m: float = 0.4
    settle_tolerance_m: float = 0.002
    settle_timeout_s: float = 30.0
    response_timeout_s: float = 2.0

    def __post_init__(self):
        for key in ("command_id", "status_id"):
            v = getattr(self, key)
            if not 0 <= v < 0x800:
                raise ConfigValueError(f"gantry.{key}", "expected an 11-bit CAN id (0 to 0x7FF)")
        if self.command_id == self.status_id:
            raise ConfigValueError("gantry.status_id", "must differ from gantry.command_id")
        if self.byte_order not in ("little", "big"):
            raise ConfigValueError("gantry.byte_order", "expected 'little' or 'big'")
        if self.position_scale_m <= 0:
            raise ConfigValueError("gantry.position_scale_m", "must be > 0")
        for key in ("settle_tolerance_m", "settle_timeout_s", "response_timeout_s"):
            if getattr(self, key) <= 0:
                raise ConfigValueError(f"gantry.{key}", "must be > 0")
        # Upper bounds from what the values are for (issue 32: 1e12 s was taken): a move
        # across any tank settles within minutes, and a gantry that answers at all answers
        # within seconds; a scale coarser than the settle tolerance cannot put a target
        # within it (a count is the finest step the gantry is told or reports)
        for key, hi in (("settle_timeout_s", SETTLE_TIMEOUT_MAX_S), ("response_timeout_s", RESPONSE_TIMEOUT_MAX_S)):
            if getattr(self, key) > hi:
                raise ConfigValueError(f"gantry.{key}", f"{getattr(self, key):g} s: at most {hi:g} s")
        if self.position_scale_m > self.settle_tolerance_m:
            raise ConfigValueError("gantry.position_scale_m",
                                   f"{self.position_scale_m:g} m per count is coarser than settle_tolerance_m "
                                   f"({self.settle_tolerance_m:g} m): no target could be reached within it")

    def counts_span_m(self) -> float:
        """The largest position a signed 32-bit count reaches at this scale."""
        return self.position_scale_m * (2 ** 31 - 1)


@dataclass(frozen=True)
class GeodeticOrigin:
    """Where the tank frame's origin is on Earth, for GPS_INPUT: the tank's x axis points
    ``heading_deg`` clockwise from true north, z is down."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float = 0.0
    heading_deg: float = 0.0

    def __post_init__(self):
        if not -90 <= self.latitude_deg <= 90:
            raise ConfigValueError("geodetic.latitude_deg", "expected -90 to 90")
        if not -180 <= self.longitude_deg <= 180:
            raise ConfigValueError("geodetic.longitude_deg", "expected -180 to 180")
        if not 0 <= self.heading_deg < 360:
            raise ConfigValueError("geodetic.heading_deg", "expected 0 to 360")
        from .plausible import check

        check(self.altitude_m, "site_altitude", "geodetic.altitude_m")
        if self.latitude_deg == 0 and self.longitude_deg == 0:
            # open sea in the Gulf of Guinea: a placeholder left in (localize refused it later)
            raise ConfigValueError("geodetic.latitude_deg", "0 N 0 E is open sea (a placeholder?): give the "
                                   "tank's own latitude and longitude")

    def to_geodetic(self, p_tank):
        """(latitude deg, longitude deg, altitude m) of a tank-frame position (small-area
        approximation: a tank is metres, not kilometres)."""
        import math

        x, y, z = (float(v) for v in p_tank)
        h = math.radians(self.heading_deg)
        north = x * math.cos(h) - y * math.sin(h)
        east = x * math.sin(h) + y * math.cos(h)
        r = 6378137.0
        lat = self.latitude_deg + math.degrees(north / r)
        lon = self.longitude_deg + math.degrees(east / (r * math.cos(math.radians(self.latitude_deg))))
        return lat, lon, self.altitude_m - z

    def from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """The tank-frame position of a geodetic one (to_geodetic's inverse, same
        approximation): how a simulator's true latitude and longitude (SITL's SIM_STATE) become
        tank coordinates."""
        import math

        r = 6378137.0
        north = math.radians(lat_deg - self.latitude_deg) * r
        east = math.radians(lon_deg - self.longitude_deg) * r * math.cos(math.radians(self.latitude_deg))
        h = math.radians(self.heading_deg)
        x = north * math.cos(h) + east * math.sin(h)
        y = -north * math.sin(h) + east * math.cos(h)
        return np.array([x, y, self.altitude_m - alt_m])

    def velocity_ned(self, v_tank):
        """(north, east, down) m/s of a tank-frame velocity (the tank's x axis is heading_deg
        clockwise from north, z down in both)."""
        import math

        vx, vy, vz = (float(v) for v in v_tank)
        h = math.radians(self.heading_deg)
        return vx * math.cos(h) - vy * math.sin(h), vx * math.sin(h) + vy * math.cos(h), vz


@dataclass(frozen=True)
class TankConfig:
    tank: Tank
    water: Water = field(default_factory=Water)
    em: EMConfig | None = None
    acoustic: AcousticConfig | None = None
    gantry: GantryConfig | None = None
    geodetic: GeodeticOrigin | None = None
    path: Path | None = field(default=None, compare=False)

    def __post_init__(self):
        groups = []
        if self.em is not None:
            groups.append(("em.beacons", self.em.beacons))
        if self.acoustic is not None:
            groups.append(("acoustic.beacons", self.acoustic.beacons))
        for key, beacons in groups:
            for i, b in enumerate(beacons):
                if not self.tank.contains(b.position_m):
                    raise ConfigValueError(f"{key}[{i}].position_m", (
                        f"beacon {b.id} at {list(b.position_m)} is outside the tank "
                        f"[0..{self.tank.size_m[0]}, 0..{self.tank.size_m[1]}, "
                        f"0..{self.tank.size_m[2]}] m"))


MIN_BEACON_SEPARATION_M = 0.01


def check_beacon_geometry(key: str, positions) -> None:
    """Beacons that can fix a position in the plane: no two at one place (a copy-paste slip),
    not all on one line seen from above (every bound is then unbounded across it; the CRLB of
    coincident beacons came out as 0 cm or a singular-matrix traceback)."""
    p = np.asarray(positions, float)
    for i in range(len(p)):
        for j in range(i):
            if np.linalg.norm(p[i] - p[j]) < MIN_BEACON_SEPARATION_M:
                raise ConfigValueError(f"{key}[{i}].position_m",
                                       f"{p[i].tolist()} is where {key}[{j}] is: each beacon needs its own place")
    xy = p[:, :2] - p[:, :2].mean(axis=0)
    if np.linalg.svd(xy, compute_uv=False)[-1] < MIN_BEACON_SEPARATION_M:
        raise ConfigValueError(key, "all beacons lie on one line seen from above: they cannot fix a "
                                    "position in the plane (spread them in x and y)")


def check_unique_ids(key: str, ids: list[str]) -> None:
    seen: dict[str, int] = {}
    for i, bid in enumerate(ids):
        if not bid:
            raise ConfigValueError(f"{key}[{i}].id", "must not be empty")
        if bid in seen:
            raise ConfigValueError(f"{key}[{i}].id", f"duplicate id {bid!r} (also {key}[{seen[bid]}])")
        seen[bid] = i


def load_tank_config(path: str | Path) -> TankConfig:
    """Load and validate a tank configuration; any problem is one HippolocError line."""
    path = Path(path)
    top = TableReader(load_toml(path, "tank config"), path)
    try:
        return _build(top, path)
    except ConfigValueError as exc:
        raise HippolocError(str(exc), path) from None


def _build(top: TableReader, path: Path) -> TankConfig:
    t = top.table("tank")
    tank = Tank(size_m=t.get("size_m", "vec3"), name=t.get("name", "str", ""))
    t.finish()
    water = Water()
    w = top.table("water", required=False)
    if w is not None:
        water = Water(
            temperature_c=w.get("temperature_c", "float", 20.0),
            salinity_psu=w.get("salinity_psu", "float", 0.0),
            conductivity_s_per_m=w.get("conductivity_s_per_m", "float", 0.031),
            relative_permittivity=w.get("relative_permittivity", "float", 80.0),
        )
        w.finish()
    em = _build_em(top.table("em", required=False))
    acoustic = _build_acoustic(top.table("acoustic", required=False))
    gantry = _build_gantry(top.table("gantry", required=False))
    geodetic = None
    g = top.table("geodetic", required=False)
    if g is not None:
        geodetic = GeodeticOrigin(g.get("latitude_deg", "float"), g.get("longitude_deg", "float"),
                                  g.get("altitude_m", "float", 0.0), g.get("heading_deg", "float", 0.0))
        g.finish()
    top.finish()
    if em is None and acoustic is None:
        raise HippolocError("neither an [em] nor an [acoustic] section: nothing to localize with", path)
    if gantry is not None and not tank.contains([0, 0, gantry.mount_depth_m]):
        raise HippolocError("gantry.mount_depth_m: outside the tank depth", path)
    if gantry is not None and gantry.counts_span_m() < max(tank.size_m[:2]):
        # 1e-300 m per count was taken: every target then overflows the frame's 32-bit count
        raise HippolocError(f"gantry.position_scale_m: {gantry.position_scale_m:g} m per count reaches only "
                            f"{gantry.counts_span_m():.3g} m in a signed 32-bit count, the tank is "
                            f"{max(tank.size_m[:2]):g} m", path)
    return TankConfig(tank=tank, water=water, em=em, acoustic=acoustic, gantry=gantry,
                      geodetic=geodetic, path=path)


def _build_gantry(g: TableReader | None) -> GantryConfig | None:
    if g is None:
        return None
    d = GantryConfig()
    cfg = GantryConfig(**{k: g.get(k, kind, getattr(d, k)) for k, kind in (
        ("interface", "str"), ("command_id", "int"), ("status_id", "int"),
        ("position_scale_m", "float"), ("byte_order", "str"), ("mount_depth_m", "float"),
        ("settle_tolerance_m", "float"), ("settle_timeout_s", "float"),
        ("response_timeout_s", "float"))})
    g.finish()
    return cfg


def _build_em(e: TableReader | None) -> EMConfig | None:
    if e is None:
        return None
    r = e.table("receiver")
    receiver = EMReceiver(
        center_frequency_hz=r.get("center_frequency_hz", "float"),
        sample_rate_hz=r.get("sample_rate_hz", "float", 2.048e6),
        gain_db=r.get("gain_db", "float", 20.0),
        ppm_correction=r.get("ppm_correction", "float", 0.0),
    )
    r.finish()
    processing = RssProcessing()
    p = e.table("processing", required=False)
    if p is not None:
        processing = RssProcessing(
            measurement_rate_hz=p.get("measurement_rate_hz", "float", 20.0),
            fft_size=p.get("fft_size", "int", 1024),
            search_window_hz=p.get("search_window_hz", "float", 50e3),
            snr_threshold_db=p.get("snr_threshold_db", "float", 6.0),
            dc_exclusion_hz=p.get("dc_exclusion_hz", "float", 10e3),
            segments_per_reading=p.get("segments_per_reading", "int", 0),
        )
        p.finish()
    prior = RangeModelPrior()
    q = e.table("prior", required=False)
    if q is not None:
        prior = RangeModelPrior(
            gamma_db=q.get("gamma_db", "float", -28.0),
            noise_sigma0_db=q.get("noise_sigma0_db", "float", 1.0),
            noise_slope_db_per_m=q.get("noise_slope_db_per_m", "float", 0.5),
        )
        q.finish()
    beacons = []
    for b in e.tables("beacons"):
        beacons.append(EMBeacon(id=b.get("id", "str"), position_m=b.get("position_m", "vec3"),
                                frequency_hz=b.get("frequency_hz", "float")))
        b.finish()
    e.finish()
    return EMConfig(receiver=receiver, beacons=tuple(beacons), processing=processing, prior=prior)


def _burst_file(s: TableReader) -> dict:
    """``burst_file`` (relative to the tank config) and its duration, read from the WAV header."""
    if "burst_file" not in s.data:
        return {}
    s.get("burst_file", "str")
    path = s.existing_path("burst_file")
    from .acoustic.bursts import burst_file_duration_s

    return {"burst_file": path, "burst_file_s": burst_file_duration_s(path)}


def _build_acoustic(a: TableReader | None) -> AcousticConfig | None:
    if a is None:
        return None
    beacons = []
    for b in a.tables("beacons"):
        beacons.append(AcousticBeacon(id=b.get("id", "str"), position_m=b.get("position_m", "vec3")))
        b.finish()
    s = a.table("schedule")
    schedule = AcousticSchedule(slot_s=s.get("slot_s", "float"), order=s.get("order", "strlist"),
                                burst=s.get("burst", "str", "wideband"),
                                burst_s=s.get("burst_s", "float", None),
                                burst_seed=s.get("burst_seed", "int", 0),
                                **_burst_file(s))
    s.finish()
    channel = a.get("channel", "int", 0)
    r = a.table("receiver", required=False)
    receiver = AcousticReceiver()
    if r is not None:
        device = r.data.get("device", "")
        if isinstance(device, int) and not isinstance(device, bool):
            r.get("device", "int")
            device = str(device)
        else:
            device = r.get("device", "str", "")
        receiver = AcousticReceiver(device=device,
                                    sample_rate_hz=r.get("sample_rate_hz", "float", 96000.0),
                                    channels=r.get("channels", "int", 1),
                                    medium=r.get("medium", "str", "water"))
        r.finish()
    a.finish()
    return AcousticConfig(beacons=tuple(beacons), schedule=schedule, channel=channel, receiver=receiver)


def example_tank_path() -> Path:
    """The tank config bundled with the package (hippoloc/examples/tank.toml): every
    simulator's and command's default tank."""
    from importlib import resources

    return Path(str(resources.files("hippoloc") / "examples" / "tank.toml"))
