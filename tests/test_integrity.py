"""Integrity: the protection level and state of each estimate, and a run's verdict (issue 30).

The monitor's thresholds are each tested with data on both sides; the replay's verdict on
recordings made by pyroomacoustics (tests/foreign/room.py), which shares no signal code with
hippoloc: two that hold (walls 0.95, seeds 1 and 2) and one that goes wrong (seed 1 with a beacon
0.3 m off in the tank file).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from hippoloc.estimation.integrity import (IntegrityMonitor, lambda_bound, protection_factor)


def _feed(mon, rng, seconds=5.0, rate_hz=13.0, scale=1.0, refused_share=0.0, sensor="acoustic"):
    """Normalized innovations nu^2/S of a filter whose innovations are ``scale`` times their
    predicted spread; a share of components refused by the extractor."""
    t = 0.0
    while t < seconds:
        if rng.random() < refused_share:
            mon.observe_refused(t, sensor)
        else:
            mon.observe(t, sensor, [scale ** 2 * rng.chisquare(1)], [True])
        t += 1 / rate_hz
    return t


def test_protection_factor_is_the_2d_gaussian_radius():
    k = protection_factor(1e-3)
    assert k == pytest.approx(3.717, abs=1e-3)
    # a 2-D Gaussian error of unit sigma leaves the circle of radius k with probability 1e-3
    e = np.random.default_rng(0).standard_normal((400_000, 2))
    assert np.mean(np.linalg.norm(e, axis=1) > k) == pytest.approx(1e-3, rel=0.15)


def test_consistent_innovations_are_ok_and_the_level_is_k_sigma():
    mon = IntegrityMonitor()
    t = _feed(mon, np.random.default_rng(1))
    P = np.diag([0.02 ** 2, 0.01 ** 2])
    it = mon.assess(t, P)
    assert it.state == "ok" and it.reason == ""
    # the median of 65 consistent samples lies near 1; the level at most its sampling above k sigma
    assert 0.02 * protection_factor(1e-3) <= it.hpl_m <= 0.02 * protection_factor(1e-3) * np.sqrt(lambda_bound(65))


def test_innovations_three_times_their_spread_degrade_and_widen_the_level():
    mon = IntegrityMonitor()
    t = _feed(mon, np.random.default_rng(2), scale=3.0)
    it = mon.assess(t, np.eye(2) * 1e-4)
    assert it.state == "degraded"
    assert "acoustic innovations" in it.reason and "predicted spread" in it.reason
    assert it.hpl_m > 2.5 * 0.01 * protection_factor(1e-3)


def test_lambda_bound_holds_its_false_alarm_rate():
    """Windows of consistent samples exceed the bound at about its alpha (1e-3): of 2000
    windows of 60, at most a handful (the normal approximation of the median's order
    statistic); windows of samples 1.6x their spread exceed it most of the time."""
    rng = np.random.default_rng(3)
    n = 60
    med = np.median(rng.chisquare(1, (2000, n)), axis=1) / 0.4549364
    assert np.sum(med > lambda_bound(n)) <= 8
    wide = np.median(1.6 ** 2 * rng.chisquare(1, (2000, n)), axis=1) / 0.4549364
    assert np.mean(wide > lambda_bound(n)) > 0.5


@pytest.mark.parametrize("share, state", [(0.35, "ok"), (0.65, "degraded")])
def test_rejected_share_on_both_sides_of_half(share, state):
    mon = IntegrityMonitor()
    t = _feed(mon, np.random.default_rng(4), refused_share=share)
    it = mon.assess(t, np.eye(2) * 1e-4)
    assert it.state == state
    assert ("rejected" in it.reason) == (state == "degraded")


def test_no_measurement_used_for_a_while_is_lost_with_no_level():
    mon = IntegrityMonitor(lost_after_s=2.0)
    assert mon.assess(0.0, np.eye(2)).state == "lost"          # nothing yet
    t = _feed(mon, np.random.default_rng(5))
    assert mon.assess(t + 1.9, np.eye(2) * 1e-4).state == "ok"
    it = mon.assess(t + 2.1, np.eye(2) * 1e-4)
    assert it.state == "lost" and it.hpl_m == np.inf and "no measurement used for 2." in it.reason


@pytest.mark.parametrize("limit, state", [(0.05, "ok"), (0.03, "degraded")])
def test_alert_limit_on_both_sides(limit, state):
    mon = IntegrityMonitor(alert_limit_m=limit)
    t = _feed(mon, np.random.default_rng(6))
    it = mon.assess(t, np.eye(2) * 0.01 ** 2)       # k sigma = 3.7 cm
    assert it.state == state


def test_a_separated_fix_widens_the_level_to_cover_it():
    mon = IntegrityMonitor()
    t = _feed(mon, np.random.default_rng(7))
    mon.separation(t, 0.8, 0.02)
    it = mon.assess(t, np.eye(2) * 1e-4)
    assert it.state == "degraded" and "0.80 m from the filter" in it.reason
    assert it.hpl_m >= 0.8 + protection_factor(1e-3) * 0.02
    mon.separation(t + 1, 0.0, 0.02)                # the next check agrees
    assert mon.assess(t + 1, np.eye(2) * 1e-4).state == "ok"


def test_a_restart_degrades_for_one_window():
    mon = IntegrityMonitor(window_s=5.0)
    t = _feed(mon, np.random.default_rng(8), seconds=10.0)
    mon.restarted(t - 4.0)
    assert "restarted" in mon.assess(t, np.eye(2) * 1e-4).reason
    mon.observe(t + 1.5, "acoustic", [0.3], [True])
    assert mon.assess(t + 1.5, np.eye(2) * 1e-4).state == "ok"


class LinearSensor:
    """A 2-D linear position sensor of 2 cm noise, independent of hippoloc's sensor models."""
    sensor = "linear"
    dims = 2

    def linearize(self, x):
        return np.asarray(x, float)[:2].copy(), np.eye(2), np.array([0.02, 0.02])

    def h(self, X):
        return np.asarray(X)[..., :2]

    def sigma(self, X):
        return np.full(np.shape(X)[:-1] + (2,), 0.02)


