"""The acoustic chain of a dataset: speed of sound, burst, schedule labelling and the TDOA
extractor, wired to the localizer for the two pieces of feedback it takes (the surface echo's
geometry, and range changes that keep the slot-period tracker free of the receiver's motion)."""

from __future__ import annotations

import numpy as np

from ..errors import HippolocError
from .bursts import schedule_burst
from .model import TdoaModel
from .simulate import sound_speed_for
from .tdoa import TdoaExtractor, TdoaSettings, drift_implausible

SURFACE_REFLECTION = -0.95
BURST_BAND_HZ = {"thesis": (4e3, 25e3), "wideband": (5e3, 40e3)}


def sound_speed(ds, calibration=None) -> float:
    """The calibrated speed of sound when the calibration has one, else the formula for the
    dataset's medium at the tank's temperature and salinity."""
    c = calibrated_sound_speed(calibration, ds.audio.medium)
    return c if c is not None else sound_speed_for(ds.tank, ds.audio.medium)


def calibrated_sound_speed(calibration, medium: str, path=None) -> float | None:
    """The calibration's speed of sound (None when it has none), checked against ``medium``
    (water, air): every reader of a calibration checks it (`crlb --sensor acoustic` took a
    water calibration's 343 m/s and reported a bound 4x too good, issue 32)."""
    if calibration is None or not getattr(calibration, "sound_speed_m_per_s", None):
        return None
    from ..plausible import check
    from ..tomlcheck import ConfigValueError

    c = float(calibration.sound_speed_m_per_s)
    try:
        check(c, f"sound_speed_{medium}", "acoustic.sound_speed_m_per_s")
    except ConfigValueError as exc:
        raise HippolocError(f"the calibration's {exc} (the medium is {medium})", path) from None
    return c


def schedule_order(ds) -> list[int]:
    ac = ds.tank.acoustic
    ids = [b.id for b in ac.beacons]
    return [ids.index(b) for b in ac.schedule.order]


def make_extractor(ds, settings: TdoaSettings, c: float, shift: int | None = None,
                   echo_model=None, range_of=None) -> TdoaExtractor:
    ac = ds.tank.acoustic
    sched = ac.schedule
    rec = ds.audio.open(ac.channel)
    fs = rec.sample_rate_hz
    order = schedule_order(ds)
    beacons = np.array([b.position_m for b in ac.beacons])[order]   # in schedule order
    learn = sched.burst == "learned" and settings.mode == "known"
    burst = schedule_burst(sched, fs)            # None: learned from the recording by the extractor
    lo, hi = BURST_BAND_HZ.get(sched.burst, (0, fs / 2))
    if shift is None:
        shift = list(sched.order).index(ds.audio.first_beacon) if ds.audio.first_beacon else 0
    return TdoaExtractor(rec, sched.slot_s, sched.burst_duration_s, len(order), beacons, c, settings,
                         burst=burst, schedule_start_s=ds.audio.schedule_start_s, shift=shift,
                         burst_band_hz=(lo, min(hi, 0.4 * fs)), echo_model=echo_model,
                         range_of=range_of, learn_burst=learn)


# Each TDOA's squared residual in a schedule fit is capped at this many sigmas squared: in a
# reverberant room the first cycles, before any tracking gate, hold reflections metres off
# (pyroomacoustics walls 0.95, seed 5: a median residual of 40 sigma), and a plain least-squares
# cost then placed every assignment's position among them (all four about 0.9 m from the
# start; the half-cycle-off one was taken and the run went 1.6 m wrong with every check
# passing). Capped, the direct paths decide the position (as the EKF's robust start, 2-3);
# the assignments are then compared on the plain cost, so that reflections make them tie
# (and ``near`` decide) rather than make one of them look right.
SCHEDULE_FIT_ROBUST_SIGMAS = 3.0
# find_shift's ``near`` decides only where every other candidate position is this many times
# as far from it as the nearest
NEAR_RATIO = 2.0


