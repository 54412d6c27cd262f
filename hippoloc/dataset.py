"""Datasets: a directory with a TOML manifest (docs/dataset-format.md, format version 1)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .calibration.file import RangeCalibration, load_calibration
from .config import RTL_SDR_CENTRE_HZ, RTL_SDR_RATE_HZ, TankConfig, load_tank_config, tuner_gain_problem
from .csvio import read_numeric_csv
from .errors import HippolocError
from .iq.readers import IQRecording, open_cu8, open_sigmf
from .tomlcheck import TableReader, load_toml

FORMAT_VERSION = 1
MANIFEST_NAME = "dataset.toml"


@dataclass(frozen=True)
class IQEntry:
    path: Path
    format: str                     # "sigmf" or "cu8"
    sample_rate_hz: float | None = None
    center_frequency_hz: float | None = None
    start_s: float = 0.0
    gain_db: float | None = None    # the tuner gain it was recorded at; default [em.receiver]

    def open(self) -> IQRecording:
        if self.format == "sigmf":
            return open_sigmf(self.path)
        return open_cu8(self.path, self.sample_rate_hz, self.center_frequency_hz, self.start_s)


@dataclass(frozen=True)
class AudioEntry:
    path: Path
    sample_rate_hz: float
    medium: str = "water"                 # "water" or "air": which speed of sound applies
    start_s: float = 0.0
    schedule_start_s: float | None = None  # when slot 0 began (receiver clock); else found
    first_beacon: str | None = None       # who sent in slot 0; else found from consistency

    def open(self, channel: int):
        from .acoustic.audio import open_wav

        return open_wav(self.path, channel, self.sample_rate_hz, self.start_s)


@dataclass(frozen=True)
class Dataset:
    root: Path
    manifest_path: Path
    name: str
    tank: TankConfig
    iq: IQEntry | None
    rss_path: Path | None
    audio: AudioEntry | None
    truth_path: Path | None
    depth_path: Path | None
    depth_sigma_m: float
    dimensions: int
    plane_depth_m: float | None
    calibration_path: Path | None
    true_model_path: Path | None
    provenance: dict

    @property
    def has_em(self) -> bool:
        """An EM recording: I/Q, or RSS readings already extracted."""
        return self.iq is not None or self.rss_path is not None

    def truth(self) -> dict[str, np.ndarray] | None:
        if self.truth_path is None:
            return None
        return read_numeric_csv(self.truth_path, ["t_s", "x_m", "y_m", "z_m"], "ground truth",
                                ranges=self._in_tank({"x_m": 0, "y_m": 1, "z_m": 2}))

    def depth(self) -> dict[str, np.ndarray] | None:
        if self.depth_path is None:
            return None
        return read_numeric_csv(self.depth_path, ["t_s", "depth_m"], "depth",
                                ranges=self._in_tank({"depth_m": 2}))

    # A position or depth this far outside the tank box is not a measurement of anything in it
    # (a depth sensor reads a little above the surface at it, a truth log a little past a wall)
    OUTSIDE_MARGIN_M = 0.5

    def _in_tank(self, axes: dict) -> dict:
        size = self.tank.tank.size_m
        m = self.OUTSIDE_MARGIN_M
        return {c: (-m, size[k] + m, f"the tank is {size[k]:g} m along {'xyz'[k]}, +-{m:g} m")
                for c, k in axes.items()}

    def rss(self):
        """Recorded RSS readings ([rss]): times (K,), RSS (K, N), SNR (K, N) or None."""
        from .rsscsv import read_rss_csv

        return read_rss_csv(self.rss_path, self.tank.em.ids)

    def iter_rss(self, progress=None, reasons: dict | None = None):
        """RSS readings as (t_s, rss_db, snr_db, clipped_fraction), extracted from the I/Q or
        read from the RSS file (SNR NaN when the file has none), and a function giving the
        recording's duration once they have been read. ``reasons``: a dict that counts why
        the extractor flagged beacon readings ("low snr", "wide", ...), as they are read."""
        if self.iq is None:
            t, rss, snr = self.rss()
            snr = np.full_like(rss, np.nan) if snr is None else snr
            span = float(t[-1] - t[0]) + (float(np.median(np.diff(t))) if t.size > 1 else 0.0)
            return ((float(a), b, c, 0.0) for a, b, c in zip(t, rss, snr)), (lambda: span)
        from .em.rss import RssExtractor

        rec = self.iq.open()
        extractor = RssExtractor(self.tank.em)
        block = extractor.block_samples(rec.sample_rate_hz)
        total = rec.count_blocks(block)

        def gen():
            for k, blk in enumerate(rec.iter_blocks(block)):
                reading = extractor.process(blk)
                if progress:
                    progress(k + 1, total)
                if reading is not None:
                    if reasons is not None:
                        for why in reading.reasons:
                            if why != "ok":
                                reasons[why] = reasons.get(why, 0) + 1
                    yield reading.t_s, reading.rss_db, reading.snr_db, reading.clipped_fraction

        return gen(), (lambda: rec.duration_s)

    def recording_gain_db(self) -> float | None:
        """The receiver gain of the EM data: the manifest's [iq] gain_db, else the tank's."""
        gain = getattr(self.iq, "gain_db", None)      # a live input runs at the tank's gain
        if gain is not None:
            return gain
        return self.tank.em.receiver.gain_db if self.tank.em is not None else None

    def calibration(self) -> RangeCalibration | None:
        return None if self.calibration_path is None else load_calibration(self.calibration_path)


def _plausible_rate(fs: float, where: str, path) -> None:
    if not np.isfinite(fs) or fs <= 0:
        raise HippolocError(f"{where}: {fs} Hz, must be > 0", path)
    lo, hi = RTL_SDR_RATE_HZ
    if fs < lo:
        hint = f" ({fs:g} looks like kHz: {fs * 1e3:.0f} Hz?)" if 200 <= fs <= 3500 else ""
        raise HippolocError(f"{where}: {fs:g} Hz is below any RTL-SDR rate (0.2 to 3.2 MHz){hint}", path)
    if fs > hi:
        raise HippolocError(f"{where}: {fs:g} Hz is above any RTL-SDR rate (0.2 to 3.2 MHz)", path)


def _plausible_centre(fc: float, where: str, path) -> None:
    if not np.isfinite(fc) or not RTL_SDR_CENTRE_HZ[0] <= fc <= RTL_SDR_CENTRE_HZ[1]:
        hint = ""
        if 20 <= fc <= 2000:
            hint = f" ({fc:g} looks like MHz: {fc * 1e6:.0f} Hz?)"
        elif 20e3 <= fc <= 2e6:
            hint = f" ({fc:g} looks like kHz: {fc * 1e3:.0f} Hz?)"
        raise HippolocError(f"{where}: {fc:g} Hz is outside an RTL-SDR's 24 MHz to 1766 MHz{hint}", path)


def _check_iq_against_tank(iq: IQEntry, tank, manifest: Path) -> None:
    """The recording's rate and centre are plausible and are the tank's receiver's: the beacons'
    channels are placed from the tank config, so a recording made elsewhere in the band would be
    read in the wrong bins (one line naming both values)."""
    if iq.format == "cu8":
        _plausible_rate(iq.sample_rate_hz, "iq.sample_rate_hz", manifest)
        _plausible_centre(iq.center_frequency_hz, "iq.center_frequency_hz", manifest)
        fs, centres, where = iq.sample_rate_hz, {iq.center_frequency_hz}, manifest
    else:
        rec = iq.open()
        fs, centres, where = rec.sample_rate_hz, {c.center_frequency_hz for c in rec.captures}, iq.path
        _plausible_rate(fs, "core:sample_rate", where)
        for fc in centres:
            _plausible_centre(fc, "core:frequency", where)
    rx = tank.em.receiver
    if abs(fs - rx.sample_rate_hz) > 1.0:
        raise HippolocError(f"recorded at {fs:g} Hz but the tank's em.receiver.sample_rate_hz is "
                            f"{rx.sample_rate_hz:g}: record and configure the same rate", where)
    for fc in sorted(centres):
        if abs(fc - rx.center_frequency_hz) > 1.0:
            raise HippolocError(f"recorded at a centre of {fc / 1e6:.6f} MHz but the tank's "
                                f"em.receiver.center_frequency_hz is {rx.center_frequency_hz / 1e6:.6f} "
                                "MHz: the beacons' channels would be read in the wrong bins", where)


def load_dataset(directory: str | Path) -> Dataset:
    """The dataset in ``directory``, its manifest read section by section (one reader each),
    every field checked: a problem is one line naming the file and the field."""
    root = Path(directory)
    if not root.is_dir():
        raise HippolocError("dataset directory not found", root)
    manifest = root / MANIFEST_NAME
    top = TableReader(load_toml(manifest, "dataset manifest"), manifest)
    top.check_version(FORMAT_VERSION)
    name = top.get("name", "str", root.name)
    top.get("description", "str", "")
    tank = load_tank_config(top.existing_path("tank"))
    calibration_path = top.existing_path("calibration") if top.has("calibration") else None
    iq = _iq_section(top, tank, manifest)
    rss_path = None
    r = top.table("rss", required=False)
    if r is not None:
        rss_path = r.existing_path("path")
        r.finish()
        if tank.em is None:
            raise HippolocError("the dataset has RSS readings but its tank config has no [em] section", manifest)
    audio = _audio_section(top, tank, manifest)
    truth_path = None
    g = top.table("ground_truth", required=False)
    if g is not None:
        truth_path = g.existing_path("path")
        g.finish()
    depth_path, depth_sigma = None, 0.01
    d = top.table("depth", required=False)
    if d is not None:
        depth_path = d.existing_path("path")
        depth_sigma = d.number("sigma_m", 0.0, 10.0, 0.01, "m", lo_open=True)
        d.finish()
    dims, plane = _estimation_section(top, tank)
    prov = top.table("provenance", required=False)
    provenance = dict(prov.data) if prov is not None else {}
    true_model = None
    if prov is not None and prov.has("true_model"):
        true_model = prov.existing_path("true_model")
    top.finish()
    if iq is None and rss_path is None and audio is None:
        raise HippolocError("the manifest names no recording ([iq], [rss] or [audio])", manifest)
    return Dataset(root, manifest, name, tank, iq, rss_path, audio, truth_path, depth_path, depth_sigma, dims,
                   plane, calibration_path, true_model, provenance)


def _iq_section(top, tank, manifest) -> IQEntry | None:
    t = top.table("iq", required=False)
    if t is None:
        return None
    path = t.existing_path("path")
    fmt = t.get("format", "str", "cu8" if path.name.endswith(".cu8") else "sigmf")
    gain = t.get("gain_db", "float", None)
    if gain is not None and tuner_gain_problem(gain):
        raise t.error("gain_db", tuner_gain_problem(gain))
    if fmt == "cu8":
        iq = IQEntry(path, "cu8", t.get("sample_rate_hz", "float"),
                     t.get("center_frequency_hz", "float"), _start_s(t), gain)
    elif fmt == "sigmf":
        iq = IQEntry(path, "sigmf", gain_db=gain)
    else:
        raise t.error("format", f"{fmt!r} is not a known I/Q format (expected 'sigmf' or 'cu8')")
    t.finish()
    if tank.em is None:
        raise HippolocError("the dataset has I/Q but its tank config has no [em] section", manifest)
    _check_iq_against_tank(iq, tank, manifest)
    return iq


def _audio_section(top, tank, manifest) -> AudioEntry | None:
    a = top.table("audio", required=False)
    if a is None:
        return None
    if tank.acoustic is None:
        raise HippolocError("the dataset has audio but its tank config has no [acoustic] section", manifest)
    path = a.existing_path("path")
    fs = a.get("sample_rate_hz", "float")
    if fs <= 0:
        raise a.error("sample_rate_hz", f"{fs:g} Hz, must be > 0")
    if fs < 4000:
        raise a.error("sample_rate_hz", f"{fs:g} Hz is no audio rate"
                      + (f" ({fs:g} looks like kHz: {fs * 1e3:.0f} Hz?)" if fs >= 8 else ""))
    if fs > 1e6:
        raise a.error("sample_rate_hz", f"{fs:g} Hz is above any sound card's rate")
    medium = a.get("medium", "str", "water")
    if medium not in ("water", "air"):
        raise a.error("medium", f"expected 'water' or 'air', got {medium!r}")
    first = a.get("first_beacon", "str", None)
    if first is not None and first not in tank.acoustic.schedule.order:
        raise a.error("first_beacon", f"{first!r} is not in the schedule {list(tank.acoustic.schedule.order)}")
    start = a.get("schedule_start_s", "float", None)
    if start is not None and not abs(start) <= 1e6:
        # (1e300 made the slot loop spin for ever: adding a slot no longer changed the time)
        raise a.error("schedule_start_s", f"{start} s: must be within 1e6 s of the recording's "
                      "start (slot 0's start on the recording's clock)")
    audio = AudioEntry(path, fs, medium, _start_s(a), start, first)
    a.finish()
    return audio


def _start_s(t) -> float:
    """A recording's start on the dataset's clock: within 1e6 s (11 days) of its origin (1e300
    put every estimate at t = 1e300)."""
    start = t.get("start_s", "float", 0.0)
    if not abs(start) <= 1e6:
        raise t.error("start_s", f"{start:g} s: expected within 1e6 s of the dataset's time 0")
    return start


def _estimation_section(top, tank) -> tuple[int, float | None]:
    dims, plane = 3, None
    e = top.table("estimation", required=False)
    if e is not None:
        dims = e.get("dimensions", "int", 3)
        if dims not in (2, 3):
            raise e.error("dimensions", "expected 2 or 3")
        plane = e.get("plane_depth_m", "float", None)
        if dims == 2 and plane is None:
            raise e.error("plane_depth_m", "required when dimensions = 2")
        depth = float(tank.tank.size_m[2])
        if plane is not None and not 0.0 <= plane <= depth:
            # (100 m in a 1.2 m tank was taken: the estimates' z, and the ranges, meant nothing)
            raise e.error("plane_depth_m", f"{plane:g} m: expected within the tank's depth, 0-{depth:g} m")
        e.finish()
    return dims, plane