def test_consistent_filter_stays_inside_its_level():
    """A small seeded version of the coverage study: a random-walk EKF on a 2-D linear
    position sensor (independent of hippoloc's sensor models), the truth drawn from the same
    random walk: the share of estimates outside their protection level stays at the risk's
    order (1e-3 of 3000, a few), and every estimate is ok."""
    from hippoloc.localization.localizer import Localizer

    rng = np.random.default_rng(9)
    q, dt = 1e-3, 0.1
    loc = Localizer(2, np.zeros(2), np.full(2, 10.0), q_m2_per_s=q)
    p = np.array([5.0, 5.0])
    model = LinearSensor()
    out, states = 0, []
    for k in range(3000):
        p = p + np.sqrt(q * dt) * rng.standard_normal(2)
        z = p + 0.02 * rng.standard_normal(2)
        e = loc.update(k * dt, model, z, start_set=lambda z=z: [(model, z)])
        if k > 20:
            out += np.linalg.norm(e.x - p) > e.hpl_m
            states.append(e.state)
    assert out <= 10                                    # 3 expected at 1e-3 of 2980
    assert states.count("ok") >= 0.99 * len(states)


# -- the verdict of a replay, on pyroomacoustics recordings ----------------------------------

def _thesis_room(path, seed: int, seconds: float = 12.0):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from foreign.acoustic import sinusoid_burst
    from foreign.room import Room, make_room_recording

    room = Room(size_m=(4.0, 3.0, 1.5), walls=0.95, surface=-0.95)
    burst = sinusoid_burst(117000, 0.075, np.random.default_rng(seed))
    make_room_recording(path, room, burst, duration_s=seconds, snr_db=20, drift_ppm=20, speed=0.1, seed=seed)
    return path