def find_shift(ds, settings: TdoaSettings, c: float, model: TdoaModel, cycles: int = 8,
               max_cycles: int | None = None, near=None) -> int:
    """Which beacon sent in slot 0, when the manifest does not say: the assignment of the
    schedule under which the TDOAs of ``cycles`` schedule cycles fit one position best (a
    robust fit: SCHEDULE_FIT_ROBUST_SIGMAS).

    Where two assignments fit about equally well from where the receiver is, the next
    ``cycles`` are tried, up to ``max_cycles`` (default: only the first ``cycles``; live, the
    vehicle may move to where the assignments differ). A layout symmetric under a half-turn
    (the rectangle) is ambiguous everywhere: the half-cycle shift fits the mirrored position
    equally well. Then ``near`` (where the receiver roughly starts, x and y) picks the
    assignment whose position is nearest to it, but only where that is beyond doubt: every
    other candidate at least NEAR_RATIO times as far. Near the tank's centre the candidates
    crowd together (the mirrored position of a start 0.2 m from the centre is 0.4 m from it),
    and a start given to 0.4 m then cannot tell them apart: a clear error, not a coin toss.
    With the ratio 2, a wrong pick needs the start given off by more than two thirds of the
    distance between the candidates."""
    from ..localization.localizer import grid_initial_guess

    order = schedule_order(ds)
    n = len(order)
    max_cycles = max_cycles or cycles
    size = np.asarray(ds.tank.tank.size_m)
    low, high = np.zeros(model.dims), size[: model.dims]
    cap = SCHEDULE_FIT_ROBUST_SIGMAS
    undecided = []                 # why near did not decide, per chunk (for the error)

    def decide(raw, t_mid):
        """The shift, or None when two assignments fit about equally well."""
        costs, xs = [], []
        for s in range(n):
            pairs = [(model.pair(order[(m.prev_slot + s) % n], order[(m.slot + s) % n],
                                 max(m.sigma_s, 2e-5)), np.array([m.tau_s])) for m in raw]
            x = grid_initial_guess(pairs, low, high, step_m=0.05, robust=cap)
            xs.append(x)
            # the comparison is not capped: an assignment that leaves TDOAs far off has not
            # fitted them (capped, a rotated one fitted the simulated tank as well as the true)
            costs.append(sum(float(np.sum(((z - p.h(x)) / p.sigma_s) ** 2)) for p, z in pairs))
        ranked = np.argsort(costs)
        # e.g. a rectangle of beacons: shifting the schedule by half a cycle is the same as
        # mirroring the receiver through the centre, and both fit
        tied = [int(k) for k in ranked if costs[k] < 2.0 * costs[ranked[0]] + len(raw)]
        if len(tied) == 1:
            return tied[0]
        if near is not None:
            d = {k: float(np.linalg.norm(xs[k][:2] - np.asarray(near, float)[:2])) for k in tied}
            best = min(tied, key=d.get)
            other = min(d[k] for k in tied if k != best)
            if other >= NEAR_RATIO * d[best]:
                return best
            undecided.append((t_mid, d[best], other))
        return None

    ex = make_extractor(ds, settings, c, shift=0)
    slot_s = ds.tank.acoustic.schedule.slot_s      # a slot index times it: the time into the schedule
    raw, chunk_end, too_few = [], cycles * n, True
    for m in ex.run():
        if m.slot >= chunk_end:
            if len(raw) >= 2 * n:
                too_few = False
                shift = decide(raw, (chunk_end - cycles * n / 2) * slot_s)
                if shift is not None:
                    return shift
            raw, chunk_end = [], chunk_end + cycles * n
            if chunk_end > max_cycles * n:
                break
        if m.flag == "ok":
            raw.append(m)
    else:                           # the recording ended inside a chunk: decide on what there is
        if len(raw) >= 2 * n:
            too_few = False
            shift = decide(raw, (chunk_end - cycles * n / 2) * slot_s)
            if shift is not None:
                return shift
    if too_few:
        st = ex.stats
        good = st.tdoas - st.poor - st.outliers
        # the stage that failed is the arrivals: say what it saw, and only then what to give
        raise HippolocError(f"too few good TDOAs in the first {max_cycles} schedule cycles to tell "
                            f"which beacon sends first ({good} of {st.tdoas} good)"
                            + (burst_hint(ds, settings, st, ex.burst_match) or
                               " (a wrong schedule, or a recording without the bursts?)")
                            + "; or give audio.first_beacon in the manifest"
                            + ("" if near is not None else " or --start-near X Y"), ds.audio.path)
    if near is not None and undecided:
        t_mid, d_best, d_other = undecided[0]
        raise HippolocError(
            "cannot tell from the recording which beacon sends first: the start position given "
            f"does not decide it (in the first {2 * t_mid:.1f} s the nearest assignment puts the "
            f"receiver {d_best:.2f} m from it, the next {d_other:.2f} m; a layout looks alike "
            "from near its centre); give audio.first_beacon in the manifest, or a start "
            "position measured more closely", ds.audio.path)
    raise HippolocError("cannot tell from the recording which beacon sends first (the beacon "
                        "layout looks the same from the receiver under another assignment); "
                        "give audio.first_beacon in the manifest"
                        + ("" if near is not None else ", or where the receiver starts with --start-near X Y"),
                        ds.audio.path)


