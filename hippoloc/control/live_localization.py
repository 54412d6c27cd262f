"""hippoloc's live localization inside the control loop's process (`follow --live`): the live
inputs (an RTL-SDR and/or a microphone, real or synthesized), the Localizer and the controller in one process,
with one clock and one MAVLink link.

The live pipeline (localization.live.localize_live) runs in a thread from the run's start;
the control loop asks for the latest estimate every tick (``step``, the interface of
localization_loop.PositionFeed). The controller acts on that estimate, and its covariance and
age gate the loop's failsafes; each new estimate also goes to the autopilot over the loop's own
link (VISION_POSITION_ESTIMATE, stamped with its measurement time), sent from the loop's thread,
so that the link has one writer. A sensor that stops (a dongle unplugged, a stream that ends,
an input that fails) stops the estimates, and the loop's lost-position failsafe takes it from
there, as for any lost position.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..localization.replay import count_reasons


class LiveLocalization:
    def __init__(self, tank, link, iq=None, calibration_path=None, plane_depth_m: float | None = None,
                 process: str = "constant_velocity", q_m2_per_s: float | None = None, depth_of=None,
                 log=print, origin: float | None = None, wall0: float | None = None, audio=None,
                 start_near=None, recorders=()):
        """``iq``, ``audio``: a LiveIQRecording and a LiveAudioRecording (localization.live_inputs),
        either or both, whose sources stamp their blocks from ``origin`` (time.monotonic() at
        their start). ``depth_of()``: the vehicle's depth (the autopilot's pressure sensor), or
        None before it is known: the estimate's z, and the depth of the plane its 2-D models
        are evaluated on (sources.on_plane). ``start_near``: where the vehicle starts
        (x, y), for telling which beacon sends first. ``recorders``: the inputs' recorders
        (follow --record), closed at the stop."""
        from ..localization.live import default_plane_depth

        self.tank, self.link, self.iq, self.audio = tank, link, iq, audio
        self.start_near = start_near
        self.recorders = list(recorders)
        self.calibration_path = calibration_path
        self.plane = plane_depth_m if plane_depth_m is not None else default_plane_depth(tank, with_em=iq is not None)
        self.process, self.q = process, q_m2_per_s
        self._depth_of = depth_of or (lambda: None)
        self.log = log
        self.origin = time.monotonic() if origin is None else origin
        self.wall0 = time.time() if wall0 is None else wall0
        self._lock = threading.Lock()
        self.last = None                 # the latest estimate
        self.estimates = 0
        self.states: dict = {}           # estimates by integrity state (ok / degraded / lost)
        self.reasons: dict = {}          # ... and why the others were not ok, by kind
        self._sent_t_s = None
        self._thread = threading.Thread(target=self._run, name="live-localization", daemon=True)

    def start(self) -> "LiveLocalization":
        self._thread.start()
        return self

    def _run(self) -> None:
        from ..localization.live import localize_live
        from ..ops.priority import urgent_thread

        urgent_thread()          # the loop's estimates come from here (ops/priority.py)
        try:
            localize_live(self.tank, self.iq, self.audio, self.calibration_path, self.plane, "ekf",
                          on_estimate=self._on_estimate, q_m2_per_s=self.q, process=self.process,
                          start_near=self.start_near,
                          plane_of=self._plane_of())
        except BaseException as exc:  # noqa: BLE001 - reported by the loop's failsafe and the log
            self.log(f"live localization stopped: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")

    def _on_estimate(self, e) -> None:
        with self._lock:
            self.last = e
            self.estimates += 1
            state = e.integrity.state if e.integrity is not None else "unassessed"
            self.states[state] = self.states.get(state, 0) + 1
            if state != "ok":
                count_reasons(self.reasons, e.integrity)

    def _plane_of(self):
        """The depth the 2-D models are evaluated at (localization/sources.on_plane): the
        autopilot's now (measurements are fresh). Fused, the TDOAs' alone; the EM readings keep
        the fixed plane.

        - One sensor: on ArduSub SITL the EM estimate on the fixed plane stood still at a
          corner of tank-loop (legs 0.1 m off it), "ok" for up to 1.05 s; at the depth, done on
          6 of 6.
        - Fused, the TDOAs at the depth: vehicle-sim rehearsals, seeds 1-3, both autopilots,
          localization 0.018-0.025 m against 0.024-0.028 on the fixed plane (acoustic alone
          0.017-0.024), no acoustic excluded (docs/control.md).
        - Fused, the EM readings too at the depth: the EM readings' own solution lay 0.33-0.36
          m from the acoustic's as the vehicle set off, and a sound acoustic was excluded (and
          not readmitted while it moved) in 6 of 11 rehearsals (0.037-0.068 m); on the fixed
          plane in 1 of 9. Why the better EM model makes the referee disagree there is not
          found (issue 30); where the acoustic leads, the EM readings are not fused anyway."""
        depth = lambda t_s: self._depth_of()  # noqa: E731
        if self.iq is not None and self.audio is not None:
            return {"rss": None, "tdoa": depth}
        return depth

    def depth_of(self) -> float:
        d = self._depth_of()
        return self.plane if d is None else d

    def stop(self) -> None:
        for rec in (self.iq, self.audio):
            if rec is not None:
                rec.source.stop()
        self._thread.join(timeout=5)
        for r in self.recorders:
            r.close()

    def step(self, t_s: float, truth=None) -> tuple | None:
        """The latest estimate as (position now, its largest sigma, its age), or None before
        the first and while its integrity is lost; a new one is sent to the autopilot first.
        The covariance sent and judged is the estimate's grown to its protection level
        (integrity.inflated_covariance, as localize --live sends it): a degraded estimate
        reaches the autopilot and the loop's sigma failsafe as far as it can be trusted, a lost
        one not at all (before, the raw filter covariance went out whatever the integrity
        said: a stuck estimate 1.1 m off reported a sigma of 0.15 m on ArduSub SITL, issue 31)."""
        from ..estimation.integrity import inflated_covariance

        with self._lock:
            e = self.last
        if e is None:
            return None
        P = inflated_covariance(e.P, e.integrity)
        if e.t_s != self._sent_t_s:
            if P is not None:
                x3 = np.r_[e.x[:2], self.depth_of()]
                P3 = np.diag([P[0, 0], P[1, 1], 0.01 ** 2])
                P3[:2, :2] = P[:2, :2]
                self.link.send_position(int((self.wall0 + e.t_s) * 1e6), x3, P3)
            self._sent_t_s = e.t_s
        if P is None:
            return None                   # lost: no position (the loop's failsafe takes it)
        age = (time.monotonic() - self.origin) - e.t_s
        v = e.v if e.v is not None else np.zeros(2)
        x = np.r_[e.x[:2] + v[:2] * age, self.depth_of()]
        return x, float(np.sqrt(max(np.linalg.eigvalsh(P[:2, :2]).max(), 0.0))), age