@pytest.fixture(scope="module")
def harsh_rooms(tmp_path_factory):
    """The thesis design at walls 0.95 on pyroomacoustics, seeds 1 and 2 (seed 2's tracking gate
    sits on a reflection for beacons whose direct path comes earlier: it went 82 cm off before
    the extractor took a steady earlier path), and seed 1 with a tank file whose beacon A2 is
    0.3 m from where the recording has it (a user's measuring error): that one goes wrong."""
    import shutil

    root = tmp_path_factory.mktemp("rooms")
    rooms = {seed: _thesis_room(root / f"seed{seed}", seed=seed) for seed in (1, 2)}
    moved = root / "moved"
    shutil.copytree(rooms[1], moved)
    tank = (moved / "tank.toml").read_text()
    assert "position_m = [3.52, 0.36, 0.45]" in tank
    (moved / "tank.toml").write_text(tank.replace("position_m = [3.52, 0.36, 0.45]", "position_m = [3.82, 0.36, 0.45]"))
    rooms["moved"] = moved
    return rooms


@pytest.fixture(scope="module")
def mirrored_start_room(tmp_path_factory):
    """Walls 0.95, seed 5, the first 4 s: the first eight cycles (before any tracking gate)
    hold reflections metres off for every assignment of the schedule."""
    sys.path.insert(0, str(Path(__file__).parent))
    from foreign.acoustic import sinusoid_burst
    from foreign.room import Room, make_room_recording

    path = tmp_path_factory.mktemp("mirror") / "seed5"
    room = Room(size_m=(4.0, 3.0, 1.5), walls=0.95, surface=-0.95)
    burst = sinusoid_burst(117000, 0.075, np.random.default_rng(5))
    make_room_recording(path, room, burst, duration_s=4.0, snr_db=20, drift_ppm=20, speed=0.1, seed=5)
    return path


@pytest.mark.parametrize("near, decides", [((1.2, 0.9), True), ((2.0, 1.5), False)])
def test_the_schedule_fit_ignores_reflections_and_the_start_decides_only_beyond_doubt(mirrored_start_room, near, decides):
    """Seed 5 went 1.6 m wrong with every check passing: a plain least-squares fit put all four
    assignments' positions among the reflections (about 0.9 m from the start) and the nearest
    was the half-turn's. Fitted robustly, the right one lies at the start (1.2, 0.9) and the
    mirrored one 1.5 m away; from the tank's centre (2.0, 1.5) the two are equally far, and
    that is one clear error naming what to give, never --start-near, which it had."""
    from hippoloc.dataset import load_dataset
    from hippoloc.errors import HippolocError
    from hippoloc.localization.replay import replay, summarize

    ds = load_dataset(mirrored_start_room)
    assert ds.audio.first_beacon is None
    if decides:
        s = summarize(replay(ds, start_near=near), ds.truth())
        assert s["median_m"] < 0.01 and s["rmse_m"] < 0.05, s      # mirrored: 1.6 m
        return
    with pytest.raises(HippolocError, match="the start position given does not decide it") as e:
        replay(ds, start_near=near)
    assert "--start-near" not in str(e.value) and "audio.first_beacon" in str(e.value)


