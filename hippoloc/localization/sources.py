"""Sources of measurements: each turns one part of a dataset (recorded or live) into
time-stamped measurements ``(t_s, priority, kind, payload)`` and fuses its own kind into the
Localizer. The run that assembles them (replay, live) merges them in time order and knows
nothing of what each one is; a source knows nothing of who listens to the estimates.

- :class:`EmSource`: RSS readings from the I/Q (or an RSS file), the range model.
- :class:`AcousticSource`: TDOAs from the audio, with the two pieces of feedback the chain takes
  from the localizer's estimates (the surface echo's geometry; range changes that keep the
  slot-period tracker free of the receiver's motion), the correction of each TDOA for the
  receiver's motion between its two arrivals, and the noise its innovations show.
- :class:`DepthSource`: the depth sensor's samples (3-D estimation).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..acoustic import resolution
from ..acoustic.drift import PositionLog, emission_drift
from ..em.model import RssModel
from ..errors import HippolocError
from ..estimation.noise_scale import NoiseScale, ReadingNoiseScale
from .em_referee import EmReferee
from .motion import recent_motion, recent_velocity

def on_plane(model, plane_of, t_s: float):
    """``model`` (an RssModel or TdoaModel) with its 2-D plane at the receiver's depth at t_s:
    ``plane_of(t_s)`` gives it (a recording's depth sensor; live, the autopilot's depth now) or
    None (not known yet: the fixed plane). A path that changes depth leaves a fixed plane by
    tenths of a metre, and near a beacon that is a range error of the same order: on ArduSub
    SITL the EM estimate of tank-loop's 0.5 and 0.7 m legs on the 0.6 m plane stood still at a
    corner, "ok", for up to 1.05 s (issue 31; on a one-depth copy of the path at the plane,
    0.10-0.15 s)."""
    if plane_of is None or model.dims != 2:
        return model
    d = plane_of(t_s)
    if d is None or d == model.plane_z_m:
        return model
    return dataclasses.replace(model, plane_z_m=float(d))


# Ties between sources at the same time: EM readings first, then TDOAs, then depth.
RSS, TDOA, DEPTH = 0, 1, 2


class EmSource:
    """The dataset's EM readings; ``flagged`` counts the readings the extractor flagged, by
    reason; ``clipped`` the readings with clipped samples, as they are fused. Fused, the
    readings are the acoustic's referee (em_referee.py) and fused only where it does not hold."""

    kind = "rss"

    def __init__(self, ds, cal, cal_path, dims: int, plane, progress=None, fused: bool = False,
                 plane_of=None):
        self.model = RssModel.from_config(ds.tank.em, ds.tank.water, cal, dims=dims, plane_z_m=plane,
                                          calibration_path=cal_path)
        self.plane_of = plane_of                # a 2-D plane that follows the depth (on_plane)
        self.flagged: dict = {}
        readings, self.duration = ds.iter_rss(progress, self.flagged)
        self.measurements = ((t, RSS, "rss", (z, clip, snr)) for t, z, snr, clip in readings)
        self.clipped = 0
        self.noise = ReadingNoiseScale()
        self.fused = fused
        self.referee = EmReferee(self.model.n_beacons) if fused else None

    @property
    def clock(self):
        """Fused: the clock check between the I/Q and the audio (None alone)."""
        return self.referee.clock if self.referee is not None else None

    def fuse(self, loc, t_s: float, payload, on_measurement=None):
        z, clip, snr = payload
        self.clipped += int(clip > 1e-3)
        if on_measurement is not None:
            on_measurement("rss", t_s, {"rss_db": z, "snr_db": snr})
        z = np.asarray(z, float)
        model = on_plane(self.model, self.plane_of, t_s)
        now = loc.estimate(t_s, assess=False) if loc.started else None
        if self.referee is not None and EmReferee.acoustic_holds(loc, t_s):
            # the acoustic leads: the reading is judged (its noise, the clock check, the EM
            # solution's separation) but not fused
            self._observe_only(loc, model, t_s, z, now)
            est = None
        else:
            # with the acoustic excluded the filter is the EM readings' own (Localizer.exclude)
            # and takes them as EM alone does
            est = self._update(loc, model, self.noise, t_s, z, self.fused and "acoustic" not in loc.excluded, now)
        if self.referee is not None:
            self.referee.observe(
                loc, t_s, now,
                lambda alone, noise, now_alone: self._update(alone, model, noise, t_s, z, False, now_alone))
        return est

    def _observe_only(self, loc, model, t_s: float, z, now) -> None:
        """What _update measures of a reading before fusing it, without fusing it; counted as
        a reading (held back, and its missing beacons as missing)."""
        loc.counters.reading(z.size, int(np.isnan(z).sum()))
        loc.counters.held_back += 1
        if now is not None:
            self._measure(loc, model, self.noise, t_s, z, True, now)

    def _measure(self, loc, model, noise: ReadingNoiseScale, t_s: float, z, clock: bool, now) -> None:
        """The noise the readings really have, correlation in time included
        (estimation/noise_scale.py), measured against ``now`` (loc's prediction, before the
        update), and with ``clock`` (fused, the acoustic leading), the clock check."""
        h, H, sig = model.linearize(now.x)
        H = np.asarray(H)[:, : now.x.size]
        hph = np.einsum("ki,ij,kj->k", H, now.P[: H.shape[1], : H.shape[1]], H)
        r = np.broadcast_to(np.asarray(sig, float), z.shape) ** 2
        noise.observe(z - h, hph, r)
        if clock and self.referee is not None:
            self.referee.check_clock(loc, t_s, now.x, z - h, H, hph + r * noise.scale)

    def _update(self, loc, model, noise: ReadingNoiseScale, t_s: float, z, fused: bool, now=None):
        """One reading into ``loc`` with ``model`` (on the plane of the reading's time) and the
        noise its innovations show (``now``: loc's prediction at t_s, None before it started)."""
        if now is not None:
            self._measure(loc, model, noise, t_s, z, False, now)
        f = noise.factor if fused else np.sqrt(noise.scale)
        if f != 1.0:
            model = dataclasses.replace(model, sigma0_db=model.sigma0_db * f, slope_db_per_m=model.slope_db_per_m * f)
        est = loc.add_rss(t_s, model, z)
        if est is not None and not fused and (noise.rho > 0 or noise.acf is not None):
            # Alone, the filter keeps its gain (the correlation factor on R made the random
            # walk lag: 7 -> 14 cm), but its covariance believes the readings independent: the
            # error of a steady filter e_k = a e_(k-1) + K v_k under correlated errors has
            # 1 + 2 sum_l a^l rho_l times the variance it has under independent ones (a = 1 - K,
            # K the reading's information share; ReadingNoiseScale.variance_growth). The
            # estimate says so, and its protection level with it (0.26-0.47 2-sigma coverage
            # and 9-13 % of estimates outside the level before, on tests/foreign/fused.py's I/Q).
            g = noise.variance_growth(1.0 - est.information_share)
            est.P = est.P * g
            est.integrity = loc.integrity.assess(t_s, est.P)
        return est


