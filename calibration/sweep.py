"""Live calibration sweeps: move the receiver through a grid with a CAN gantry, dwell at each
point recording RSS, and write a calibration dataset as it goes (docs/calibration-sweep.md).

The output directory is a valid dataset from the first completed point on. A point is
complete once its line is in ``sweep.csv``, which is appended (and fsynced) only after the
point's readings are in ``rss.csv`` and ``truth.csv``. Running the same command again after an
interruption (Ctrl-C, a crash, kill -9, a power cut) drops any rows of an incomplete point and
continues with the first point not in ``sweep.csv``: every point ends up recorded exactly once.
"""

from __future__ import annotations

import csv
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from .. import __version__
from ..config import TankConfig, load_tank_config
from ..errors import HippolocError
from ..rsscsv import format_row, rss_header
from ..tomlcheck import TableReader, load_toml

GRID_FORMAT_VERSION = 1
MAX_POINTS = 100_000          # a 10 m tank at 3 cm steps; beyond it a grid is a typo


@dataclass(frozen=True)
class SweepPlan:
    path: Path
    tank_path: Path
    tank: TankConfig
    points_xy: np.ndarray     # (P, 2), in sweep order
    depth_m: float
    dwell_s: float
    settle_s: float


def load_sweep_plan(path: str | Path) -> SweepPlan:
    """Read a sweep grid file; points outside the tank are errors."""
    path = Path(path)
    top = TableReader(load_toml(path, "sweep grid file"), path)
    top.check_version(GRID_FORMAT_VERSION)
    tank_path = top.existing_path("tank")
    tank = load_tank_config(tank_path)
    if tank.em is None:
        raise HippolocError("the tank config has no [em] section: nothing to calibrate", tank_path)
    if tank.gantry is None:
        raise HippolocError("the tank config has no [gantry] section (docs/gantry-can.md)", tank_path)
    # a point's dwell and settle are real time: an hour each is far beyond any sweep
    dwell = top.number("dwell_s", 0.0, 3600.0, 2.0, "s", lo_open=True)
    settle = top.number("settle_s", 0.0, 3600.0, 0.2, "s")
    size = np.asarray(tank.tank.size_m[:2])
    g = top.table("grid")
    if g.has("points_m"):
        raw = g.data["points_m"]
        g._used.add("points_m")
        if not isinstance(raw, list) or not raw or not all(
                isinstance(p, list) and len(p) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
                for p in raw):
            raise g.error("points_m", "expected an array of [x, y] pairs")
        pts = np.array(raw, float)
        if not np.all(np.isfinite(pts)):
            raise g.error("points_m", "every coordinate must be a finite number")
        if len(pts) > MAX_POINTS:
            raise g.error("points_m", f"{len(pts)} points: at most {MAX_POINTS}")
    else:
        ranges = []
        for key, side in (("x_m", size[0]), ("y_m", size[1])):
            lo, hi = g.get(key, "vec2")
            if lo > hi:
                raise g.error(key, f"expected [low, high] with low <= high, got [{lo:g}, {hi:g}]")
            if lo < 0 or hi > side:
                raise g.error(key, f"[{lo:g}, {hi:g}] is outside the tank (0 to {side:g} m)")
            ranges.append((lo, hi))
        step = g.number("step_m", 1e-3, float(size.max()), unit="m")
        counts = [int(np.floor((hi - lo) / step + 1e-9)) + 1 for lo, hi in ranges]
        if counts[0] * counts[1] > MAX_POINTS:
            raise g.error("step_m", f"{step:g} m makes {counts[0] * counts[1]} points: at most {MAX_POINTS}")
        xs = ranges[0][0] + step * np.arange(counts[0])
        ys = ranges[1][0] + step * np.arange(counts[1])
        # Serpentine order: the gantry never travels back across the tank between rows.
        pts = np.array([(x, y) for j, y in enumerate(ys) for x in (xs if j % 2 == 0 else xs[::-1])])
    g.finish()
    top.finish()
    # a dwell shorter than one RSS reading records nothing (1e-12 s was taken, issue 32)
    from ..em.rss import RssExtractor

    rate = tank.em.receiver.sample_rate_hz
    reading_s = RssExtractor(tank.em).block_samples(rate) / rate
    if dwell < reading_s:
        raise HippolocError(f"dwell_s: {dwell:g} s is shorter than one RSS reading ({reading_s:g} s at "
                            f"{rate:g} S/s): nothing would be recorded", path)
    _, first, counts = np.unique(np.round(pts, 6), axis=0, return_index=True, return_counts=True)
    if counts.max() > 1:
        k = int(first[np.argmax(counts)])
        raise HippolocError(f"grid point {k} at {pts[k].round(3).tolist()} is given {counts.max()} times: "
                            "each point is recorded once (give dwell_s for longer)", path)
    bad = np.flatnonzero(np.any((pts < 0) | (pts > size), axis=1))
    if bad.size:
        raise HippolocError(f"grid point {bad[0]} at {pts[bad[0]].round(3).tolist()} is outside the "
                            f"tank [0..{size[0]}, 0..{size[1]}] m", path)
    return SweepPlan(path, tank_path, tank, pts, tank.gantry.mount_depth_m, dwell, settle)


