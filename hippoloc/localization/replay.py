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
from .em_referee import EM_ALONE_Q_M2_PER_S
from .sources import AcousticSource, DepthSource, EmSource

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
    clock_offset: object = None          # fused: the I/Q-audio clock check at the end (ClockOffset)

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
           process: str = "random_walk", on_measurement=None, plane_of=None) -> ReplayResult:
    """Run every chain the dataset has. ``pace(t_s)`` is called before each measurement (the
    live path plays a dataset at recording speed with it) and ``on_estimate(estimate)`` after
    each estimate (the live path's sinks). ``merge(*sources)`` orders the sources' measurements
    (default: by time; live sources are merged in arrival order, hippoloc.localization.live_inputs).
    ``start_near`` (x, y): roughly where the receiver starts, for telling which beacon sends
    first where the beacon layout alone cannot (chain.find_shift); ``first_beacon_search_s``:
    how long to keep trying to tell it (default: the first 8 cycles only; live, where the
    vehicle may move to where it can be told, longer). ``on_measurement(kind, t_s, info)``: each
    RSS reading ("rss": rss_db, snr_db per beacon) and TDOA ("tdoa": pair, flag, sigma_us) as
    it is used (the live view). ``q_m2_per_s``: default_process_noise. ``plane_of(t_s)``: the
    receiver's depth, which a 2-D estimate's models follow (sources.on_plane), or None while it
    is not known (the dataset's plane); live, the autopilot's depth; or a dict of one per
    sensor ({"rss": ..., "tdoa": ...}, a missing or None one keeps the plane). Without it the
    EM model follows the dataset's depth sensor where it has one, and the TDOAs keep the plane.

    The parts: sources (localization/sources.py) make measurements, run_sources fuses them into
    the Localizer in time order, and the callbacks are the consumers."""
    from ..acoustic.tdoa import TdoaSettings

    dims, plane = _dims_and_plane(ds, dims)
    has_em = ds.has_em
    q_m2_per_s = default_process_noise(ds, process) if q_m2_per_s is None else q_m2_per_s
    size = np.asarray(ds.tank.tank.size_m)
    depth_model = DepthModel(ds.depth_sigma_m) if ds.depth_path is not None else None
    n_em = len(ds.tank.em.beacons) if (has_em and ds.tank.em) else 1
    loc = Localizer(dims, np.zeros(dims), size[:dims], method, q_m2_per_s, n_particles, seed, depth_model,
                    max_components=max(n_em, 1), process=process)
    cal_path = calibration_path or ds.calibration_path
    cal = load_calibration(cal_path) if cal_path else None
    if cal is not None and has_em and ds.recording_gain_db() is not None:
        cal = cal.at_gain(ds.recording_gain_db(), cal_path)
    depth = ds.depth()          # read (and so checked) even when a 2-D replay does not use it
    # The EM model follows a recording's depth sensor; the TDOAs only a depth given (live, the
    # autopilot's, filtered by its EKF): a depth file's 1 cm noise is coarser than their
    # precision (a 450 ppm recording's outcome changed on it, tests/test_acoustic_evidence.py),
    # while a plane 0.1 m off biases them as it does the EM readings
    if isinstance(plane_of, dict):            # per sensor (live fused: the TDOAs' alone)
        em_plane_of, tdoa_plane_of = plane_of.get("rss"), plane_of.get("tdoa")
    else:
        em_plane_of = tdoa_plane_of = plane_of
        if plane_of is None and depth is not None and dims == 2:
            em_plane_of = depth_at(depth)
    em = (EmSource(ds, cal, cal_path, dims, plane, progress if ds.audio is None else None, fused=ds.audio is not None,
                   plane_of=em_plane_of)
          if has_em else None)
    acoustic = (AcousticSource(ds, loc, cal, dims, plane, depth, tdoa_settings or TdoaSettings(),
                               surface_echo, start_near, first_beacon_search_s, progress, tdoa_plane_of)
                if ds.audio is not None else None)
    sources = [src for src in (em, acoustic) if src is not None]
    if depth is not None and dims == 3 and depth_model is not None:
        sources.append(DepthSource(depth))
    estimates, segments = run_sources(loc, sources, merge, pace, on_estimate, on_measurement,
                                      feedback=acoustic,
                                      positions=acoustic.positions if acoustic is not None else None)
    acoustic_summary = acoustic.summary() if acoustic is not None else None
    if loc.counters.readings == 0:
        src = ds.iq.path if ds.iq else (ds.rss_path or ds.audio.path)
        raise HippolocError("empty recording: no block long enough for one reading", src)
    sigmas = acoustic.sigmas if acoustic is not None else []
    return ReplayResult(estimates, loc.counters, dims, max(src.duration() for src in (em, acoustic) if src),
                        em.clipped if em else 0, em.model if em else None,
                        acoustic.model if acoustic else None, sorted(acoustic.pairs_seen) if acoustic else [],
                        float(np.median(sigmas)) if sigmas else None,
                        ds.depth_sigma_m if (depth is not None and dims == 3) else None, acoustic_summary,
                        q_m2_per_s, process, segments, em.flagged if em else {},
                        em.clock.result() if em is not None and em.clock is not None else None)


