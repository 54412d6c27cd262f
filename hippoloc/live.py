"""``hippoloc localize``: the live path. Estimates stream out (CSV, MAVLink) as they are made.

``--source DATASET --realtime`` plays a recorded dataset at recording speed (or ``--speed``
times it) through the same pipeline as replay, so the whole system, MAVLink included, can be
rehearsed without hardware. Ctrl-C and SIGTERM stop it cleanly: the CSV is complete up to the
last estimate and the link is closed.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np

from .csvio import ESTIMATE_COLUMNS, estimate_rows, tank_frame
from .errors import HippolocError


class _Stop(Exception):
    pass


def localize_dataset(ds, realtime: bool = True, speed: float = 1.0, mavlink_url: str | None = None,
                     out: str | Path | None = None, method: str = "ekf", wait_autopilot_s: float = 10.0,
                     rate_limit_hz: float = 30.0, signing_key: bytes | None = None,
                     geodetic=None, log=lambda *a: print(*a, file=sys.stderr)):
    from .replay import replay

    if speed <= 0:
        raise HippolocError(f"--speed must be > 0, got {speed}")
    clock = {"wall": time.time(), "mono": time.monotonic()}
    first: list[float] = []

    def wall_time(t_s: float) -> float:
        return clock["wall"] + (t_s - first[0]) / speed

    sinks = Sinks(out, mavlink_url, wall_time, ds.plane_depth_m, rate_limit_hz, signing_key,
                  wait_autopilot_s, log, geodetic=geodetic)

    def pace(t_s: float) -> None:
        if not first:
            # the clock starts with the first measurement, not with the setup before it
            first.append(t_s)
            clock["wall"], clock["mono"] = time.time(), time.monotonic()
        if realtime:
            delay = clock["mono"] + (t_s - first[0]) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def on_term(signum, frame):
        raise _Stop()

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        result = replay(ds, method, pace=pace, on_estimate=sinks)
        return result, (clock["wall"], first[0] if first else 0.0)
    except (KeyboardInterrupt, _Stop):
        log("stopped")
        return None, (clock["wall"], first[0] if first else 0.0)
    finally:
        signal.signal(signal.SIGTERM, previous)
        sinks.close()


class Sinks:
    """Where estimates go: a CSV stream (a file, line-buffered, or standard output) and
    optionally the autopilot (VISION_POSITION_ESTIMATE stamped with the measurement time).

    Failsafe: when no estimate has come for ``lost_after_s`` (the source stopped, or
    localization failed), no position is sent and a neutral hold is commanded at 5 Hz until
    estimates return; closing commands neutral once more."""

    def __init__(self, out, mavlink_url, wall_time, plane_depth_m, rate_limit_hz=30.0,
                 signing_key=None, wait_autopilot_s=10.0, log=print, lost_after_s: float = 0.5,
                 geodetic=None):
        import threading

        self.wall_time = wall_time
        self.plane = plane_depth_m
        self.geodetic = geodetic          # set: positions go out as GPS_INPUT from this origin
        self.log = log
        self.link = None
        self.lost_after_s = lost_after_s
        self.failsafe = False
        self._last = time.monotonic()
        self._stop = threading.Event()
        if mavlink_url:
            from .drivers.mavlink_link import MavlinkLink

            self.link = MavlinkLink(mavlink_url, rate_limit_hz=rate_limit_hz, signing_key=signing_key)
            log(f"autopilot: {self.link.wait_autopilot(wait_autopilot_s)} on {mavlink_url}")
            self._watch = threading.Thread(target=self._watchdog, name="localization-watchdog", daemon=True)
            self._watch.start()
        self.stream = sys.stdout if out in (None, "-") else open(out, "w", buffering=1)
        self.stream.write(",".join(ESTIMATE_COLUMNS) + "\n")

    def _watchdog(self) -> None:
        while not self._stop.wait(0.1):
            if time.monotonic() - self._last > self.lost_after_s:
                if not self.failsafe:
                    self.failsafe = True
                    self.log(f"localization lost (no estimate for {self.lost_after_s:g} s): neutral hold")
                if self.link.autopilot_alive:
                    self.link.send_neutral()
                self._stop.wait(0.1)          # 5 Hz with the loop's own 0.1 s

    def __call__(self, est) -> None:
        self._last = time.monotonic()
        if self.failsafe:
            self.failsafe = False
            self.log("localization back")
        p3, P3 = tank_frame(est.x, est.P, self.plane)
        self.stream.write(",".join(f"{v:.7g}" for v in estimate_rows(est.t_s, p3, P3)[0]) + "\n")
        p, P = p3[0], P3[0]
        if self.link is not None:
            # stamped with when the measurement was made, not when it is sent
            usec = int(round(self.wall_time(est.t_s) * 1e6))
            if self.geodetic is not None:
                self.link.send_gps(usec, *self.geodetic.to_geodetic(p), P)
            else:
                self.link.send_position(usec, p, P)

    def close(self) -> None:
        self._stop.set()
        if self.stream is not sys.stdout:
            self.stream.close()
        if self.link is not None:
            self._watch.join(timeout=1)
            if self.link.autopilot_alive:
                self.link.send_neutral()   # our own shutdown leaves the vehicle neutral
            self.link.close()


def localize_live_em(tank, source, calibration=None, dims: int = 2, plane_depth_m: float | None = None,
                     method: str = "ekf", q_m2_per_s: float = 0.01, on_estimate=None,
                     max_blocks: int | None = None, recorder=None):
    """Live EM localization: IQBlocks from ``source`` (an RtlSdrSource, real or fake) through
    the RSS extractor into the localizer, estimates to ``on_estimate`` as they come."""
    from .em.model import RssModel
    from .em.rss import RssExtractor
    from .pipeline import Localizer

    if dims == 2 and plane_depth_m is None:
        plane_depth_m = float(tank.em.positions[:, 2].mean())
    model = RssModel.from_config(tank.em, tank.water, calibration, dims=dims, plane_z_m=plane_depth_m)
    size = np.asarray(tank.tank.size_m)
    loc = Localizer(dims, np.zeros(dims), size[:dims], method, q_m2_per_s,
                    max_components=model.n_beacons)
    extractor = RssExtractor(tank.em)
    n = 0
    for block in source.blocks():
        if recorder is not None:
            recorder.append(block.t0_s, block.data, block.center_frequency_hz)
        reading = extractor.process(block)
        if reading is not None:
            est = loc.add_rss(reading.t_s, model, reading.rss_db)
            if est is not None and on_estimate is not None:
                on_estimate(est)
        n += 1
        if max_blocks is not None and n >= max_blocks:
            source.stop()
            break
    return loc
