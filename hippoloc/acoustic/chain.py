"""The acoustic chain of a dataset: speed of sound, burst, schedule labelling and the TDOA
extractor, wired to the localizer for the two pieces of feedback it takes (the surface echo's
geometry, and range changes that keep the slot-period tracker free of the receiver's motion)."""

from __future__ import annotations

import numpy as np

from ..errors import HippolocError
from .bursts import make_burst
from .model import TdoaModel
from .simulate import sound_speed_for
from .tdoa import TdoaExtractor, TdoaSettings

SURFACE_REFLECTION = -0.95
BURST_BAND_HZ = {"thesis": (4e3, 25e3), "wideband": (5e3, 40e3)}


def sound_speed(ds, calibration=None) -> float:
    """The calibrated speed of sound when the calibration has one, else the formula for the
    dataset's medium at the tank's temperature and salinity."""
    if calibration is not None and getattr(calibration, "sound_speed_m_per_s", None):
        return float(calibration.sound_speed_m_per_s)
    return sound_speed_for(ds.tank, ds.audio.medium)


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
    burst = make_burst(sched.burst, fs, sched.burst_duration_s, sched.burst_seed)
    lo, hi = BURST_BAND_HZ.get(sched.burst, (0, fs / 2))
    if shift is None:
        shift = list(sched.order).index(ds.audio.first_beacon) if ds.audio.first_beacon else 0
    return TdoaExtractor(rec, sched.slot_s, sched.burst_duration_s, len(order), beacons, c, settings,
                         burst=burst, schedule_start_s=ds.audio.schedule_start_s, shift=shift,
                         burst_band_hz=(lo, min(hi, 0.4 * fs)), echo_model=echo_model,
                         range_of=range_of)


def find_shift(ds, settings: TdoaSettings, c: float, model: TdoaModel, cycles: int = 8) -> int:
    """Which beacon sent in slot 0, when the manifest does not say: the assignment of the
    schedule under which the first TDOAs fit one position best."""
    from ..pipeline import grid_initial_guess

    order = schedule_order(ds)
    ex = make_extractor(ds, settings, c, shift=0)
    raw = []
    for m in ex.run():
        if m.flag == "ok":
            raw.append(m)
        if m.slot >= cycles * len(order):
            break
    if len(raw) < 2 * len(order):
        raise HippolocError("too few good TDOAs at the start of the recording to tell which "
                            "beacon sends first; give audio.first_beacon in the manifest", ds.audio.path)
    size = np.asarray(ds.tank.tank.size_m)
    low, high = np.zeros(model.dims), size[: model.dims]
    costs = []
    for s in range(len(order)):
        pairs = [(model.pair(order[(m.prev_slot + s) % len(order)], order[(m.slot + s) % len(order)],
                             max(m.sigma_s, 2e-5)), np.array([m.tau_s])) for m in raw]
        x = grid_initial_guess(pairs, low, high, step_m=0.05)
        costs.append(sum(float(np.sum(((z - p.h(x)) / p.sigma_s) ** 2)) for p, z in pairs))
    ranked = np.argsort(costs)
    if costs[ranked[1]] < 2.0 * costs[ranked[0]] + len(raw):
        # e.g. a rectangle of beacons with the receiver near its centre: shifting the schedule
        # by half a cycle is the same as mirroring the receiver, and both fit
        raise HippolocError("cannot tell from the recording which beacon sends first (the beacon "
                            "layout looks the same from the receiver under another assignment); "
                            "give audio.first_beacon in the manifest", ds.audio.path)
    return int(ranked[0])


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