class SimulatedRfReceiver:
    """Stands in for the RTL-SDR during a rehearsal: at the gantry's true position it makes
    bursts of RTL-SDR-like I/Q from the URSM (hippoloc.em.simulate) and extracts RSS from them
    with the same extractor as a real recording, pacing itself in real time."""

    def __init__(self, tank: TankConfig, seed: int = 0, true_model=None, rate_hz: float = 5.0,
                 burst_samples: int = 8192):
        from ..em.model import RssModel
        from ..em.rss import RssExtractor
        from ..em.simulate import EMSimSettings, true_range_model

        self.rng = np.random.default_rng(seed)
        settings = EMSimSettings(seed=seed)
        self.settings = settings
        self.truth = true_model or true_range_model(tank, settings, self.rng)
        self.model = RssModel.from_config(tank.em, tank.water, self.truth, dims=3)
        self.extractor = RssExtractor(tank.em)
        self.fs = tank.em.receiver.sample_rate_hz
        self.fc = tank.em.receiver.center_frequency_hz
        freqs = np.array([b.frequency_hz for b in tank.em.beacons])
        self.offsets = freqs - self.fc + settings.ppm_error * 1e-6 * self.fc
        self.rate_hz = rate_hz
        self.burst_samples = burst_samples

    def record(self, duration_s: float, position_m: np.ndarray):
        """Readings (RssReading with t_s relative to the call) and their I/Q bursts."""
        from ..em.simulate import synthesize_burst
        from ..iq.blocks import IQBlock

        start = time.monotonic()
        readings, bursts = [], []
        for k in range(max(1, int(round(duration_s * self.rate_hz)))):
            t0 = k / self.rate_hz
            rss = self.model.sample(position_m, self.rng)
            data = synthesize_burst(rss, self.offsets, self.fs, self.burst_samples, self.rng,
                                    self.settings.noise_dbfs, self.settings.dc_offset)
            readings.append(self.extractor.process(IQBlock(t0, self.fs, self.fc, data)))
            bursts.append((t0, data))
            wait = start + t0 + 1.0 / self.rate_hz - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        return readings, bursts


def _append(path: Path, lines: list[str]) -> None:
    with open(path, "a") as f:
        f.write("".join(line + "\n" for line in lines))
        f.flush()
        os.fsync(f.fileno())


def _completed_points(out: Path) -> dict[int, float]:
    """Point index -> end time of every completed point (a torn last line is ignored)."""
    done: dict[int, float] = {}
    path = out / "sweep.csv"
    if not path.exists():
        return done
    with open(path, newline="") as f:
        for row in list(csv.reader(f))[1:]:
            try:
                if len(row) == 5:
                    done[int(row[0])] = float(row[4])
            except ValueError:
                continue
    return done


def _keep_rows_of(path: Path, done: set[int], header: list[str]) -> None:
    """Rewrite a CSV keeping only well-formed rows of completed points (atomically)."""
    if not path.exists():
        path.write_text(",".join(header) + "\n")
        return
    keep = [",".join(header)]
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    for row in rows[1:]:
        if len(row) != len(header):
            continue
        try:
            if int(row[-1]) in done:
                keep.append(",".join(row))
        except ValueError:
            continue
    tmp = path.with_suffix(".tmp")
    tmp.write_text("\n".join(keep) + "\n")
    os.replace(tmp, path)


