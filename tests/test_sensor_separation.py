"""The fused solution against the EM readings' own (estimation/sensor_separation.py, issue 30):
a separation within the covariances, however correlated in time, is no disagreement; one of
five sigmas held for the window is; the protection level then covers the EM solution."""

from __future__ import annotations

import numpy as np
import pytest

from hippoloc.estimation.sensor_separation import SensorSeparation

SIGMA = 0.1                                     # the EM solution's, metres
S = np.eye(2) * SIGMA ** 2


def _feed(sep, bias_sigmas, seed, rho=0.98, seconds=60.0):
    """Separations at 20 Hz: AR(1) errors of the EM solution (correlated over 2.5 s) plus a
    bias of ``bias_sigmas`` along x. Returns the share of readings judged a disagreement."""
    rng = np.random.default_rng(seed)
    e = np.zeros(2)
    flagged = []
    for k in range(int(seconds * 20)):
        e = rho * e + np.sqrt(1 - rho * rho) * SIGMA * rng.standard_normal(2)
        sep.observe(k / 20, e + np.array([bias_sigmas * SIGMA, 0.0]), S, S)
        r = sep.result()
        if r is not None:
            flagged.append(r.disagree)
    return float(np.mean(flagged))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_consistent_solutions_do_not_disagree(seed):
    assert _feed(SensorSeparation(), 0.0, seed) < 0.01


def test_a_separation_held_beyond_the_gate_is_a_disagreement_and_one_inside_is_not():
    assert _feed(SensorSeparation(), 2.0, 3) < 0.05          # test ~4 against the gate's 13.8
    assert _feed(SensorSeparation(), 5.0, 3) > 0.9           # test ~25


def test_too_few_readings_give_no_verdict():
    sep = SensorSeparation()
    for k in range(SensorSeparation.MIN_READINGS - 1):
        sep.observe(k / 20, np.array([1.0, 0.0]), S, S)
    assert sep.result() is None


def test_a_disagreement_degrades_and_the_level_covers_the_em_solution(consistent_monitor):
    mon = consistent_monitor
    P = np.eye(2) * 1e-4
    assert mon.assess(4.0, P).state == "ok"
    sep = SensorSeparation()
    for k in range(40):
        sep.observe(k / 20, np.array([0.6, 0.0]), S, S)
    mon.sensor_separation(4.0, sep.result())
    bad = mon.assess(4.0, P)
    assert bad.state == "degraded" and "own solution lies 0.60 m from the fused one" in bad.reason
    assert bad.hpl_m >= 0.6 + mon.k * SIGMA
    mon.sensor_separation(4.1, None)                          # agreement again clears it
    assert mon.assess(4.1, P).state == "ok"
