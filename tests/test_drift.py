"""The run's clock drift from the emission times (acoustic/drift.py), on arrivals made here
from a schedule, a moving receiver and a drift: every slot's burst leaves its beacon at the
slot start plus a per-beacon latency, in the receiver's clock, and arrives after the range over
c, with pick noise and a share of late reflections."""

import numpy as np
import pytest

from hippoloc.acoustic.drift import MIN_ARRIVALS, MIN_SPAN_S, EmissionLog, PositionLog, emission_drift

C, SLOT = 1482.0, 0.075
BEACONS = np.array([[0.5, 0.3, 0.3], [3.5, 0.3, 0.3], [3.5, 2.1, 0.3], [0.5, 2.1, 0.3]])


def _run(seconds: float, drift_ppm: float, reflected: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    latency = rng.uniform(0, 2e-3, 4)                       # each beacon's own constant offset
    period = SLOT * (1 + drift_ppm * 1e-6)
    em, pos = EmissionLog(), PositionLog()
    n = int(seconds / SLOT)
    for k in range(n):
        t_emit = 0.3 + k * period
        b = k % 4
        p = np.array([1.0 + 0.1 * t_emit * np.cos(0.2 * t_emit), 1.2 + 0.1 * np.sin(0.3 * t_emit), 0.5])
        r = np.linalg.norm(p - BEACONS[b])
        t_arr = t_emit + latency[b] + r / C + rng.normal(0, 3e-6)
        if rng.random() < reflected:
            t_arr += rng.uniform(2e-4, 2e-3)                # a reflection taken for the direct path
        em.append(k, t_arr, b)
    for t in np.arange(0.0, seconds + 1.0, 0.05):
        pos.append(t, [1.0 + 0.1 * t * np.cos(0.2 * t), 1.2 + 0.1 * np.sin(0.3 * t), 0.5])
    return em, pos


@pytest.mark.parametrize("drift_ppm", [20.0, -150.0])
def test_the_drift_is_the_emission_times_slope_through_reflections(drift_ppm):
    em, pos = _run(60.0, drift_ppm, reflected=0.2)
    ppm, sigma, kept = emission_drift(em, pos, BEACONS, C, SLOT)
    assert abs(ppm - drift_ppm) < 0.05 and 0 < sigma < 0.05
    assert abs(ppm - drift_ppm) < 4 * sigma                # it says how far to trust it
    assert 0.75 < kept < 0.85                                # the reflections given no weight


def test_without_enough_arrivals_or_span_there_is_no_fit():
    """MIN_SPAN_S and MIN_ARRIVALS on both sides."""
    short = MIN_SPAN_S - 0.5
    assert emission_drift(*_run(short, 20.0, 0.0), BEACONS, C, SLOT) is None
    assert emission_drift(*_run(MIN_SPAN_S + 1.0, 20.0, 0.0), BEACONS, C, SLOT) is not None
    em, pos = _run(30.0, 20.0, 0.0)
    few = EmissionLog()
    for i in range(MIN_ARRIVALS - 1):
        few.append(int(em.slot[i * 8]), em.t_s[i * 8], int(em.beacon[i * 8]))
    assert emission_drift(few, pos, BEACONS, C, SLOT) is None
    few.append(int(em.slot[-1]), em.t_s[-1], int(em.beacon[-1]))
    assert emission_drift(few, pos, BEACONS, C, SLOT) is not None
    # outside the estimates' span an arrival has no range: not used
    late = EmissionLog()
    for i in range(len(em)):
        late.append(int(em.slot[i]) + 10_000, em.t_s[i] + 10_000 * SLOT, int(em.beacon[i]))
    assert emission_drift(late, pos, BEACONS, C, SLOT) is None
