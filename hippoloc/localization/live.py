"""``hippoloc localize``: the live path. Estimates stream out (CSV, MAVLink) as they are made.

``--source DATASET --realtime`` plays a recorded dataset at recording speed (or ``--speed``
times it) through the same pipeline as replay, so the whole system, MAVLink included, can be
rehearsed without hardware. Ctrl-C and SIGTERM stop it cleanly: the CSV is complete up to the
last estimate and the link is closed.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from pathlib import Path

import numpy as np

from ..csvio import ESTIMATE_COLUMNS, estimate_line, estimate_rows, tank_frame
from ..estimation.integrity import inflated_covariance
from ..errors import HippolocError


@contextlib.contextmanager
def sigterm_as_interrupt():
    """While inside, SIGTERM raises KeyboardInterrupt (in the main thread), so that a stop by a
    service manager takes the same clean-up path as Ctrl-C: recordings finalised, vehicle left
    neutral."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield                         # signals reach the main thread only: nothing to catch here
        return

    def on_term(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def localize_dataset(ds, realtime: bool = True, speed: float = 1.0, mavlink_url: str | None = None,
                     out: str | Path | None = None, method: str = "ekf", wait_autopilot_s: float = 10.0,
                     rate_limit_hz: float = 30.0, signing_key: bytes | None = None,
                     geodetic=None, log=lambda *a: print(*a, file=sys.stderr), q_m2_per_s=None,
                     start_near=None, process: str = "random_walk", web: str | None = None,
                     web_remote: bool = False, **failsafe):
    from .replay import replay

    if speed <= 0:
        raise HippolocError(f"--speed must be > 0, got {speed}")
    clock = {"wall": time.time(), "mono": time.monotonic()}
    first: list[float] = []

    def wall_time(t_s: float) -> float:
        return clock["wall"] + (t_s - first[0]) / speed

    sinks = sinks_with_view(open_view(web, ds.tank, ds.truth(), web_remote, log),
                            out, mavlink_url, wall_time, ds.plane_depth_m, rate_limit_hz, signing_key,
                            wait_autopilot_s, log, geodetic=geodetic, ekf_origin=ekf_origin_of(ds.tank),
                            recorded=True, **failsafe)
    view = sinks.view

    def pace(t_s: float) -> None:
        if not first:
            # the clock starts with the first measurement, not with the setup before it
            first.append(t_s)
            clock["wall"], clock["mono"] = time.time(), time.monotonic()
        if realtime:
            delay = clock["mono"] + (t_s - first[0]) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    complete = False
    try:
        with sigterm_as_interrupt():
            result = replay(ds, method, q_m2_per_s=q_m2_per_s, pace=pace, on_estimate=sinks,
                            start_near=start_near, process=process,
                            on_measurement=view.measurement if view is not None else None)
        complete = True
        return result, (clock["wall"], first[0] if first else 0.0)
    except KeyboardInterrupt:
        log("stopped")
        complete = True
        return None, (clock["wall"], first[0] if first else 0.0)
    finally:
        sinks.close(complete)


def sinks_with_view(view, *args, **kwargs) -> "Sinks":
    """``Sinks(*args, view=view, **kwargs)``; the view closed if they cannot be made (no
    autopilot answered), else showing their failsafe and link state until they close."""
    try:
        sinks = Sinks(*args, view=view, **kwargs)
    except BaseException:
        if view is not None:
            view.close()
        raise
    if view is not None:
        view.status = sinks.status
    return sinks


def open_view(web: str | None, tank, truth=None, allow_remote: bool = False, log=print):
    """The live web view on ``web`` ([ADDR:]PORT), started; None without ``web``."""
    if web is None:
        return None
    from ..ops.webview import LiveView

    return LiveView(web, tank, truth=truth, allow_remote=allow_remote, log=log).start()


def ekf_origin_of(tank) -> tuple[float, float, float] | None:
    """The tank's [geodetic] origin as (lat, lon, alt), for SET_GPS_GLOBAL_ORIGIN."""
    g = tank.geodetic
    return None if g is None else (g.latitude_deg, g.longitude_deg, g.altitude_m)


class Sinks:
    """Where estimates go: a CSV stream (a file, line-buffered, or standard output) and
    optionally the autopilot (VISION_POSITION_ESTIMATE or GPS_INPUT, stamped with the
    measurement time).

    Estimates more than ``max_age_s`` old (by their measurement time) are not sent.

    Failsafe: localization counts as lost when no estimate has come for ``lost_after_s`` (the
    source stopped, or localization failed) or the latest estimate's position standard
    deviation (the square root of the largest eigenvalue of its covariance) is above
    ``max_sigma_m``. While lost, no position is sent and a neutral hold is commanded at 5 Hz;
    positions resume with the next good estimate. Closing commands neutral once more, then
    disarms when ``disarm_on_exit``.

    Integrity (estimation/integrity.py): the position's covariance goes out grown to the
    protection level (HPL / k on the horizontal major axis: more than the filter's own when the
    innovations showed it over-confident or degraded), and an estimate whose integrity is lost
    is not sent at all, so that the autopilot's own position failsafe acts."""

    def __init__(self, out, mavlink_url, wall_time, plane_depth_m, rate_limit_hz=30.0,
                 signing_key=None, wait_autopilot_s=10.0, log=print, lost_after_s: float = 0.5,
                 geodetic=None, max_sigma_m: float | None = None, disarm_on_exit: bool = False,
                 allow_unsigned_commands: bool = False, ekf_origin=None, max_age_s: float = 1.0,
                 view=None, recorded: bool = False):
        import threading

        self.view = view                  # the live web view (hippoloc/ops/webview.py), or None
        self.rows = 0                     # estimates written

        self.wall_time = wall_time
        self.plane = plane_depth_m
        self.geodetic = geodetic          # set: positions go out as GPS_INPUT from this origin
        self.log = log
        self.link = None
        self.recording_to_vehicle = False  # a recording fed to a vehicle that would fly it
        self.lost_after_s = lost_after_s
        self.max_sigma_m = max_sigma_m
        self.disarm_on_exit = disarm_on_exit
        self.failsafe = False
        self.uncertain = False            # the latest estimate was above max_sigma_m
        self.withheld = None              # why the latest estimate was not sent (integrity lost)
        self.integrity_lost = 0           # estimates withheld for it
        # An estimate whose measurement is older than this is written to the CSV but not sent:
        # live, the acoustic chain's first seconds are localized at once after the schedule is
        # found, and an autopilot has no use for positions seconds old
        self.max_age_s = max_age_s
        self.stale = 0
        self._last = time.monotonic()
        self._stop = threading.Event()
        if mavlink_url:
            from ..drivers.mavlink_link import MavlinkLink, check_commanding

            # the failsafe's neutral hold and --disarm-on-exit are commands: signed, or over a
            # loopback or serial link, or explicitly allowed; refused before anything is sent
            check_commanding(mavlink_url, signing_key, allow_unsigned_commands,
                             " (localize sends a neutral hold when localization is lost)")
            self.link = MavlinkLink(mavlink_url, rate_limit_hz=rate_limit_hz, signing_key=signing_key,
                                    allow_unsigned_commands=allow_unsigned_commands)
            log(f"autopilot: {self.link.wait_autopilot(wait_autopilot_s)} on {mavlink_url}")
            # Positions from a recording do not follow the vehicle: an armed autopilot flying
            # them is driven by the recording (issue 18: 123 m at up to 2 m/s under a mission).
            # hippoloc's test vehicle moves by its own model; any other autopilot gets them
            # only while it is disarmed (a bench test of its EKF).
            self.recording_to_vehicle = False
            if recorded:
                from ..drivers.autopilot_params import TEST_VEHICLE_PARAM

                self.recording_to_vehicle = self.link.get_param(TEST_VEHICLE_PARAM, timeout_s=1.5) is None
                if self.recording_to_vehicle:
                    log("a recording's positions to a vehicle that is not hippoloc's test vehicle: "
                        "sent only while it is disarmed")
            if self.link.autopilot == "ardupilot" and geodetic is None:
                # VISION_POSITION_ESTIMATE needs an EKF origin; the tank's [geodetic] origin when
                # the config has one (the compass declination is computed from it)
                if ekf_origin is None or (abs(ekf_origin[0]) < 1e-9 and abs(ekf_origin[1]) < 1e-9):
                    # ArduPilot does not take an origin at 0 N 0 E: its EKF origin stays unset and
                    # the positions are never used (FACTS.md); say so before anything is sent
                    self.link.close()
                    raise HippolocError("ArduPilot needs an EKF origin for VISION_POSITION_ESTIMATE and "
                                        "ignores one at 0 N 0 E: set [geodetic] latitude_deg / longitude_deg "
                                        "(where the tank is) in the tank config")
                self.link.ekf_origin = tuple(ekf_origin)
            self._watch = threading.Thread(target=self._watchdog, name="localization-watchdog", daemon=True)
            self._watch.start()
        # A file is streamed under "<out>.partial" and renamed when the run ends normally (its
        # end, --duration, Ctrl-C, SIGTERM): a run that fails leaves an existing file as it was,
        # and a killed one its rows under a name that says they are partial.
        self.out = None if out in (None, "-") else Path(out)
        from ..atomic import check_special_output, open_in_place, partial_path

        if self.out is not None and check_special_output(self.out):
            # a device or FIFO is streamed into in place: never a ".partial" beside a device,
            # never a rename over it
            self.partial = None
            self.stream = open_in_place(self.out, "w", buffering=1)
        else:
            self.partial = None if self.out is None else partial_path(self.out)
            self.stream = sys.stdout if self.out is None else open(self.partial, "w", buffering=1)
        self.stream.write(",".join(ESTIMATE_COLUMNS) + "\n")

    def _lost_reason(self) -> str | None:
        if self.withheld:
            return f"integrity lost: {self.withheld}"
        if self.uncertain:
            return f"position sigma above {self.max_sigma_m:g} m"
        if time.monotonic() - self._last > self.lost_after_s:
            return f"no estimate for {self.lost_after_s:g} s"
        return None

    def _watchdog(self) -> None:
        while not self._stop.wait(0.1):
            why = self._lost_reason()
            if why is None:
                continue
            if not self.failsafe:
                self.failsafe = True
                self.log(f"localization lost ({why}): neutral hold")
            if self.link.autopilot_alive:
                self.link.hold()
            self._stop.wait(0.1)          # 5 Hz with the loop's own 0.1 s

    def __call__(self, est) -> None:
        p3, P3 = tank_frame(est.x, est.P, self.plane)
        self.rows += 1
        self.stream.write(estimate_line(estimate_rows(est.t_s, p3, P3)[0], est.hpl_m, est.state) + "\n")
        p, P = p3[0], P3[0]
        if self.view is not None:
            self.view.estimate(est.t_s, p, P, hpl_m=est.hpl_m, state=est.state,
                               reason=est.integrity.reason if est.integrity is not None else "")
        P = inflated_covariance(P, est.integrity)
        if P is None:
            # no protection level: nothing to tell the autopilot (the watchdog holds)
            self.withheld = est.integrity.reason or "lost"
            self.integrity_lost += 1
            return
        self.withheld = None
        if self.max_sigma_m is not None:
            sigma = float(np.sqrt(max(np.linalg.eigvalsh(P).max(), 0.0)))
            self.uncertain = sigma > self.max_sigma_m
            if self.uncertain:
                return                    # not sent; the watchdog holds the vehicle
        self._last = time.monotonic()
        if self.failsafe:
            self.failsafe = False
            self.log("localization back")
        if self.link is not None:
            if self.recording_to_vehicle and self.link.armed:
                raise HippolocError("the vehicle armed while fed a recording's positions, which do not "
                                    "follow it: stopped sending (rehearse missions and loops against "
                                    "`hippoloc vehicle-sim`; a real vehicle needs `localize --live`)")
            t_meas = self.wall_time(est.t_s)
            if time.time() - t_meas > self.max_age_s:
                self.stale += 1
                return
            # stamped with when the measurement was made, not when it is sent
            usec = int(round(t_meas * 1e6))
            # the constant-velocity model's velocity in the tank frame (a 2-D state: vz 0)
            v3 = Pv3 = None
            if est.v is not None:
                v3, Pv3 = (a[0] for a in tank_frame(est.v, est.Pv, 0.0))
            if self.geodetic is not None:
                v_ned = None if v3 is None else self.geodetic.velocity_ned(v3)
                v_sigma = None if v3 is None else float(np.sqrt(max(np.linalg.eigvalsh(Pv3).max(), 0.0)))
                self.link.send_gps(usec, *self.geodetic.to_geodetic(p), P, v_ned=v_ned, v_sigma=v_sigma)
            elif self.link.send_position(usec, p, P) and v3 is not None:
                # the constant-velocity model's velocity, so that the autopilot's EKF need not
                # differentiate positions (FACTS.md: it lags a moving receiver without it)
                self.link.send_velocity_estimate(usec, v3, Pv3)

    def status(self) -> dict:
        """The failsafe and the autopilot link, for the live view."""
        link = None
        if self.link is not None:
            link = {"autopilot": self.link.autopilot, "alive": bool(self.link.autopilot_alive),
                    "sent": int(self.link.sent)}
        return {"failsafe": bool(self.failsafe), "reason": self._lost_reason() if self.failsafe else None,
                "link": link}

    def close(self, complete: bool = True) -> None:
        """End the outputs; ``complete`` False (the run failed): the CSV stays ``.partial``."""
        self._stop.set()
        if self.stream is not sys.stdout and not self.stream.closed:
            self.stream.close()
            if self.partial is None:
                pass                          # streamed into a device or FIFO: nothing to rename
            elif complete:
                import os

                os.replace(self.partial, self.out)
            elif self.rows == 0:
                import os

                os.remove(self.partial)       # a header alone: the error says all there is
            else:
                self.log(f"the run failed: its estimates so far are in {self.partial}")
        if self.link is not None:
            self._watch.join(timeout=1)
            if self.link.autopilot_alive:
                self.link.hold()   # our own shutdown leaves the vehicle neutral
                if self.disarm_on_exit:
                    ok = self.link.arm(False)
                    self.log("disarmed" if ok else "disarm was not acknowledged")
            self.link.close()
        if self.view is not None:
            self.view.close()


def default_plane_depth(tank, with_em: bool) -> float:
    """Where a live 2-D estimate puts the receiver without a depth: at the mean depth of the
    EM beacons when EM is used, else of the acoustic beacons."""
    if with_em:
        return float(tank.em.positions[:, 2].mean())
    return float(np.mean([b.position_m[2] for b in tank.acoustic.beacons]))


def localize_live(tank, iq=None, audio=None, calibration_path=None, plane_depth_m: float | None = None,
                  method: str = "ekf", on_estimate=None, tdoa_batch: int = 1, start_near=None,
                  q_m2_per_s: float | None = None, process: str = "random_walk", on_measurement=None,
                  plane_of=None):
    """Live localization from an RTL-SDR source and/or a microphone source (real or fake),
    through replay's pipeline: ``iq`` and ``audio`` are LiveIQRecording / LiveAudioRecording
    (hippoloc.localization.live_inputs), merged in arrival order; estimates go to ``on_estimate`` as they
    come. TDOAs are extracted in batches of ``tdoa_batch`` slots, not replay's 32, since a
    TDOA waits for its batch: with one, an acoustic estimate is 53 ms old when it comes out
    (median at 117 kHz, bench/bench_live_acoustic.py; 195 ms with batches of 4). ``plane_of(t_s)``:
    the receiver's depth (the autopilot's, now), which the 2-D models' plane follows where it
    is known (replay's). Returns the ReplayResult."""
    from ..acoustic.tdoa import TdoaSettings
    from .live_inputs import arrival_order, live_dataset
    from .replay import replay

    if plane_depth_m is None:
        plane_depth_m = default_plane_depth(tank, with_em=iq is not None)
    ds = live_dataset(tank, iq, audio, plane_depth_m, calibration_path)

    def stop_inputs():                # one input ended (or failed): the run is over for all
        for rec in (iq, audio):
            if rec is not None:
                rec.source.stop()

    try:
        return replay(ds, method, calibration_path=calibration_path, q_m2_per_s=q_m2_per_s, process=process,
                      on_estimate=on_estimate, on_measurement=on_measurement,
                      merge=lambda *sources: arrival_order(*sources, stop=stop_inputs),
                      tdoa_settings=TdoaSettings(batch_windows=tdoa_batch), start_near=start_near,
                      first_beacon_search_s=60.0,   # the vehicle may move to where it can be told
                      plane_of=plane_of)
    finally:
        stop_inputs()