def burst_hint(ds, settings: TdoaSettings, stats, match: float | None = None) -> str:
    """What to add to an error when the known-burst mode found (almost) nothing, by what the
    recording shows: ``match`` (bursts.burst_match on its first seconds) says whether the
    configured burst is in it at all. Where it stands out, the burst is the beacons' and the
    arrivals are what failed; where it does not, the burst is probably not the one sent."""
    from .bursts import BURST_MATCH_MIN

    if settings.mode != "known" or stats.tdoas == 0 or stats.poor < 0.8 * stats.tdoas:
        return ""
    if drift_implausible(stats.closures, stats.closures_implausible, stats.closures_at_bound):
        from .tdoa import MAX_DRIFT_PPM

        return (f" ({stats.poor} of {stats.tdoas} TDOAs too poor while the clock-drift tracker sat at "
                f"its +-{MAX_DRIFT_PPM:g} ppm bound: the slots drift faster than crystals do, or "
                "the TDOAs are biased by the geometry; check acoustic.schedule.slot_s, the sample "
                "rate and the acoustic.beacons' positions in the tank file)")
    sched = ds.tank.acoustic.schedule
    what = (f"burst_file {sched.burst_file.name}" if sched.burst_file is not None
            else f"the '{sched.burst}' design with burst_seed {sched.burst_seed}")
    poor = f"{stats.poor} of {stats.tdoas} TDOAs too poor"
    if match is not None and np.isfinite(match) and match >= BURST_MATCH_MIN:
        return (f" ({poor} in the arrival stage, though the configured burst, {what}, is in the "
                f"recording: match {match:.2f}, at least {BURST_MATCH_MIN}; its arrivals are "
                "smeared (a reverberant room, an echo not modelled): try --surface-echo off, "
                "or --tdoa-mode xcorr)")
    seen = f"match {match:.2f}, below {BURST_MATCH_MIN}" if match is not None and np.isfinite(match) else "not checked"
    return (f" ({poor}: the configured burst, {what}, does not stand out of the recording "
            f"({seen}); give the beacons' own burst as acoustic.schedule.burst_file, or use "
            "--tdoa-mode xcorr)")


def surface_echo(beacons_m: np.ndarray, c: float, position_of):
    """Echo model for the known-burst mode: for the beacon of a slot and a time, the extra
    delay and the relative gain of the path reflected at the water surface (z = 0), from
    ``position_of(t)`` (the current estimate, with z from the depth sensor or the plane)."""

    def echo(beacon: int, t_s: float):
        p = position_of(t_s)
        if p is None:
            return 0.0, 0.0
        b = beacons_m[beacon]
        direct = np.linalg.norm(p - b)
        image = np.linalg.norm(p - b * [1, 1, -1])
        # the template is direct + R_s * echo; _arrival subtracts gain times the echo term
        return (image - direct) / c, -SURFACE_REFLECTION * direct / image

    return echo
