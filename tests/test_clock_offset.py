"""The clock check between the I/Q and the audio (estimation/clock_offset.py, issue 30): the EM
residuals against the levels' rate along the track give the offset; a vehicle that holds still
gives no verdict. The synthetic readings here take their levels from a log-distance law with
correlated fading and a per-beacon bias (not hippoloc's range model); the check on recordings
of independent generators is in test_fusion.py."""

from __future__ import annotations

import numpy as np
import pytest

from hippoloc.estimation.clock_offset import ClockOffsetCheck

BEACONS = np.array([[2.0, 0.3], [3.6, 1.5], [2.0, 2.7], [0.4, 1.5]])


def _level(p):
    return -30.0 - 25.0 * np.log10(np.linalg.norm(p - BEACONS, axis=1))


def _rate(p, v):
    d = p - BEACONS
    return -25.0 / np.log(10) * (d @ v) / np.sum(d * d, axis=1)


def _run(offset_s, duration_s=40.0, speed=0.1, seed=0):
    """Readings at 20 Hz of a receiver going round an ellipse; the track is where it was
    offset_s earlier (the audio's stamps late by offset_s)."""
    rng = np.random.default_rng(seed)
    check = ClockOffsetCheck()
    w = speed / 1.0
    path = lambda t: np.array([2.0 + 1.2 * np.cos(w * t / 1.1), 1.5 + 0.9 * np.sin(w * t / 1.1)])
    bias = rng.normal(0, 2.0, 4)
    fade = np.zeros(4)
    a = np.exp(-0.05 / 0.3)
    for t in np.arange(0, duration_s, 0.05):
        fade = a * fade + np.sqrt(1 - a * a) * 1.5 * rng.standard_normal(4)
        x_track = path(t - offset_s)
        v = (path(t - offset_s + 1e-3) - path(t - offset_s - 1e-3)) / 2e-3
        z = _level(path(t)) + bias + fade
        check.observe(t, z - _level(x_track), _rate(x_track, v), np.full(4, 1 / 1.5**2))
    return check.result()


@pytest.mark.parametrize("seed", [0, 1])
def test_a_true_clock_is_not_taken_for_an_offset(seed):
    r = _run(0.0, seed=seed)
    assert r is not None and not r.significant
    assert abs(r.offset_s) < 4 * r.sigma_s


@pytest.mark.parametrize("offset", [1.5, -1.0])
def test_an_offset_is_found_with_its_sign(offset):
    r = _run(offset)
    assert r.significant
    assert abs(r.offset_s - offset) < 4 * r.sigma_s + 0.1 * abs(offset)


def test_a_small_offset_stays_below_the_threshold():
    # 0.05 s at 0.1 m/s: half a centimetre, far inside the readings' noise: no verdict of offset
    r = _run(0.05)
    assert r is not None and not r.significant


def test_a_vehicle_that_holds_still_gives_no_verdict():
    check = ClockOffsetCheck()
    rng = np.random.default_rng(2)
    for t in np.arange(0, 60, 0.05):
        check.observe(t, rng.normal(0, 1.5, 4), np.zeros(4), np.ones(4))
    assert check.result() is None
    # and before enough blocks, none either
    assert _run(1.5, duration_s=8.0) is None


def test_an_offset_degrades_the_estimate_and_widens_its_protection_level(consistent_monitor):
    mon = consistent_monitor
    P = np.eye(2) * 1e-4
    ok = mon.assess(4.0, P)
    assert ok.state == "ok"
    found = _run(1.5)
    mon.clock_offset(4.0, found, 0.1)
    bad = mon.assess(4.0, P)
    assert bad.state == "degraded" and "audio's time stamps run 1." in bad.reason and "late" in bad.reason
    # the level covers the offset times the speed, its error included
    assert bad.hpl_m >= ok.hpl_m + abs(found.offset_s) * 0.1
    mon.clock_offset(4.5, _run(0.0), 0.1)                  # a check that finds none clears it
    assert mon.assess(4.5, P).state == "ok"
