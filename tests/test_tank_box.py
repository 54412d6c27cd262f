"""EKF estimates never leave the tank (issue 11): a constant-velocity EKF ran away to metres
outside on a burst of bad TDOAs in a very reverberant tank (studies/foreign_acoustic.py)."""

import numpy as np

from hippoloc.localization.localizer import Localizer


class Fix:
    """A direct position fix z = (x, y) + noise: the simplest measurement model."""

    def __init__(self, sigma):
        self.s = sigma

    def h(self, x):
        return np.asarray(x, float)[..., :2]

    def H(self, x):
        return np.eye(2)

    def sigma(self, x):
        return np.full(np.shape(x)[:-1] + (2,), self.s)

    def linearize(self, x):
        return self.h(x), self.H(x), self.sigma(x)


def _run(process, fixes, start=(1.0, 1.0)):
    loc = Localizer(2, [0, 0], [2.4, 2.4], "ekf", q_m2_per_s=0.05, process=process)
    model = Fix(0.05)
    est = []
    for k, z in enumerate(fixes):
        e = loc.update(0.1 * k, model, np.array(z, float),
                       start_set=lambda: [(model, np.array(start, float))])
        est.append(e.x)
    return loc, np.array(est)


def test_a_runaway_is_clamped_to_the_wall_and_far_outside_restarts():
    # fixes that walk out through the wall at x = 2.4 (one bad stretch)
    walk = [(1.0 + 0.15 * k, 1.2) for k in range(20)]
    for process in ("random_walk", "constant_velocity"):
        loc, x = _run(process, walk)
        assert np.all(x >= 0) and np.all(x <= 2.4), (process, x.max())
        assert loc.counters.clamped > 0
    # a jump far outside: a restart from the start set, not a position on the wall
    loc, x = _run("constant_velocity", [(1.0, 1.0)] * 5 + [(9.0, 1.0)] * 8)
    assert np.all(x <= 2.4) and loc.counters.restarts >= 1
