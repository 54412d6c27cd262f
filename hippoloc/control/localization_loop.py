"""hippoloc's own localization in a simulated control loop: measurements generated online
from the vehicle's true position with the shared measurement models and their noise (RSS
readings of the tank's EM beacons, TDOAs of its acoustic schedule, a depth sensor), fused by
the same Localizer that replay and live use, with the constant-velocity process model so that
the controller gets a velocity too.

EM: one reading of every beacon per 1/measurement_rate_hz of the tank config, drawn from
RssModel.sample (URSM, the prior's sigma). Acoustic: one TDOA per schedule slot between the
beacon that just sent and the one before it, with TDOA_SIGMA_S of noise (about what the
acoustic chain measures on the bundled recordings: 5-6 mm RMSE). Depth: a pressure sensor at
20 Hz with DEPTH_SIGMA_M, as the vehicle carries one (eq. 3.18 alone leaves the beacons'
plane ambiguous in z).
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import HippolocError

TDOA_SIGMA_S = 3e-6          # ~4.4 mm of range difference in fresh water
DEPTH_SIGMA_M = 0.01
DEPTH_RATE_HZ = 20.0


class SimulatedLocalization:
    def __init__(self, tank, kind: str, rng: np.random.Generator, process: str = "constant_velocity",
                 q: float | None = None, start_s: float = 0.0):
        from ..acoustic.model import TdoaModel
        from ..em.model import RssModel
        from ..estimation.depth import DepthModel
        from ..localization.localizer import Localizer

        self.kind = kind
        self.rng = rng
        size = np.asarray(tank.tank.size_m, float)
        self.em = self.acoustic = None
        if kind in ("em", "fused"):
            if tank.em is None:
                raise HippolocError("--localization em: the tank config has no [em] section", tank.path)
            self.em = RssModel.from_config(tank.em, tank.water, dims=3)
            self.em_period = 1.0 / tank.em.processing.measurement_rate_hz
        if kind in ("acoustic", "fused"):
            if tank.acoustic is None:
                raise HippolocError("--localization acoustic: the tank config has no [acoustic] section", tank.path)
            from ..acoustic.sound_speed import water_sound_speed

            ids = [b.id for b in tank.acoustic.beacons]
            beacons = np.array([b.position_m for b in tank.acoustic.beacons])
            c = water_sound_speed(tank.water.temperature_c, tank.water.salinity_psu)
            self.acoustic = TdoaModel(beacons, c, 3, None, tuple(ids))
            self.order = [ids.index(b) for b in tank.acoustic.schedule.order]
            self.slot = tank.acoustic.schedule.slot_s
        if self.em is None and self.acoustic is None:
            raise HippolocError(f"--localization {kind!r}: expected em, acoustic or fused")
        if q is None:
            # white acceleration of 1 m^2/s^3: of 0.005-3 tried on the circle (em and acoustic),
            # 0.5-3 track best (position RMS 8-10 cm em, 4-5 cm acoustic); below 0.02 the estimate
            # lags the controlled vehicle and the loop diverges
            q = 1.0 if process == "constant_velocity" else (3e-3 if self.acoustic is not None else 0.01)
        self.depth = DepthModel(DEPTH_SIGMA_M)
        self.loc = Localizer(3, np.zeros(3), size, "ekf", q, depth_model=self.depth,
                             max_components=4, process=process)
        self._next = {"em": start_s if self.em is not None else np.inf,
                      "acoustic": start_s + self.slot if self.acoustic is not None else np.inf,
                      "depth": start_s}
        self._slot_index = 1
        self.last = None
        self.measurements = 0

    def step(self, t_s: float, p_true: np.ndarray):
        """Every measurement due by t_s, from the true position now, at its own time (a caller
        that was away, arming a vehicle on ArduSub SITL for a second or two, gets the readings
        the sensors made meanwhile, as a real one would: before, one reading of each kind came
        at t_s, and the acoustic filter's start of the loop had a sigma of 0.89 m from a single
        TDOA after the gap); the latest estimate (or None)."""
        p = np.asarray(p_true, float)
        while due := self._due(t_s):
            self._step_once(min(due), p)
        return self.last

    def _due(self, t_s: float) -> list:
        return [t for t in self._next.values() if t <= t_s]

    def _step_once(self, t_s: float, p: np.ndarray) -> None:
        # the depth first: a filter that starts from RSS readings takes it into its start
        if t_s >= self._next["depth"]:
            self._next["depth"] += 1.0 / DEPTH_RATE_HZ
            self.loc.add_depth(t_s, p[2] + DEPTH_SIGMA_M * self.rng.standard_normal())
        if self.em is not None and t_s >= self._next["em"]:
            self._next["em"] += self.em_period
            self.last = self.loc.add_rss(t_s, self.em, self.em.sample(p, self.rng)) or self.last
            self.measurements += 1
        if self.acoustic is not None and t_s >= self._next["acoustic"]:
            self._next["acoustic"] += self.slot
            n = len(self.order)
            j, i = self.order[self._slot_index % n], self.order[(self._slot_index - 1) % n]
            self._slot_index += 1
            tau = float(self.acoustic.tdoa(p, i, j)) + TDOA_SIGMA_S * self.rng.standard_normal()
            self.last = self.loc.add_tdoa(t_s, self.acoustic.pair(i, j, TDOA_SIGMA_S), tau) or self.last
            self.measurements += 1

    def warm_up(self, position_of, dt_s: float) -> None:
        """Localize the vehicle from start_s until 0 along ``position_of(t)`` (where it was
        before the run: at rest at its start, or already on a periodic trajectory), so that the
        filter has a position and a velocity when the controller takes over."""
        t = self._next["depth"]
        while t < -1e-9:
            self.step(t, position_of(t))
            t += dt_s


class PositionFeed:
    """hippoloc's simulated localization feeding an autopilot, as `localize --live` feeds one:
    each new estimate goes out as a position (VISION_POSITION_ESTIMATE, stamped with its
    measurement time), with ``velocity`` also the constant-velocity model's velocity
    (VISION_SPEED_ESTIMATE). Off by default: the control loop's filter (q = 1 m^2/s^3, tuned for
    the controller) has a velocity error of 0.28 m/s RMS with EM (0.07 acoustic; 0.1 m/s at a
    30 cm/s crawl), and on ArduSub SITL, fused (EK3_SRC1_VELXY 6), it left the vehicle at
    0.17-0.19 m/s through the failsafe's zero-velocity brake, against 0.06-0.07 m/s without."""

    def __init__(self, link, loc: SimulatedLocalization, velocity: bool = False):
        self.link, self.loc, self.velocity = link, loc, velocity
        self.last_sent_t_s = None       # the measurement time of the estimate last sent

    def step(self, t_s: float, truth) -> tuple | None:
        """Measurements at the true position (none without a truth: a dead sensor); the
        estimate as (position at t_s, its largest sigma, its age), or None before the first."""
        e = self.loc.step(t_s, truth) if truth is not None else self.loc.last
        if e is None:
            return None
        if e.t_s != self.last_sent_t_s:
            usec = int((time.time() - (t_s - e.t_s)) * 1e6)
            if self.link.send_position(usec, e.x, e.P) and self.velocity and e.v is not None:
                self.link.send_velocity_estimate(usec, e.v, e.Pv)
            self.last_sent_t_s = e.t_s
        return (e.x + (e.v if e.v is not None else 0.0) * (t_s - e.t_s),
                float(np.sqrt(max(np.linalg.eigvalsh(e.P).max(), 0.0))), t_s - e.t_s)