def depth_at(depth: dict):
    """The depth sensor's reading at t_s (linear between samples, held beyond them): a 2-D
    estimate's plane (sources.on_plane)."""
    t, d = np.asarray(depth["t_s"], float), np.asarray(depth["depth_m"], float)
    return lambda t_s: float(np.interp(t_s, t, d))


def default_process_noise(ds: Dataset, process: str) -> float:
    """The filter's process noise where none is given (docs/replay.md). Random walk (m^2/s):
    0.01 with EM data alone (~0.2 m/s at 5 Hz) and 3e-3 with audio (13 TDOAs a second, each
    precise to millimetres; with 0.01, EM readings between TDOAs pulled a fused estimate to 12
    mm RMSE, with 3e-3 it stays at 6 mm, the TDOAs' own 5 mm). Constant velocity (m^2/s^3):
    0.01 with EM data alone; with audio 0.1: on the pyroomacoustics family (a receiver turning
    square corners at up to 0.25 m/s) 0.01 lagged and restarted at the corners (97, 23, 21 cm
    RMSE on three members against 1.3, 2.3, 1.7 cm), and the bundled acoustic dataset is the
    same with either (0.24 cm)."""
    if process == "constant_velocity":
        return 0.1 if ds.audio is not None else 0.01
    return 3e-3 if ds.audio is not None else EM_ALONE_Q_M2_PER_S


# Fused, an estimate is put out for a measurement only when it added at least this share of
# the position's information, or when the last one put out is this old: a reading that adds
# less is fused (it still counts, and takes over where the other sensor stops) but its
# estimate would only be the previous one predicted forward, which a consumer can do itself
# (the control loop extrapolates by the velocity) and which, with the constant-velocity
# model's velocity noise, is worse than the measurement's own (docs/replay.md). 0.2 s: five
# positions a second at least, inside the live failsafe's 0.5 s.
MIN_INFORMATION_SHARE = 0.01
MAX_OUTPUT_GAP_S = 0.2