class DepthSource:
    kind = "depth"

    def __init__(self, depth: dict):
        self.measurements = ((float(t), DEPTH, "depth", d) for t, d in zip(depth["t_s"], depth["depth_m"]))

    def fuse(self, loc, t_s: float, payload, on_measurement=None):
        loc.add_depth(t_s, payload)
        return None


class AcousticSource:
    """The dataset's TDOAs. Building it finds which beacon sends first where the manifest does
    not say (chain.find_shift, from the first cycles); ``observe`` takes each estimate (the
    feedback); ``summary`` raises the acoustic chain's one-line errors or returns its figures."""

    kind = "tdoa"
    HISTORY = 256          # estimates kept for the feedback (trimmed by half when full)
    EXTRAPOLATE_MAX_S = 1.0  # how far past the last estimate a range is carried on by the velocity
    # ... and only while the last second of estimates lies on a line to within this: across a
    # jump (a fused run's EM-only start meeting the first TDOAs) the velocity is noise, and the
    # closures of the first cycles weigh most (a walls-0.95 fused recording: 2.0 cm RMSE at
    # 2-4 s carried on regardless, 0.7 held)
    CARRY_ON_MAX_SCATTER_M = 0.01

    def __init__(self, ds, loc, cal, dims: int, plane, depth: dict | None, settings,
                 surface_echo: str = "auto", start_near=None, first_beacon_search_s: float | None = None,
                 progress=None, plane_of=None):
        from ..acoustic import chain
        from ..acoustic.model import TdoaModel

        self.ds, self.loc, self.settings = ds, loc, settings
        self.c = chain.sound_speed(ds, cal)
        self.order = chain.schedule_order(ds)
        self.beacons = np.array([b.position_m for b in ds.tank.acoustic.beacons])
        self.model = TdoaModel(self.beacons, self.c, dims, plane, tuple(b.id for b in ds.tank.acoustic.beacons))
        self._dims, self._depth = dims, depth
        self.plane_of = plane_of                # a 2-D plane that follows the depth (on_plane)
        max_cycles = (int(first_beacon_search_s / (ds.tank.acoustic.schedule.slot_s * len(self.order)))
                      if first_beacon_search_s else None)
        shift = None if ds.audio.first_beacon else chain.find_shift(ds, settings, self.c, self.model,
                                                                     max_cycles=max_cycles, near=start_near)
        self.history: list = []   # (t, position) of past estimates, for the slot-period tracker
        self.positions_log = PositionLog()      # every estimate, for the drift (acoustic/drift.py)
        use_echo = surface_echo == "on" or (surface_echo == "auto" and ds.audio.medium == "water")
        echo = (chain.surface_echo(self.beacons[self.order], self.c, self._position_of)
                if use_echo and settings.mode == "known" else None)
        self.extractor = chain.make_extractor(ds, settings, self.c, shift, echo, self._range_of)
        rec = self.extractor.rec
        self.duration = lambda: rec.duration_s
        n_slots = int(rec.duration_s / ds.tank.acoustic.schedule.slot_s)
        self.measurements = self._tdoas(progress, n_slots)
        self.noise = NoiseScale()
        self.pairs_seen: set = set()
        self.sigmas: list = []

    # -- the feedback the chain takes from the estimates -----------------------------------
    def positions(self, t_s: float, x) -> np.ndarray:
        """The receiver at state ``x`` as the model at t_s places it (on its plane then)."""
        return on_plane(self.model, self.plane_of, t_s).positions(x)

    def _position_of(self, t_s):
        if not self.loc.started:
            return None
        p = self.positions(t_s, self.loc.estimate(t_s).x)
        if self._dims == 2 or self._depth is None:
            return p
        return np.array([p[0], p[1], np.interp(t_s, self._depth["t_s"], self._depth["depth_m"])])

    def _range_of(self, k: int, t_s: float, carry_on: bool = False):
        """Range from the estimated position at t_s to the k-th beacon of the schedule; past the
        last estimate held there, or with ``carry_on`` carried on by the velocity (the cycle
        closure's)."""
        history = self.history
        if len(history) < 2 or t_s < history[0][0]:
            return None
        ts = [h[0] for h in history[-64:]]
        ps = np.array([h[1] for h in history[-64:]])
        p = np.array([np.interp(t_s, ts, ps[:, a]) for a in range(3)])
        ahead = t_s - ts[-1]
        if ahead > 0 and carry_on:
            # The extractor forms a batch of TDOAs before the localizer has fused them: the
            # cycle closure asks for the range at the batch's last arrival, up to 0.26 s past
            # the last estimate. Held at the last estimate, the closure kept most of the
            # cycle's range change and the tracked drift followed the path (34 -> 3 ppm over a
            # loop for a true 20, tests/foreign/room.py); the motion is carried on instead.
            # (Only there: carried on for the tracking gate too, it followed a wrong velocity
            # in a walls-0.95 room, 79 -> 148 cm, and the fused run on another, 0.89 -> 1.05.)
            if ahead > self.EXTRAPOLATE_MAX_S:
                return None
            motion = recent_motion(history)
            v = motion[0] if motion is not None and motion[1] <= self.CARRY_ON_MAX_SCATTER_M else None
            if v is not None:
                # at most the speed the chain allows a receiver (a track jumping between
                # reflections has a velocity no vehicle has)
                v = v * min(1.0, self.settings.max_speed_m_per_s / max(float(np.linalg.norm(v)), 1e-12))
                p = p + v * ahead
        return float(np.linalg.norm(p - self.beacons[self.order[k]]))

    def _velocity(self):
        """The receiver's velocity over the last second of estimates (least squares)."""
        return recent_velocity(self.history)

    def _skew(self, m, v) -> float:
        """A TDOA compares arrivals one or more slots apart, while the receiver moves (at ``v``,
        _velocity): the earlier beacon's range is brought forward to the later arrival's time,
        so that the model's single position applies (a correction the thesis does not make)."""
        if v is None:
            return 0.0
        p = self.history[-1][1]
        b = self.beacons[self.order[m.i]]
        u = (p - b) / max(np.linalg.norm(p - b), 1e-6)
        dt = (m.slot - m.prev_slot) * self.extractor.period
        return -float(u @ v) * dt / self.c     # tau + (R_i(t_i) - R_i(t_j)) / c

    def observe(self, t_s: float, position) -> None:
        self.history.append((t_s, position))
        self.positions_log.append(t_s, position)
        if len(self.history) > self.HISTORY:
            del self.history[: self.HISTORY // 2]

    # -- measurements -----------------------------------------------------------------------
    def _tdoas(self, progress, n_slots: int):
        for m in self.extractor.run():
            if progress:
                progress(min(m.slot, n_slots), n_slots)
            yield m.t_s, TDOA, "tdoa", m

    def fuse(self, loc, t_s: float, m, on_measurement=None):
        if on_measurement is not None:
            ids = [self.ds.tank.acoustic.beacons[self.order[k]].id for k in (m.i, m.j)]
            on_measurement("tdoa", t_s, {"pair": ids, "flag": m.flag, "sigma_us": float(m.sigma_s) * 1e6})
        if m.flag != "ok":
            loc.counters.reading(1, 1)
            # refused by the extractor: in the integrity's rejected share, not in its
            # consistency (no innovation to judge); before the filter starts there is no
            # estimate to judge (the pair histories are still filling)
            if loc.started:
                loc.integrity.observe_refused(t_s, "acoustic")
            return None
        i, j = self.order[m.i], self.order[m.j]
        self.pairs_seen.add((i, j))
        v = self._velocity()                  # the history changes only after the estimate
        z = m.tau_s + self._skew(m, v)
        sigma = self.noise.sigma(m.sigma_s)
        pair = on_plane(self.model, self.plane_of, t_s).pair(i, j, sigma)
        if loc.started and "acoustic" not in loc.excluded:
            # against the position at the TDOA's own time (live, it may come after newer EM
            # readings: Localizer.retrodicted), as the filter stands before predicting to it:
            # with the constant-velocity model the motion over the slot counts as noise here.
            # (Against the prediction instead, walls-0.84 image-source 2-sigma coverage went
            # 0.84/0.83/0.81 -> 0.81/0.80/0.79 and one RMSE 1.32 -> 1.47 cm: kept as it is.)
            now = loc.estimate(t_s, assess=False)     # x and P only: no integrity to assess here
            seen = loc.retrodicted(pair, t_s)
            h, H, _ = seen.linearize(now.x)
            self.noise.observe(float(z - h[0]), float((H @ now.P @ H.T).ravel()[0]), m.sigma_s)
            self._judge_resolution(loc, t_s, m, i, j, v)
        self.sigmas.append(sigma)
        return loc.add_tdoa(t_s, pair, z)

    def _judge_resolution(self, loc, t_s: float, m, i: int, j: int, v) -> None:
        """Whether this TDOA's stated scatter is that of one arrival, with the motion allowed
        at the receiver's speed and distances from the two beacons over its pair's history
        span (acoustic/resolution.py), for the integrity monitor. Needs a carrier (the
        known-burst mode) and a last second of estimates."""
        carrier = getattr(self.extractor, "carrier_hz", None)
        if carrier is None or v is None:
            return
        p = self.history[-1][1]
        span = (self.settings.history - 1) * len(self.order) * self.extractor.period
        motion = resolution.motion_scatter_m(float(np.linalg.norm(v)), float(np.linalg.norm(p - self.beacons[i])),
                                             float(np.linalg.norm(p - self.beacons[j])), span)
        limit = resolution.one_arrival_scatter_m(carrier, self.c, motion)
        loc.integrity.observe_resolution(t_s, "acoustic", resolution.resolved(m.sigma_s, self.c, limit), limit)

    # -- after the run ----------------------------------------------------------------------
    def summary(self) -> dict:
        """The chain's figures for the replay's summary, or its one-line error where it
        produced nothing usable."""
        from ..acoustic import chain
        from ..acoustic.tdoa import envelope_from_side_peak

        ds, ex = self.ds, self.extractor
        st = ex.stats
        if st.tdoas == 0 or st.slots == st.clipped_slots:
            why = "every slot is clipped" if st.slots and st.slots == st.clipped_slots else "no TDOA could be formed"
            raise HippolocError(f"no usable TDOAs: {why} ({st.slots} slots, {st.silent_slots} silent, "
                                f"{st.clipped_slots} clipped)", ds.audio.path)
        hint = chain.burst_hint(ds, self.settings, st, ex.burst_match)
        if hint:
            raise HippolocError("no usable TDOAs" + hint, ds.audio.path)
        sched = ds.tank.acoustic.schedule
        closures = ex.drift_estimate()
        if not np.isfinite(closures[0]):
            closures = ((ex.period / sched.slot_s - 1) * 1e6, float("nan"))
        # the run's drift from the emission times where the arrivals have them (known-burst
        # mode), else from the cycle closures (acoustic/drift.py)
        fit = emission_drift(ex.emissions, self.positions_log, self.beacons[self.order], self.c,
                             sched.slot_s)
        drift = fit[:2] if fit is not None else closures
        # The schedule as found (or as the manifest gave it): slot 0 begins at
        # schedule_start_s on the recording's clock, sent by first_beacon; the slot period is
        # measured in the receiver's clock, so clock_drift_ppm > 0 means the beacons' slots are
        # longer than nominal there (the beacon controller's clock runs slow against the
        # receiver's).
        out = {"slots": st.slots, "slots_silent": st.silent_slots, "slots_clipped": st.clipped_slots,
               "tdoas": st.tdoas, "tdoas_poor": st.poor, "tdoas_outlier": st.outliers,
               "schedule_start_s": ex.phase, "schedule_found": ex.blind,
               "first_beacon": sched.order[ex.shift % len(sched.order)],
               # the tracker's period at the end (what the last windows were cut with), and the
               # run's drift from every cycle closure (acoustic/tdoa.py: drift_estimate)
               "slot_period_s": ex.period,
               "clock_drift_ppm": drift[0],
               "clock_drift_from": "emissions" if fit is not None else "closures",
               "clock_drift_closures_ppm": closures[0],
               # cycle closures the drift tracker took, and those it refused as a drift
               # beyond MAX_DRIFT_PPM (biased TDOAs, not a clock)
               "clock_closures": st.closures, "clock_closures_implausible": st.closures_implausible,
               "clock_closures_at_bound": st.closures_at_bound,
               # arrivals taken before the tracking gate: a path there slot after slot
               # (acoustic/tdoa.py: TdoaExtractor._first_arrival)
               "arrivals_before_gate": st.arrivals_before_gate,
               "gates_released": st.gates_released,
               "sound_speed_m_per_s": self.c}
        if fit is not None:
            out["clock_drift_arrivals_kept"] = fit[2]
        if np.isfinite(drift[1]):            # from the fit, or two batches of closures at least
            out["clock_drift_sigma_ppm"] = drift[1]
        if ex.burst_match is not None:
            out["burst_match"] = ex.burst_match
        # which direct-path detector ran and why: the correlation's largest side peak against
        # the share from which the envelope runs (acoustic/tdoa.py)
        out["detector"] = (st.detector if not (st.envelope_batches and st.raw_batches)
                           else f"envelope in {st.envelope_batches}, raw in {st.raw_batches} batches")
        if st.side_peak is not None:
            out["detector_side_peak"] = round(st.side_peak, 3)
            out["detector_envelope_from_side_peak"] = round(envelope_from_side_peak(self.settings), 3)
        return out
