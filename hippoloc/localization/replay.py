"""Replay a recorded or simulated dataset: extraction, estimation, summary against truth.

EM readings (from I/Q or an RSS file), TDOAs (from audio) and depth samples are merged in time
order into one :class:`~hippoloc.localization.localizer.Localizer`; a dataset with both audio and I/Q fuses
both.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from ..calibration.file import load_calibration
from ..dataset import Dataset
from ..em.model import RssModel
from ..errors import HippolocError
from ..estimation.depth import DepthModel
from .localizer import Counters, Estimate, Localizer

WARMUP_S = 1.0  # estimates before this time after the first one are left out of the error figures


@dataclass
class ReplayResult:
    estimates: list[Estimate]
    counters: Counters
    dims: int
    duration_s: float
    clipped_readings: int
    rss_model: RssModel | None = None
    tdoa_model: object = None
    tdoa_pairs: list = field(default_factory=list)
    tdoa_sigma_s: float | None = None
    depth_sigma_m: float | None = None   # set when depth was fused (3-D)
    acoustic: dict | None = None
    q_m2_per_s: float | None = None      # the process noise the filter ran with
    process: str = "random_walk"
    segments: list = field(default_factory=list)   # per estimate: filter restarts before it
    em_flagged: dict = field(default_factory=dict)  # EM beacon readings flagged, by reason

    def arrays(self):
        t = np.array([e.t_s for e in self.estimates])
        x = np.array([e.x for e in self.estimates])
        P = np.array([e.P for e in self.estimates])
        return t, x, P


def _dims_and_plane(ds: Dataset, dims: int | None):
    dims = dims or ds.dimensions
    if dims == 2 and ds.plane_depth_m is None:
        raise HippolocError("2-D estimation needs estimation.plane_depth_m in the manifest", ds.manifest_path)
    return dims, ds.plane_depth_m


def replay(ds: Dataset, method: str = "ekf", dims: int | None = None, calibration_path=None,
           q_m2_per_s: float | None = None, n_particles: int = 2000, seed: int = 0,
           progress=None, tdoa_settings=None, surface_echo: str = "auto", pace=None,
           on_estimate=None, merge=None, start_near=None, first_beacon_search_s: float | None = None,
           process: str = "random_walk", on_measurement=None) -> ReplayResult:
    """Run every chain the dataset has. ``pace(t_s)`` is called before each measurement (the
    live path plays a dataset at recording speed with it) and ``on_estimate(estimate)`` after
    each estimate (the live path's sinks). ``merge(*sources)`` orders the sources' measurements
    (default: by time; live sources are merged in arrival order, hippoloc.localization.live_inputs).
    ``start_near`` (x, y): roughly where the receiver starts, for telling which beacon sends
    first where the beacon layout alone cannot (chain.find_shift); ``first_beacon_search_s``:
    how long to keep trying to tell it (default: the first 8 cycles only; live, where the
    vehicle may move to where it can be told, longer). ``on_measurement(kind, t_s, info)``: each
    RSS reading ("rss": rss_db, snr_db per beacon) and TDOA ("tdoa": pair, flag, sigma_us) as
    it is used (the live view). ``q_m2_per_s`` defaults to
    0.01 with EM data alone (~0.2 m/s at 5 Hz) and 3e-3 with audio (13 TDOAs a second, each
    precise to millimetres; with 0.01, EM readings between TDOAs pulled a fused estimate to
    12 mm RMSE, with 3e-3 it stays at 6 mm, the TDOAs' own 5 mm)."""
    from ..acoustic.tdoa import TdoaSettings, envelope_from_side_peak

    dims, plane = _dims_and_plane(ds, dims)
    has_em = ds.iq is not None or ds.rss_path is not None
    if q_m2_per_s is None and process == "constant_velocity":
        # m^2/s^3 (docs/replay.md): 0.01 with EM data alone; with audio 0.1: on the
        # pyroomacoustics family (a receiver turning square corners at up to 0.25 m/s) 0.01
        # lagged and restarted at the corners (97, 23, 21 cm RMSE on three members against
        # 1.3, 2.3, 1.7 cm), and the bundled acoustic dataset is the same with either (0.24 cm)
        q_m2_per_s = 0.1 if ds.audio is not None else 0.01
    if q_m2_per_s is None:
        q_m2_per_s = 3e-3 if ds.audio is not None else 0.01
    size = np.asarray(ds.tank.tank.size_m)
    low, high = np.zeros(dims), size[:dims]
    depth_model = DepthModel(ds.depth_sigma_m) if ds.depth_path is not None else None
    n_em = len(ds.tank.em.beacons) if (has_em and ds.tank.em) else 1
    loc = Localizer(dims, low, high, method, q_m2_per_s, n_particles, seed, depth_model,
                    max_components=max(n_em, 1), process=process)
    cal_path = calibration_path or ds.calibration_path
    cal = load_calibration(cal_path) if cal_path else None
    if cal is not None and has_em and ds.recording_gain_db() is not None:
        cal = cal.at_gain(ds.recording_gain_db(), cal_path)
    depth = ds.depth()          # read (and so checked) even when a 2-D replay does not use it
    sources, durations = [], []
    em_flagged: dict = {}          # why the EM extractor flagged beacon readings, counted
    rss_model = None
    if has_em:
        rss_model = RssModel.from_config(ds.tank.em, ds.tank.water, cal, dims=dims, plane_z_m=plane,
                                         calibration_path=cal_path)
        readings, dur = ds.iter_rss(progress if ds.audio is None else None, em_flagged)
        sources.append(((t, 0, "rss", (z, clip, snr)) for t, z, snr, clip in readings))
        durations.append(dur)
    acoustic = None
    tdoa_model, pairs_seen, sigmas = None, set(), []
    if ds.audio is not None:
        from ..acoustic import chain
        from ..acoustic.model import TdoaModel

        settings = tdoa_settings or TdoaSettings()
        c = chain.sound_speed(ds, cal)
        order = chain.schedule_order(ds)
        beacons = np.array([b.position_m for b in ds.tank.acoustic.beacons])
        tdoa_model = TdoaModel(beacons, c, dims, plane, tuple(b.id for b in ds.tank.acoustic.beacons))
        max_cycles = (int(first_beacon_search_s / (ds.tank.acoustic.schedule.slot_s * len(order)))
                      if first_beacon_search_s else None)
        shift = None if ds.audio.first_beacon else chain.find_shift(ds, settings, c, tdoa_model,
                                                                     max_cycles=max_cycles, near=start_near)

        def position_of(t_s):
            if not loc.started:
                return None
            x = loc.estimate(t_s).x
            p = tdoa_model.positions(x)
            if dims == 2 or depth is None:
                return p
            return np.array([p[0], p[1], np.interp(t_s, depth["t_s"], depth["depth_m"])])

        history: list = []   # (t, position) of past estimates, for the slot-period tracker

        def range_of(k: int, t_s: float):
            """Range from the estimated position at t_s to the k-th beacon of the schedule."""
            if len(history) < 2 or t_s < history[0][0]:
                return None
            ts = [h[0] for h in history[-64:]]
            ps = np.array([h[1] for h in history[-64:]])
            p = np.array([np.interp(t_s, ts, ps[:, a]) for a in range(3)])
            return float(np.linalg.norm(p - beacons[order[k]]))

        def velocity():
            """The receiver's velocity over the last second of estimates (least squares)."""
            recent = [h for h in history[-40:] if h[0] >= history[-1][0] - 1.0] if history else []
            if len(recent) < 4:
                return None
            ts = np.array([h[0] for h in recent])
            ps = np.array([h[1] for h in recent])
            A = np.column_stack([np.ones_like(ts), ts - ts[-1]])
            return np.linalg.lstsq(A, ps, rcond=None)[0][1]

        def skew(m):
            """A TDOA compares arrivals one or more slots apart, while the receiver moves: the
            earlier beacon's range is brought forward to the later arrival's time, so that the
            model's single position applies (a correction the thesis does not make)."""
            v = velocity()
            if v is None:
                return 0.0
            p = history[-1][1]
            b = beacons[order[m.i]]
            u = (p - b) / max(np.linalg.norm(p - b), 1e-6)
            dt = (m.slot - m.prev_slot) * extractor.period
            return -float(u @ v) * dt / c     # tau + (R_i(t_i) - R_i(t_j)) / c

        use_echo = surface_echo == "on" or (surface_echo == "auto" and ds.audio.medium == "water")
        echo = (chain.surface_echo(beacons[order], c, position_of)
                if use_echo and settings.mode == "known" else None)
        extractor = chain.make_extractor(ds, settings, c, shift, echo, range_of)
        rec = extractor.rec
        n_slots = int(rec.duration_s / ds.tank.acoustic.schedule.slot_s)

        def tdoas():
            for m in extractor.run():
                if progress:
                    progress(min(m.slot, n_slots), n_slots)
                yield m.t_s, 1, "tdoa", m

        sources.append(tdoas())
        durations.append(lambda: rec.duration_s)
        acoustic = {"extractor": extractor, "order": order, "sound_speed_m_per_s": c}
    if depth is not None and dims == 3 and depth_model is not None:
        sources.append(((float(t), 2, "depth", d) for t, d in zip(depth["t_s"], depth["depth_m"])))

    estimates, clipped, segments = [], 0, []
    from ..estimation.noise_scale import NoiseScale

    tdoa_noise = NoiseScale()
    merged = merge(*sources) if merge is not None else heapq.merge(*sources, key=lambda e: (e[0], e[1]))
    for t_s, _, kind, payload in merged:
        if pace is not None:
            pace(t_s)
        if kind == "depth":
            loc.add_depth(t_s, payload)
            continue
        if kind == "rss":
            z, clip, snr = payload
            clipped += int(clip > 1e-3)
            if on_measurement is not None:
                on_measurement("rss", t_s, {"rss_db": z, "snr_db": snr})
            est = loc.add_rss(t_s, rss_model, z)
        else:
            m = payload
            if on_measurement is not None:
                ids = [ds.tank.acoustic.beacons[acoustic["order"][k]].id for k in (m.i, m.j)]
                on_measurement("tdoa", t_s, {"pair": ids, "flag": m.flag, "sigma_us": float(m.sigma_s) * 1e6})
            if m.flag != "ok":
                loc.counters.readings += 1
                loc.counters.beacon_readings += 1
                loc.counters.missing += 1
                continue
            i, j = acoustic["order"][m.i], acoustic["order"][m.j]
            pairs_seen.add((i, j))
            z = m.tau_s + skew(m)
            sigma = tdoa_noise.sigma(m.sigma_s)
            pair = tdoa_model.pair(i, j, sigma)
            if loc.started:
                now = loc.estimate(t_s)
                H = pair.H(now.x)
                tdoa_noise.observe(float(z - pair.h(now.x)[0]), float((H @ now.P @ H.T).ravel()[0]), m.sigma_s)
            sigmas.append(sigma)
            est = loc.add_tdoa(t_s, pair, z)
        if est is not None:
            estimates.append(est)
            segments.append(loc.counters.restarts)
            if on_estimate is not None:
                on_estimate(est)
            if acoustic is not None:
                history.append((est.t_s, (rss_model or tdoa_model).positions(est.x)))
                if len(history) > 256:
                    del history[:128]
    if acoustic is not None:
        ex = acoustic["extractor"]
        st = ex.stats
        if st.tdoas == 0 or st.slots == st.clipped_slots:
            why = "every slot is clipped" if st.slots and st.slots == st.clipped_slots else "no TDOA could be formed"
            raise HippolocError(f"no usable TDOAs: {why} ({st.slots} slots, {st.silent_slots} silent, "
                                f"{st.clipped_slots} clipped)", ds.audio.path)
        hint = chain.burst_hint(ds, settings, st, ex.burst_match)
        if hint:
            raise HippolocError("no usable TDOAs" + hint, ds.audio.path)
        sched = ds.tank.acoustic.schedule
        # The schedule as found (or as the manifest gave it): slot 0 begins at
        # schedule_start_s on the recording's clock, sent by first_beacon; the slot period is
        # measured in the receiver's clock, so clock_drift_ppm > 0 means the beacons' slots are
        # longer than nominal there (the beacon controller's clock runs slow against the
        # receiver's).
        acoustic = {"slots": st.slots, "slots_silent": st.silent_slots, "slots_clipped": st.clipped_slots,
                    "tdoas": st.tdoas, "tdoas_poor": st.poor, "tdoas_outlier": st.outliers,
                    "schedule_start_s": ex.phase, "schedule_found": ex.blind,
                    "first_beacon": sched.order[ex.shift % len(sched.order)],
                    "slot_period_s": ex.period,
                    "clock_drift_ppm": (ex.period / sched.slot_s - 1) * 1e6,
                    # cycle closures the drift tracker took, and those it refused as a drift
                    # beyond MAX_DRIFT_PPM (biased TDOAs, not a clock)
                    "clock_closures": st.closures, "clock_closures_implausible": st.closures_implausible,
                    "clock_closures_at_bound": st.closures_at_bound,
                    "sound_speed_m_per_s": acoustic["sound_speed_m_per_s"]}
        if ex.burst_match is not None:
            acoustic["burst_match"] = ex.burst_match
        # which direct-path detector ran and why: the correlation's largest side peak against
        # the share from which the envelope runs (acoustic/tdoa.py)
        acoustic["detector"] = (st.detector if not (st.envelope_batches and st.raw_batches)
                                else f"envelope in {st.envelope_batches}, raw in {st.raw_batches} batches")
        if st.side_peak is not None:
            acoustic["detector_side_peak"] = round(st.side_peak, 3)
            acoustic["detector_envelope_from_side_peak"] = round(envelope_from_side_peak(settings), 3)
    if loc.counters.readings == 0:
        src = ds.iq.path if ds.iq else (ds.rss_path or ds.audio.path)
        raise HippolocError("empty recording: no block long enough for one reading", src)
    return ReplayResult(estimates, loc.counters, dims, max(d() for d in durations), clipped,
                        rss_model, tdoa_model, sorted(pairs_seen),
                        float(np.median(sigmas)) if sigmas else None,
                        ds.depth_sigma_m if (depth is not None and dims == 3) else None, acoustic,
                        q_m2_per_s, process, segments, em_flagged)


def check_smoothable(process: str) -> None:
    """The smoother has the random-walk model only: one line otherwise (before a replay)."""
    if process != "random_walk":
        raise HippolocError("--smooth: the smoother has the random-walk process model only; "
                            "drop --process-model constant-velocity")


def smoothed(result: ReplayResult) -> ReplayResult:
    """The replay with its estimates smoothed (estimation/smoother.py; random-walk model)."""
    from dataclasses import replace

    from ..estimation.smoother import rts_random_walk

    check_smoothable(result.process)
    if not result.estimates:
        return result
    t, x, P = result.arrays()
    xs, Ps = rts_random_walk(t, x, P, result.q_m2_per_s, np.asarray(result.segments))
    est = [replace(e, x=xs[k], P=Ps[k]) for k, e in enumerate(result.estimates)]
    return replace(result, estimates=est)


def summarize(result: ReplayResult, truth: dict | None) -> dict:
    """Figures of a replay; against ground truth when present (docs/replay.md)."""
    c = result.counters
    s = {
        "readings": c.readings,
        "readings_used": c.readings_used,
        "readings_used_fraction": c.readings_used / c.readings if c.readings else 0.0,
        "update_rate_hz": c.readings_used / result.duration_s if result.duration_s > 0 else 0.0,
        "beacon_readings": c.beacon_readings,
        "rejected_missing": c.missing,
        "rejected_gated": c.gated,
        "filter_restarts": c.restarts,
        "estimates_clamped": c.clamped,
        "clipped_readings": result.clipped_readings,
    }
    if result.em_flagged:
        # why the EM extractor flagged beacon readings (rejected_missing's reasons)
        s["em_flagged"] = dict(sorted(result.em_flagged.items()))
    if result.acoustic:
        s.update(result.acoustic)
    if truth is None or not result.estimates:
        return s
    t, x, P = result.arrays()
    keep = t >= t[0] + WARMUP_S
    # only where the truth was logged: np.interp would hold its first or last position for
    # every estimate outside (figures against a truth that was not there)
    covered = (t >= truth["t_s"][0]) & (t <= truth["t_s"][-1])
    s["estimates_without_truth"] = int(np.sum(keep & ~covered))
    keep &= covered
    t, x, P = t[keep], x[keep], P[keep]
    if t.size == 0:
        return s
    d = result.dims
    true = np.column_stack([np.interp(t, truth["t_s"], truth[c]) for c in ("x_m", "y_m", "z_m")])[:, :d]
    err = x - true
    dist = np.linalg.norm(err, axis=1)
    # A particle cloud collapsed onto a few particles has a (near) singular covariance: a
    # floor of 1 um^2 keeps the solve defined and the NEES honest (huge, not an exception);
    # a non-finite covariance counts as outside every band.
    finite = np.isfinite(P).all(axis=(1, 2))
    Pf = np.where(finite[:, None, None], P, np.eye(d)) + 1e-12 * np.eye(d)
    nees = np.einsum("ki,ki->k", err, np.linalg.solve(Pf, err[..., None])[..., 0])
    nees[~finite] = np.inf
    fisher = np.zeros((len(t), d, d))
    if result.rss_model is not None:
        fisher += result.rss_model.fisher(true)
    if result.tdoa_model is not None and result.tdoa_pairs:
        # one schedule cycle of TDOAs, at the median noise the extractor reported
        fisher += result.tdoa_model.fisher(true, result.tdoa_pairs, result.tdoa_sigma_s)
    if result.depth_sigma_m is not None:
        fisher[:, 2, 2] += result.depth_sigma_m**-2   # the depth sensor's information on z
    crlb = np.linalg.pinv(fisher)
    s.update({
        "rmse_m": float(np.sqrt(np.mean(dist**2))),
        "median_m": float(np.median(dist)),
        "p95_m": float(np.percentile(dist, 95)),
        "crlb_rms_m": float(np.sqrt(np.mean(np.trace(crlb, axis1=1, axis2=2)))),
        # Share of time the truth is inside the 2-sigma ellipse (Mahalanobis distance <= 2);
        # for a consistent filter that is chi2(dims).cdf(4): 0.865 in 2-D, 0.739 in 3-D.
        "within_2sigma": float(np.mean(nees <= 4.0)),
        "within_2sigma_expected": float(chi2.cdf(4.0, d)),
        "nees_mean": float(np.mean(nees)),
        "dims": d,
    })
    return s