def run_sources(loc: Localizer, sources: list, merge=None, pace=None, on_estimate=None,
                on_measurement=None, feedback=None, positions=None) -> tuple[list, list]:
    """Fuse the sources' measurements in time order (or as ``merge`` orders them: live, by
    arrival); each estimate goes to ``on_estimate`` and, as a position, to ``feedback`` (the
    acoustic chain's). Returns the estimates and, per estimate, the filter restarts before it."""
    by_kind = {src.kind: src for src in sources}
    streams = [src.measurements for src in sources]
    merged = merge(*streams) if merge is not None else heapq.merge(*streams, key=lambda e: (e[0], e[1]))
    estimates, segments = [], []
    fused = len({"rss", "tdoa"} & set(by_kind)) == 2
    last_out = -np.inf
    for t_s, _, kind, payload in merged:
        if pace is not None:
            pace(t_s)
        est = by_kind[kind].fuse(loc, t_s, payload, on_measurement)
        if est is None:
            continue
        if fused and est.information_share < MIN_INFORMATION_SHARE and est.t_s - last_out < MAX_OUTPUT_GAP_S:
            # fused, and the measurement added next to nothing (an EM reading beside TDOAs):
            # its estimate is the last one's prediction; it is fused but not put out as a
            # position of its own (docs/replay.md)
            loc.counters.uninformative += 1
            continue
        last_out = est.t_s
        estimates.append(est)
        segments.append(loc.counters.restarts)
        if on_estimate is not None:
            on_estimate(est)
        if feedback is not None and (kind == "tdoa" or "acoustic" in loc.excluded):
            # the acoustic chain is fed back the estimates its own TDOAs made: fused, an
            # estimate of the EM readings (centimetres, its velocity their noise) before the
            # TDOAs lead put the closures' range changes and the motion correction off, and the
            # slot-period tracker kept it for seconds (tests/foreign/fused.py anechoic seed 2:
            # seconds 1-10 of 1.1 down to 0.1 cm against acoustic alone's 0.03-0.07); while
            # the acoustic is excluded, the EM-led estimates are what the chain can find the
            # direct paths again by (held at its own wrong last estimate it did not)
            feedback.observe(est.t_s, positions(est.t_s, est.x))
    return estimates, segments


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
        # of the readings offered to the filter: fused, the EM readings held back while the
        # acoustic leads were never offered (a fused run is not "few readings used")
        "readings_used_fraction": (c.readings_used / (c.readings - c.held_back)
                                   if c.readings > c.held_back else 0.0),
        "update_rate_hz": c.readings_used / result.duration_s if result.duration_s > 0 else 0.0,
        "beacon_readings": c.beacon_readings,
        "rejected_missing": c.missing,
        "rejected_gated": c.gated,
        "filter_restarts": c.restarts,
        "estimates_clamped": c.clamped,
        "clipped_readings": result.clipped_readings,
    }
    if c.held_back:
        # fused: EM readings judged (noise, clock, separation) but not fused while the
        # acoustic held the position (em_referee.EmReferee.EM_AIDS_AFTER_S)
        s["em_readings_held_back"] = c.held_back
    if c.uninformative:
        # fused: measurements that added under 1 % of the information, put out as no estimate
        s["fused_without_estimate"] = c.uninformative
    if c.sensor_exclusions:
        # fused: sensors excluded (their solution and the other's apart, their own checks
        # failing) and the measurements held out while they were
        s["sensor_exclusions"] = dict(sorted(c.sensor_exclusions.items()))
        s["measurements_held_out"] = c.held_out
    if c.excluded:
        # the components the innovation gate excluded, by beacon or pair, most first
        s["excluded_by_gate"] = dict(sorted(c.excluded.items(), key=lambda kv: -kv[1]))
    if result.em_flagged:
        # why the EM extractor flagged beacon readings (rejected_missing's reasons)
        s["em_flagged"] = dict(sorted(result.em_flagged.items()))
    if result.acoustic:
        s.update(result.acoustic)
    if result.estimates:
        s.update(integrity_summary(result))
    if truth is None or not result.estimates:
        return s
    t, x, P = result.arrays()
    hpl = np.array([e.hpl_m for e in result.estimates])
    ok = np.array([e.state == "ok" for e in result.estimates])
    keep = t >= t[0] + WARMUP_S
    # only where the truth was logged: np.interp would hold its first or last position for
    # every estimate outside (figures against a truth that was not there)
    covered = (t >= truth["t_s"][0]) & (t <= truth["t_s"][-1])
    s["estimates_without_truth"] = int(np.sum(keep & ~covered))
    keep &= covered
    t, x, P, hpl, ok = t[keep], x[keep], P[keep], hpl[keep], ok[keep]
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
        # the protection level's promise: at most the risk outside it (docs/replay.md)
        "outside_protection": float(np.mean(np.linalg.norm(err[:, :2], axis=1) > hpl)),
        "outside_protection_while_ok": float(np.mean((np.linalg.norm(err[:, :2], axis=1) > hpl) & ok)),
        "dims": d,
    })
    return s