def _write_manifest(out: Path, plan: SweepPlan, channel: str, receiver_name: str, record_iq: bool) -> None:
    manifest = {
        "format_version": 1,
        "name": out.name,
        "description": f"Calibration sweep of {len(plan.points_xy)} points, dwell {plan.dwell_s:g} s",
        "tank": "tank.toml",
        "rss": {"path": "rss.csv"},
        "ground_truth": {"path": "truth.csv"},
        "estimation": {"dimensions": 2, "plane_depth_m": float(plan.depth_m)},
        "provenance": {"made_by": "hippoloc calibrate --sweep", "hippoloc_version": __version__,
                       "grid": str(plan.path), "gantry": channel, "receiver": receiver_name,
                       "raw_iq": "iq/point-NNNN.sigmf-*" if record_iq else "not recorded"},
    }
    tmp = out / "dataset.toml.tmp"
    tmp.write_text(tomli_w.dumps(manifest))
    os.replace(tmp, out / "dataset.toml")


def run_sweep(plan: SweepPlan, gantry, receiver, out: str | Path, channel: str = "",
              record_iq: bool = False, log=print) -> dict:
    """Run (or resume) a sweep into ``out``; returns counts. Every failure is a HippolocError
    that leaves the completed points in place. One sweep at a time writes ``out``
    (ops/writer_lock.py)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise HippolocError("--out: a file is there; a sweep writes a dataset directory", out)
    if out.is_dir() and any(out.iterdir()) and not (out / "sweep.csv").is_file():
        # resuming needs this sweep's own log; anything else there is another dataset (or
        # someone's files), which the sweep would rewrite
        raise HippolocError("--out: the directory holds files but no sweep.csv: not a sweep to "
                            "resume; give a new or empty directory", out)
    out.mkdir(parents=True, exist_ok=True)
    from ..ops.writer_lock import one_writer

    with one_writer(out, "a sweep"):      # a second sweep into it at once: refused, not doubled
        return _run_sweep(plan, gantry, receiver, out, channel, record_iq, log)


def _run_sweep(plan: SweepPlan, gantry, receiver, out: Path, channel: str, record_iq: bool, log) -> dict:
    from ..iq.writer import SigmfWriter

    ids = plan.tank.em.ids
    rss_cols = rss_header(ids, with_point=True)
    truth_cols = ["t_s", "x_m", "y_m", "z_m", "point"]
    done = _completed_points(out)
    if done:
        log(f"resuming: {len(done)} of {len(plan.points_xy)} points already recorded")
    _keep_rows_of(out / "rss.csv", set(done), rss_cols)
    _keep_rows_of(out / "truth.csv", set(done), truth_cols)
    if not (out / "sweep.csv").exists():
        _append(out / "sweep.csv", ["point,x_m,y_m,t_start_s,t_end_s"])
    if not (out / "tank.toml").exists():
        shutil.copyfile(plan.tank_path, out / "tank.toml")
    _write_manifest(out, plan, channel, type(receiver).__name__, record_iq)
    t_next = max(done.values()) + 1.0 if done else 0.0
    recorded = 0
    for k, xy in enumerate(plan.points_xy):
        if k in done:
            continue
        gantry.move_to(xy)
        pos = gantry.wait_settled(xy)
        if plan.settle_s:
            time.sleep(plan.settle_s)
        p3 = np.array([pos[0], pos[1], plan.depth_m])
        readings, bursts = receiver.record(plan.dwell_s, p3)
        t0 = t_next
        rows, truth_rows = [], []
        for r in readings:
            t = t0 + r.t_s
            rows.append(format_row([t, *r.rss_db, *r.snr_db, k]))
            truth_rows.append(format_row([t, *p3, k]))
        if record_iq:
            (out / "iq").mkdir(exist_ok=True)
            stem = out / "iq" / f"point-{k:04d}"
            w = SigmfWriter(stem, receiver.fs, _dt_start(), f"sweep point {k} at {p3.round(4).tolist()}")
            for tb, data in bursts:
                w.append(t0 + tb, data, receiver.fc)
            w.close()
        _append(out / "rss.csv", rows)
        _append(out / "truth.csv", truth_rows)
        t_end = t0 + plan.dwell_s
        _append(out / "sweep.csv", [format_row([k, float(pos[0]), float(pos[1]), t0, t_end])])
        t_next = t_end + 1.0
        recorded += 1
        log(f"point {k + 1}/{len(plan.points_xy)} at ({pos[0]:.3f}, {pos[1]:.3f}) m: {len(readings)} readings")
    return {"points": len(plan.points_xy), "recorded_now": recorded, "resumed_from": len(done)}


def _dt_start():
    import datetime as _dt

    return _dt.datetime(2026, 1, 1, tzinfo=_dt.timezone.utc)