def test_replay_that_goes_wrong_exits_3_with_one_line_and_writes_its_states(harsh_rooms, tmp_path, capsys):
    from hippoloc.cli import main

    d = harsh_rooms["moved"]
    out = tmp_path / "est.csv"
    code = main(["replay", str(d), "--start-near", "1.2", "0.9", "--out", str(out), "--no-progress",
                 "--summary-json", str(tmp_path / "s.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3
    line = [ln for ln in err if "integrity not held" in ln]
    assert len(line) == 1
    assert "first at" in line[0] and "protection level" in line[0] and "--method pf" in line[0]
    import json

    s = json.loads((tmp_path / "s.json").read_text())
    assert s["rmse_m"] > 0.1 and s["integrity"] == "not held" and s["integrity_ok"] < 0.9
    rows = out.read_text().splitlines()
    assert rows[0].endswith(",hpl_m,integrity")
    assert "degraded" in {r.rsplit(",", 1)[1] for r in rows[1:]}


@pytest.mark.parametrize("seed", [1, 2])
def test_replay_that_holds_exits_0(harsh_rooms, tmp_path, capsys, seed):
    from hippoloc.cli import main

    d = harsh_rooms[seed]
    code = main(["replay", str(d), "--start-near", "1.2", "0.9", "--no-progress",
                 "--summary-json", str(tmp_path / "s.json")])
    import json

    s = json.loads((tmp_path / "s.json").read_text())
    assert code == 0 and s["integrity"] == "held", capsys.readouterr().err
    assert s["outside_protection_while_ok"] <= 0.01
    # the drift from the emission times (acoustic/drift.py): 20.05 on both 12 s, a true 20
    assert s["clock_drift_from"] == "emissions" and abs(s["clock_drift_ppm"] - 20.0) < 0.2, s
    if seed == 1:
        assert s["rmse_m"] < 0.02
    else:
        # the first second's transient (flagged: no ok estimate outside its level) weighs on
        # 12 s (RMSE 7.7 cm; 3.2 cm on 60 s): the median is the direct path's
        assert s["median_m"] < 0.01 and s["arrivals_before_gate"] > 0


@pytest.mark.parametrize("seed, code", [("moved", 3), (1, 0)])
def test_localize_from_a_dataset_gives_the_same_verdict(harsh_rooms, tmp_path, capsys, seed, code):
    """`localize --source` writes every estimate (with its state) and then exits 3 with
    replay's one line when integrity did not hold, 0 when it held."""
    from hippoloc.cli import main

    out = tmp_path / "est.csv"
    got = main(["localize", "--source", str(harsh_rooms[seed]), "--start-near", "1.2", "0.9",
                "--process-model", "constant-velocity", "--out", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if "integrity not held" in ln]
    assert got == code and len(err) == (code == 3)
    assert len(out.read_text().splitlines()) > 50


def test_the_gate_names_what_it_excludes():
    """A beacon whose readings are 12 dB off (a reflector beside it, a wrong calibration) is
    excluded by the gate and counted under its name; the others are not (bundled tank and
    calibration, readings from its own model plus 1 dB noise)."""
    from pathlib import Path

    from hippoloc.calibration.file import load_calibration
    from hippoloc.config import load_tank_config
    from hippoloc.em.model import RssModel
    from hippoloc.localization.localizer import EMLocalizer

    root = Path(__file__).resolve().parents[1] / "datasets" / "em-rectangle-inside"
    cfg = load_tank_config(root / "tank.toml")
    model = RssModel.from_config(cfg.em, cfg.water, load_calibration(root / "true-model.toml"), dims=2,
                                 plane_z_m=cfg.em.positions[0][2])
    size = np.asarray(cfg.tank.size_m)
    loc = EMLocalizer(model, np.zeros(2), size[:2])
    rng = np.random.default_rng(1)
    p = 0.5 * size[:2]
    for k in range(400):
        z = model.h(p) + rng.standard_normal(model.n_beacons)
        z[2] += 12.0
        loc.add_rss(0.05 * k, z)
    ex = loc.counters.excluded
    bad = model.component_ids[2]
    assert ex.get(bad, 0) > 0.5 * 400, ex
    assert all(n < 0.05 * 400 for name, n in ex.items() if name != bad), ex


@pytest.mark.parametrize("refused_share,covered", [(0.0, False), (0.05, True)])
def test_the_level_covers_an_undetected_component_where_components_go_wrong(refused_share, covered):
    """RAIM's protection against the fault it cannot detect, where faults happen: with a share
    of the window's components refused (FAULTY_SHARE: 1 %) the level covers the largest move a
    component wrong by less than the gate could have made; with none refused (an anechoic
    tank) the level is the covariance's."""
    mon = IntegrityMonitor()
    rng = np.random.default_rng(11)
    t = _feed(mon, rng, seconds=5.0, refused_share=refused_share)
    P = np.eye(2) * 1e-4                                   # sigma 1 cm
    plain = mon.assess(t, P).hpl_m
    mon.undetected_shift(t, 0.05)                           # a 5 cm move could have passed
    hpl = mon.assess(t, P).hpl_m
    if covered:
        assert hpl >= 0.05 + protection_factor(1e-3) * 0.01
    else:
        assert hpl == pytest.approx(plain)


def test_an_estimates_level_covers_its_own_update_being_wrong(consistent_monitor):
    """Solution separation against the solution without the estimate's own measurement (the
    prediction): the estimate the update made has a level of at least its move plus k times
    the prediction's sigma; an estimate at another time keeps the covariance's level."""
    mon = consistent_monitor
    t = 3.9
    P = np.eye(2) * 1e-4                                   # sigma 1 cm after the update
    plain = mon.assess(t, P).hpl_m
    mon.last_update(t, 0.03, 0.015)                         # moved 3 cm from a 1.5 cm prediction
    assert mon.assess(t, P).hpl_m == pytest.approx(0.03 + protection_factor(1e-3) * 0.015)
    assert mon.assess(t + 0.05, P).hpl_m == pytest.approx(plain)   # not that update's estimate
    mon.last_update(t, 0.0001, 0.0101)                      # a small move from a tight prediction
    assert mon.assess(t, P).hpl_m == pytest.approx(max(plain, 0.0001 + protection_factor(1e-3) * 0.0101))


def test_a_reflection_that_passes_the_gate_is_inside_the_level():
    """The fault no gate sees: a 2-D position filter (5 mm readings), one reading 4 cm off
    that its wide gate (a loose prediction) lets through; the estimate it makes is outside
    the covariance's level, inside the level with its own update's cover."""
    from hippoloc.localization.localizer import Localizer

    sys.path.insert(0, str(Path(__file__).parent))
    from position_sensor import PositionSensor

    class Sensor(PositionSensor):
        sensor = "acoustic"

    loc = Localizer(2, np.zeros(2), np.full(2, 4.0), q_m2_per_s=0.1, process="constant_velocity")
    rng = np.random.default_rng(5)
    truth = np.array([1.0, 1.0])
    for k in range(60):
        z = truth + 0.005 * rng.standard_normal(2)
        est = loc.update(0.1 * k, Sensor(), z, start_set=lambda z=z: [(Sensor(), z)])
    assert est.state == "ok" and np.linalg.norm(est.x - truth) < est.hpl_m
    est = loc.update(6.0, Sensor(), truth + np.array([0.04, 0.0]))
    err = np.linalg.norm(est.x - truth)
    k = protection_factor(1e-3)
    assert loc.counters.gated == 0 and err > k * np.sqrt(np.linalg.eigvalsh(est.P)[-1])   # passed, outside k sigma
    assert err < est.hpl_m


@pytest.mark.parametrize("refused_share,scale,doubted", [(0.0, 1.0, False), (0.05, 1.0, True), (0.0, 3.0, True)])
def test_a_sensor_is_in_doubt_by_its_own_data(refused_share, scale, doubted):
    """What decides which of two disagreeing sensors to exclude: a consistent window with
    nothing refused leaves the sensor above doubt; a share refused at FAULTY_SHARE or more
    (components that go wrong), or innovations beyond their spread, put it in doubt."""
    mon = IntegrityMonitor()
    t = _feed(mon, np.random.default_rng(12), refused_share=refused_share, scale=scale)
    why = mon.in_doubt("acoustic", t)
    assert (why is not None) == doubted, why
    assert mon.in_doubt("em", t) is None                   # a sensor it has not seen


def test_an_excluded_sensor_degrades_every_estimate_until_readmitted(consistent_monitor):
    mon = consistent_monitor
    P = np.eye(2) * 1e-4
    assert mon.assess(3.9, P).state == "ok"
    mon.excluded("acoustic", 3.9, "its solution lies 0.40 m from the EM readings'")
    mon.observe(3.95, "em", [0.4], [True])
    a = mon.assess(3.95, P)
    assert a.state == "degraded" and a.reason.startswith("acoustic excluded")
    mon.excluded("acoustic", 4.0, None)
    assert "excluded" not in mon.assess(4.0, P).reason


# -- TDOAs scattered beyond one arrival (acoustic/resolution.py) -----------------------------

def test_one_arrival_scatter_is_half_a_carrier_wavelength_plus_the_motion():
    from hippoloc.acoustic.resolution import motion_scatter_m, one_arrival_scatter_m, resolved

    c, f = 1482.0, 11760.0                               # the thesis burst's carrier
    half = 0.5 * c / f
    assert one_arrival_scatter_m(f, c) == pytest.approx(0.063, abs=1e-3)
    still = one_arrival_scatter_m(f, c, motion_scatter_m(0.0, 1.0, 1.0, 2.4))
    assert resolved(0.9 * half / c, c, still)
    assert not resolved(1.1 * half / c, c, still)
    assert not resolved(float("nan"), c, still)
    # a parabola of the motion's curvature about its line: the robust scatter the extractor
    # computes (1.4826 x the median absolute residual, small-sample corrected) of a densely
    # sampled one against the formula
    speed, ri, rj, span = 0.3, 0.5, 0.8, 2.4
    a = speed ** 2 * (1 / ri + 1 / rj)
    t = np.linspace(-span / 2, span / 2, 2001)
    y = 0.5 * a * t ** 2
    res = y - np.polyval(np.polyfit(t, y, 1), t)
    robust = 1.4826 * np.median(np.abs(res)) * np.sqrt(9 / 7)
    assert motion_scatter_m(speed, ri, rj, span) == pytest.approx(robust, rel=0.05)
    # the allowance makes a moving receiver's scatter one arrival's, not a still one's
    sigma = (half + 0.5 * motion_scatter_m(speed, ri, rj, span)) / c
    moving = one_arrival_scatter_m(f, c, motion_scatter_m(speed, ri, rj, span))
    assert resolved(sigma, c, moving) and not resolved(sigma, c, still)


@pytest.mark.parametrize("unresolved_share,state", [(0.4, "ok"), (0.6, "degraded")])
def test_a_window_scattered_beyond_one_arrival_on_both_sides_of_half(consistent_monitor, unresolved_share, state):
    """Half or more of the acoustic window's TDOAs scattered beyond one arrival degrades the
    estimate, and puts the sensor in doubt (what the EM referee asks); less does not."""
    mon = consistent_monitor
    rng = np.random.default_rng(4)
    t = 0.0
    while t < 5.0:
        mon.observe_resolution(t, "acoustic", rng.random() >= unresolved_share, 0.063)
        t += 1 / 13
    a = mon.assess(4.9, np.eye(2) * 1e-4)
    assert a.state == state, a.reason
    assert ("scattered beyond one arrival" in a.reason) == (state == "degraded")
    assert ("beyond one arrival" in (mon.in_doubt("acoustic", 4.9) or "")) == (state == "degraded")


@pytest.mark.parametrize("history, taken", [((False, False), False), ((True, False), True), ((False, True), True),
                                            ((True, True), True)])
def test_a_path_before_the_gate_is_taken_only_when_it_was_there_in_one_of_the_two_slots_before(history, taken):
    """The first-arrival rule on both sides: a path before the tracking gate as strong as the
    direct-path rule asks is taken when this beacon's slot before or the one before that had
    one too; seen in this slot alone, or not in this slot, the gate's own paths are kept."""
    from types import SimpleNamespace

    from hippoloc.acoustic.tdoa import CLEAN_FRACTION, ExtractorStats, TdoaExtractor

    region = (100.0, 140.0)                                   # the gate, samples into the window
    early = (70.0, 0.5 + CLEAN_FRACTION)                      # strong enough, before the gate
    inside = [(110.0, 1.0), (125.0, 0.6)]
    faint = (70.0, 0.5 * CLEAN_FRACTION)                      # before the gate, too weak
    ex = SimpleNamespace(_leads={}, stats=ExtractorStats())
    for had in history:                                       # this beacon's two slots before
        TdoaExtractor._first_arrival(ex, [early if had else faint] + inside, inside, region, 1.0, 2)
    before = ex.stats.arrivals_before_gate
    got = TdoaExtractor._first_arrival(ex, [early] + inside, inside, region, 1.0, 2)
    assert (early in got) == taken and ex.stats.arrivals_before_gate - before == int(taken)
    # another beacon's slots are its own
    assert TdoaExtractor._first_arrival(ex, [early] + inside, inside, region, 1.0, 3) == inside
    # a weak path before the gate never counts, whatever came before
    assert TdoaExtractor._first_arrival(ex, [faint] + inside, inside, region, 1.0, 2) == inside


@pytest.mark.parametrize("poor_slots, released", [(2, False), (3, True)])
def test_a_gate_with_no_arrival_in_it_is_released_and_taken_again_once_it_holds_one(poor_slots, released):
    """The tracking gate's release on both sides of gate_release_slots (3): a beacon whose
    arrivals were poor inside its gate in 2 slots in a row stays gated, in 3 it is searched
    ungated (counted); a good arrival between poor ones starts the count again; released, it is
    gated again once its ungated arrival falls inside the predicted gate, not before."""
    from types import SimpleNamespace

    from hippoloc.acoustic.tdoa import ExtractorStats, TdoaExtractor, TdoaSettings

    settings = TdoaSettings()
    assert settings.gate_release_slots == 3
    gate, poor, good = (100, 140), (120.0, 0.5 * settings.min_quality_known), (120.0, 1.0)
    ex = SimpleNamespace(s=settings, _poor_in_gate={}, _released=set(), stats=ExtractorStats())
    for _ in range(2):
        TdoaExtractor._release_gate(ex, 1, gate, poor)
    TdoaExtractor._release_gate(ex, 1, gate, good)            # the count starts again
    for _ in range(poor_slots):
        TdoaExtractor._release_gate(ex, 1, gate, None if _ else poor)
    assert (1 in ex._released) == released and ex.stats.gates_released == int(released)
    TdoaExtractor._release_gate(ex, 2, gate, good)            # another beacon's slots are its own
    assert 2 not in ex._released
    if released:
        TdoaExtractor._release_gate(ex, 1, gate, (300.0, 1.0))   # found ungated, outside the gate
        assert 1 in ex._released
        TdoaExtractor._release_gate(ex, 1, gate, (130.0, 1.0))   # the estimate has come back
        assert 1 not in ex._released


@pytest.mark.parametrize("present, offset_m, held", [(True, 0.0, True), (False, 0.0, False), (True, 0.5, False)])
def test_solution_separation_compares_the_present_position(present, offset_m, held):
    """The separation check's fix from the last 2 s of measurements, on a receiver moving at
    0.3 m/s (a constant-velocity EKF on a 2-D linear position sensor): taken as they are, the
    fix lies where the receiver was a second ago, 0.3 m behind, and every check disagrees;
    seen from the filter's velocity at their times (``present``) it is the present position's
    and the estimates hold; a fix that is really elsewhere (the start set's measurements 0.5 m
    off: what the sensors show is not what the filter follows) still disagrees."""
    from hippoloc.localization.localizer import Localizer

    rng = np.random.default_rng(4)
    model = LinearSensor()
    loc = Localizer(2, np.zeros(2), np.full(2, 10.0), q_m2_per_s=0.01, process="constant_velocity")
    recent, states, levels_m = [], [], []
    for k in range(200):
        t = 0.05 * k
        p = np.array([1.0 + 0.3 * t, 5.0])
        z = p + 0.02 * rng.standard_normal(2)
        recent = [(tt, zz) for tt, zz in recent if t - tt < 2.0] + [(t, z)]

        if present:
            def start_set(present=False, t=t, recent=tuple(recent)):
                from hippoloc.localization.localizer import Retrodicted
                v = loc._filter.velocity if present and loc._filter is not None else None
                return [(model if v is None else Retrodicted(model, v * (t - tt)), zz + offset_m) for tt, zz in recent]
        else:
            def start_set(t=t, recent=tuple(recent)):
                return [(model, zz + offset_m) for tt, zz in recent]
        e = loc.update(t, model, z, start_set=start_set if k >= 40 else (lambda z=z: [(model, z)]))
        if k >= 60:
            states.append((e.state, e.integrity.reason))
            levels_m.append(e.hpl_m)
    separated = [r for s, r in states if "fix from the last measurements" in r]
    if held:
        assert not separated and all(s == "ok" for s, _ in states), states[:3]
    else:
        assert len(separated) > 0.5 * len(states), states[:3]
    # a disagreement's level is the separation plus k times the fix's own sigma (a few cm here),
    # not the comparison's: the velocity's uncertainty over the lag is the test's, and in a
    # loop's first second it made the level 2 m
    levels = [h for (s, r), h in zip(states, levels_m) if "fix from the last measurements" in r]
    assert all(h < offset_m + 0.4 for h in levels) if offset_m else True, max(levels, default=0)


def test_an_em_separation_fix_takes_the_last_second_not_one_reading():
    """EM alone (add_rss): the separation check's fix is from the readings of the last second
    with the start's robust cost. A receiver moving at 0.2 m/s read 20 times a second by a
    3-component linear sensor (2 cm noise), every reading at a check 0.4 m off (a fading null):
    from that one reading the fix disagrees with the filter beyond the gate; from the last
    second the outlier is outvoted and no estimate is degraded by a separation."""
    from hippoloc.localization.localizer import Localizer

    class Sum3(LinearSensor):
        def linearize(self, x):
            x = np.asarray(x, float)[:2]
            return np.array([x[0], x[1], x[0] + x[1]]), np.array([[1.0, 0], [0, 1.0], [1.0, 1.0]]), np.full(3, 0.02)

        def h(self, X):
            X = np.asarray(X)[..., :2]
            return np.stack([X[..., 0], X[..., 1], X[..., 0] + X[..., 1]], axis=-1)

        def sigma(self, X):
            return np.full(np.shape(X)[:-1] + (3,), 0.02)

    rng = np.random.default_rng(6)
    model = Sum3()
    loc = Localizer(2, np.zeros(2), np.full(2, 10.0), q_m2_per_s=0.01, process="constant_velocity")
    single, states = [], []
    for k in range(200):
        t = 0.05 * k
        p = np.array([1.0 + 0.2 * t, 5.0])
        z = model.h(p) + 0.02 * rng.standard_normal(3)
        due = loc._last_separation_t is not None and t - loc._last_separation_t >= loc.SEPARATION_EVERY_S
        if due and k > 40:
            z = z + 0.4 / np.sqrt(2) * np.array([1.0, 1.0, 2.0])          # this reading 0.4 m off
            single.append(loc._fix_against_filter(t, [(model, z)], loc.ROBUST_RSS_START, 0.05, 0.025 ** 2)[0])
        est = loc.add_rss(t, model, z)
        if k > 40:
            states.append(est.integrity.reason)
    assert len(single) >= 5 and min(single) > loc.integrity.separation_gate, single
    assert not [r for r in states if "fix from the last measurements" in r], states