# A run holds its integrity when at most this share of its estimates (after the warm-up) was
# degraded or lost (docs/replay.md): a few seconds of a minute, a corner or a burst of
# reflections, are the sensor's life; a tenth of the run is a run that cannot be trusted.
MAX_DEGRADED = 0.10


def integrity_summary(result: ReplayResult, max_degraded: float = MAX_DEGRADED) -> dict:
    """The integrity figures of a replay: the share of estimates ok / degraded / lost after the
    warm-up, the protection level's median and 95th percentile, when integrity first failed and
    its commonest reason, and the verdict (``integrity``: held / not held)."""
    est = result.estimates
    t = np.array([e.t_s for e in est])
    keep = t >= t[0] + WARMUP_S
    if not keep.any():
        keep[:] = True
    states = np.array([e.state for e in est])[keep]
    hpl = np.array([e.hpl_m for e in est])[keep]
    finite = hpl[np.isfinite(hpl)]
    bad = states != "ok"
    out = {"integrity_risk": est[-1].integrity.risk if est[-1].integrity else None,
           "integrity_ok": float(np.mean(~bad)),
           "integrity_degraded": float(np.mean(states == "degraded")),
           "integrity_lost": float(np.mean(states == "lost")),
           "hpl_median_m": float(np.median(finite)) if finite.size else float("inf"),
           "hpl_p95_m": float(np.percentile(finite, 95)) if finite.size else float("inf")}
    if bad.any():
        kept = [e for e, k in zip(est, keep) if k]
        first = next(e for e in kept if e.state != "ok")
        out["integrity_first_failed_s"] = float(first.t_s)
        reasons: dict = {}
        for e in kept:
            if e.state != "ok":
                count_reasons(reasons, e.integrity)
        out["integrity_reasons"] = dict(sorted(reasons.items(), key=lambda kv: -kv[1]))
    out["integrity"] = "held" if float(np.mean(bad)) <= max_degraded else "not held"
    clock = result.clock_offset
    if clock is not None:
        # fused: the audio's time stamps against the I/Q's, from the whole run
        # (estimation/clock_offset.py); an offset found fails the run whatever share of it
        # was flagged while the evidence built up: it held from the start
        out.update({"clock_offset_s": clock.offset_s, "clock_offset_sigma_s": clock.sigma_s,
                    "clock_offset_found": clock.significant})
        if clock.significant:
            out["integrity"] = "not held"
    return out


def count_reasons(counts: dict, integrity) -> None:
    """Add an estimate's reasons (an Integrity's "; "-joined reason, None: none) to ``counts``
    by kind (reason_kind)."""
    if integrity is None:
        return
    for part in integrity.reason.split("; "):
        kind = reason_kind(part)
        counts[kind] = counts.get(kind, 0) + 1


def reason_kind(reason: str) -> str:
    """A reason without its numbers, for counting (\"acoustic: 68 % of the last 5 s rejected\"
    -> \"acoustic: rejected\")."""
    kinds = (("excluded", "excluded"), ("rejected", "rejected"), ("predicted spread", "innovations beyond their spread"),
             ("a fix from", "disagrees with a fix from the last measurements"),
             ("restarted", "filter restarted"), ("alert limit", "protection level above the alert limit"),
             ("time stamps run", "audio and I/Q clocks disagree"),
             ("beyond one arrival", "scattered beyond one arrival"),
             ("own solution lies", "EM and fused solutions disagree"),
             ("no measurement", "no measurement used"), ("not finite", "covariance not finite"))
    first = reason.split(" ")[0].rstrip(":")
    sensor = first if first in ("em", "acoustic") else ""
    for needle, name in kinds:
        if needle in reason:
            return f"{sensor}: {name}" if sensor else name
    return reason
