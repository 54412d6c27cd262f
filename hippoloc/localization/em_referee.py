"""Fused runs: the EM readings beside a filter the acoustic leads (issue 30).

Where the TDOAs hold the position (millimetres) the EM readings (centimetres, their errors
correlated by fading and a multipath fixed in space) are not fused (``acoustic_holds``), but
they are the acoustic's referee:

- **the clocks** (estimation/clock_offset.py): each reading's residual against the acoustic-led
  track, fitted on the rate its level changes at along it, is the offset between the audio's and
  the I/Q's time stamps;
- **the separation** (estimation/sensor_separation.py): a filter on the EM readings alone (EM
  alone's defaults) runs beside the fused one, and how far apart the two lie goes to the
  integrity monitor;
- **the judgement**: where the two disagree and the acoustic's own data put it in doubt while
  the EM solution's own checks hold, the acoustic is excluded and the fused filter goes on from
  the EM readings' own (Localizer.exclude).

:class:`EmReferee` keeps the state of all three; ``EmSource`` (sources.py) calls it per reading.
"""

from __future__ import annotations

import numpy as np

from ..estimation.clock_offset import ClockOffsetCheck
from ..estimation.noise_scale import ReadingNoiseScale
from ..estimation.sensor_separation import SensorSeparation
from .localizer import Localizer
from .motion import recent_velocity

# EM alone's process noise (replay.default_process_noise's, random walk), for the EM solution
# kept beside a fused one
EM_ALONE_Q_M2_PER_S = 0.01


class EmReferee:
    # Fused, an EM reading is fused only once no TDOA has been fused for this long: where the
    # acoustic holds the position the EM readings add nothing a replay could measure (fused /
    # acoustic 0.93-1.07 over the same times, tests/foreign/fused.py) and in the loop made the
    # position about twice the acoustic's (0.050-0.076 m against 0.025-0.029, follow --live
    # --synthesize, docs/control.md). They start the filter, take over when the TDOAs stop
    # (0.3 s: inside the loop's 0.5 s lost-position failsafe) and referee the acoustic all along.
    EM_AIDS_AFTER_S = 0.3

    def __init__(self, n_beacons: int):
        self.n_beacons = n_beacons
        self.clock = ClockOffsetCheck()
        self._track: list = []        # (t, position) of the acoustic-led filter before each reading
        self._track_start = None      # the filter start (Localizer.starts) the track belongs to
        self.separation = SensorSeparation()
        self._alone: Localizer | None = None    # the EM readings' own filter, from the first reading
        self.alone_noise = ReadingNoiseScale()

    @classmethod
    def acoustic_holds(cls, loc, t_s: float) -> bool:
        """A TDOA was fused in the last EM_AIDS_AFTER_S: the EM readings are judged, not fused."""
        last = loc.last_used_t.get("acoustic")
        return last is not None and t_s - last < cls.EM_AIDS_AFTER_S

    def check_clock(self, loc, t_s, x, residual, H, variance) -> None:
        """One reading's residuals against the rate the levels change at along the acoustic-led
        track (the filter's positions before each reading): their fit is the clock offset
        between the audio and the I/Q, which goes to the integrity monitor. Called only while
        the acoustic leads: the EM readings' own track fits them whatever the clocks do (a clock
        check there pulled a 1.5 s offset to 0.9 +- 0.24 s, not found: tests/test_fusion.py)."""
        if self._track_start != loc.starts:
            # a new filter (the acoustic's takeover, a restart): its track starts here
            self._track_start = loc.starts
            self._track.clear()
            self.clock.track_restarted()
        self._track.append((t_s, np.array(x, float)))
        if len(self._track) > 64:
            del self._track[:32]
        v = recent_velocity(self._track)
        if v is None:
            return
        self.clock.observe(t_s, residual, H @ v, 1.0 / variance)
        loc.integrity.clock_offset(t_s, self.clock.result(), float(np.linalg.norm(v[:2])))

    def observe(self, loc, t_s: float, now, update_alone) -> None:
        """The reading into the EM readings' own filter (``update_alone(localizer, noise,
        prediction)`` fuses it there, as EM alone would), the fused prediction ``now``'s
        distance from that filter's estimate to the integrity monitor, and the judgement."""
        if self._alone is None:
            self._alone = Localizer(loc.dims, loc.low, loc.high, "ekf", EM_ALONE_Q_M2_PER_S,
                                    max_components=max(self.n_beacons, 1))
        now_alone = self._alone.estimate(t_s, assess=False) if self._alone.started else None
        alone = update_alone(self._alone, self.alone_noise, now_alone)
        if alone is None or now is None:
            return
        self.separation.observe(t_s, (now.x - alone.x)[:2], (now.P + alone.P)[:2, :2], alone.P[:2, :2])
        apart = self.separation.result()
        loc.integrity.sensor_separation(t_s, apart)
        if apart is not None and apart.disagree:
            self._judge(loc, t_s, alone, apart)

    def _judge(self, loc, t_s: float, alone, apart) -> None:
        """The EM readings' solution and the fused one (the acoustic's, which leads) disagree:
        two sensors cannot outvote each other, their own data decide. Where the acoustic's put
        it in doubt (IntegrityMonitor.in_doubt) and the EM solution's own checks hold, the
        acoustic is excluded and the filter goes on from the EM readings' own; the TDOAs come
        back once a fix from them agrees with it (Localizer.exclude). Where the acoustic's own
        data hold (a clock offset, a wrong EM calibration), nothing is excluded: the estimates
        are degraded and the level covers either (integrity.sensor_separation)."""
        if "acoustic" in loc.excluded or not self.acoustic_holds(loc, t_s) or alone.state != "ok":
            return
        doubt = loc.integrity.in_doubt("acoustic", t_s)
        if doubt is None:
            return
        loc.exclude("acoustic", t_s, self._alone,
                    f"its solution lies {apart.distance_m:.2f} m from the EM readings' and {doubt}")
