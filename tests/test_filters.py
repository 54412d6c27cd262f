import sys
from pathlib import Path

import numpy as np
import pytest

from hippoloc.config import load_tank_config
from hippoloc.em.model import RssModel
from hippoloc.estimation.depth import DepthModel
from hippoloc.estimation.ekf import PositionEKF
from hippoloc.estimation.pf import systematic_counts, systematic_resample
from hippoloc.localization.localizer import EMLocalizer

sys.path.insert(0, str(Path(__file__).parent))
from position_sensor import PositionSensor  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
from nees_consistency import consistency  # noqa: E402


@pytest.fixture
def model2(example_tank):
    cfg = load_tank_config(example_tank)
    return RssModel.from_config(cfg.em, cfg.water, dims=2, plane_z_m=0.4)


def test_systematic_resampling_counts():
    rng = np.random.default_rng(0)
    w = rng.random(1000)
    w /= w.sum()
    counts = systematic_counts(w, rng)
    assert counts.sum() == 1000 and counts.min() >= 0
    # Systematic resampling keeps each count within one of M w_i.
    assert np.all(np.abs(counts - 1000 * w) < 1.0 + 1e-9)
    u = np.random.default_rng(5).random()
    ref = np.searchsorted(np.cumsum(w), (u + np.arange(1000)) / 1000)
    np.testing.assert_array_equal(systematic_resample(w, np.random.default_rng(5)), ref)


@pytest.mark.parametrize("method", ["ekf", "pf"])
def test_static_position_converges(model2, method):
    rng = np.random.default_rng(4)
    truth = np.array([2.3, 1.0])
    loc = EMLocalizer(model2, [0, 0], [4.0, 2.4], method, 1e-4, 3000, seed=1)
    for k in range(100):
        est = loc.add_rss(0.2 * k, model2.sample(truth, rng))
    assert np.linalg.norm(est.x - truth) < 0.03
    assert np.sqrt(np.trace(est.P)) < 0.05


def test_pf_is_reproducible_with_a_seed(model2):
    rng = np.random.default_rng(0)
    zs = [model2.sample(np.array([1.5, 1.5]), rng) for _ in range(20)]
    out = []
    for _ in range(2):
        loc = EMLocalizer(model2, [0, 0], [4.0, 2.4], "pf", 1e-3, 1000, seed=7)
        for k, z in enumerate(zs):
            est = loc.add_rss(0.2 * k, z)
        out.append(est.x)
    np.testing.assert_array_equal(out[0], out[1])


@pytest.mark.parametrize("method", ["ekf", "pf"])
def test_outlier_is_gated_and_missing_beacons_skipped(model2, method):
    rng = np.random.default_rng(1)
    truth = np.array([2.0, 1.2])
    loc = EMLocalizer(model2, [0, 0], [4.0, 2.4], method, 1e-4, 2000, seed=1)
    for k in range(40):
        loc.add_rss(0.2 * k, model2.sample(truth, rng))
    z = model2.sample(truth, rng)
    z[1] += 40.0          # a reflection spike on B2
    z[3] = np.nan         # B4 missing
    before = loc.counters.gated
    est = loc.add_rss(8.2, z)
    assert loc.counters.gated == before + 1
    assert np.linalg.norm(est.x - truth) < 0.05


def test_ekf_with_all_components_missing_keeps_state(model2):
    ekf = PositionEKF([2.0, 1.0], np.eye(2) * 0.01, 1e-3)
    r = ekf.update(model2, np.full(4, np.nan))
    assert (r.used, r.missing) == (0, 4)
    np.testing.assert_array_equal(ekf.x, [2.0, 1.0])


@pytest.mark.parametrize("make", ["ekf", "pf"])
def test_depth_fusion_pins_z_in_3d(example_tank, make):
    cfg = load_tank_config(example_tank)
    model = RssModel.from_config(cfg.em, cfg.water, dims=3)
    rng = np.random.default_rng(2)
    truth = np.array([2.0, 1.2, 0.8])
    loc = EMLocalizer(model, [0, 0, 0], [4.0, 2.4, 1.2], make, 1e-4, 4000, seed=3,
                      depth_model=DepthModel(0.01))
    for k in range(60):
        loc.add_depth(0.2 * k - 0.1, truth[2] + 0.01 * rng.standard_normal())
        est = loc.add_rss(0.2 * k, model.sample(truth, rng))
    assert abs(est.x[2] - truth[2]) < 0.02
    assert np.linalg.norm(est.x[:2] - truth[:2]) < 0.06


@pytest.mark.parametrize("method", ["ekf", "pf"])
def test_filters_are_consistent_small_monte_carlo(method):
    # The seeded, small version of studies/nees_consistency.py: 8 runs of 60 s.
    r = consistency(method, runs=8, duration_s=60.0, n_particles=1000)
    assert 1.6 < r["grand_mean"] < 2.5, r
    assert r["share_inside"] > 0.85, r


def test_constant_velocity_ekf_is_consistent_small_monte_carlo():
    # The seeded, small version of the constant-velocity part of studies/nees_consistency.py:
    # 8 runs of 40 s of white-acceleration motion drawn by the study's own generator.
    r = consistency("ekf", runs=8, duration_s=40.0, process="constant_velocity", q=1e-4)
    assert 1.4 < r["grand_mean"] < 2.6, r
    assert r["share_inside"] > 0.85, r


def test_constant_velocity_ekf_estimates_the_velocity_and_predicts_the_position():
    f = PositionEKF([1.0, 1.0], np.eye(2) * 0.01, 0.01, process="constant_velocity")
    f.x[2:] = [0.2, -0.1]
    f.predict(2.0)
    np.testing.assert_allclose(f.position, [1.4, 0.8])
    # Q of white acceleration: position variance grows by q dt^3 / 3 plus the velocity's
    assert f.position_covariance[0, 0] == pytest.approx(0.01 + 4 * 0.25 + 0.01 * 8 / 3)
    with pytest.raises(ValueError, match="process must be one of"):
        PositionEKF([1.0, 1.0], np.eye(2), 0.01, process="jerk")


def test_a_3d_start_takes_the_depth_sensor_so_coplanar_beacons_do_not_mirror_it():
    """Four EM beacons in one plane (z = 0.4) see z = 0.75 and its mirror z = 0.05 alike; the
    start must take the depth reading that came before the first RSS reading."""
    from hippoloc.config import example_tank_path
    from hippoloc.localization.localizer import Localizer

    tank = load_tank_config(example_tank_path())
    model = RssModel.from_config(tank.em, tank.water, dims=3)
    rng = np.random.default_rng(0)
    truth = np.array([2.2, 1.0, 0.75])
    loc = Localizer(3, np.zeros(3), np.asarray(tank.tank.size_m), depth_model=DepthModel(0.01))
    loc.add_depth(0.0, 0.75)
    est = loc.add_rss(0.01, model, model.sample(truth, rng))
    assert abs(est.x[2] - 0.75) < 0.1


@pytest.mark.parametrize("retrodict", [True, False])
def test_a_measurement_older_than_the_filter_is_seen_where_the_vehicle_was(retrodict, monkeypatch):
    """Live, a TDOA arrives after newer EM readings (66 ms late on median in a fused
    rehearsal): applied at the filter's time as if it were now, it pulls the estimate back along
    the track by the speed times the lag; retrodicted, it does not. Here a receiver at 0.3 m/s,
    every measurement 60 ms late behind a newer one."""
    from hippoloc.localization.localizer import Localizer

    if not retrodict:
        monkeypatch.setattr(Localizer, "retrodicted", lambda self, model, t_s: model)
    loc = Localizer(2, np.zeros(2), np.full(2, 10.0), q_m2_per_s=1.0, process="constant_velocity")
    model = PositionSensor()
    rng = np.random.default_rng(0)
    v = np.array([0.3, 0.0])
    truth = lambda t: np.array([1.0, 1.0]) + v * t  # noqa: E731
    errors = []
    for k in range(200):
        t = 0.05 * k
        # a newer measurement first, then the one 60 ms older
        for tm in (t, t - 0.06):
            z = truth(tm) + 0.005 * rng.standard_normal(2)
            loc.update(tm, model, z, start_set=lambda z=z: [(model, z)])
        if k > 40:
            errors.append(loc.estimate(t, assess=False).x - truth(t))
    along = float(np.mean(np.array(errors)[:, 0]))
    if retrodict:
        # measured -0.03 mm along the track, nothing gated
        assert abs(along) < 0.001 and loc.counters.gated == 0, (along, loc.counters.gated)
    else:
        # measured -7.1 mm (pulled back toward where the vehicle was), 68 measurements gated
        assert along < -0.004 and loc.counters.gated > 20, (along, loc.counters.gated)


def test_the_acoustic_takes_over_from_the_em_readings_by_a_start_of_its_own():
    """A fused run's filter is started by the EM readings (centimetres, 20 Hz, here 10 cm
    off). The first acoustic measurements wait until they can start a filter themselves (their
    start set), which then replaces the EM-led one, as acoustic alone starts: its position from
    the acoustic, its velocity not the EM readings' noise. Later ones update it; after a gap
    longer than the start set spans, in which the EM readings led, the acoustic starts over
    again, and after a shorter one it does not."""
    from hippoloc.localization.localizer import Localizer

    class Em(PositionSensor):
        sensor = "em"

        def linearize(self, x):
            return np.asarray(x, float)[:2].copy(), np.eye(2), np.array([0.1, 0.1])

    class Acoustic(PositionSensor):
        sensor = "acoustic"

    loc = Localizer(2, np.zeros(2), np.full(2, 10.0), q_m2_per_s=0.1, process="constant_velocity")
    em, ac = Em(), Acoustic()
    rng = np.random.default_rng(3)

    def em_leads(t0, n):
        for k in range(n):
            z = np.array([2.1, 2.0]) + 0.1 * rng.standard_normal(2)
            loc.update(t0 + 0.05 * k, em, z, start_set=lambda z=z: [(em, z)])

    em_leads(0.0, 40)
    assert loc.starts == 1 and np.linalg.norm(loc._filter.velocity) > 0.01   # the EM readings' noise
    predicted = loc._filter.position + loc._filter.velocity * 0.05          # to t = 2.0
    assert loc.update(2.0, ac, np.array([2.0, 2.0]), start_set=lambda: None) is None   # waits
    assert np.allclose(loc._filter.position, predicted) and loc.starts == 1  # predicted, not updated
    truth = np.array([2.0, 2.0])
    est = loc.update(2.05, ac, truth, start_set=lambda: [(ac, truth)])
    assert loc.starts == 2 and np.linalg.norm(est.x - truth) < 0.01             # the acoustic's own start
    assert np.linalg.norm(loc._filter.velocity) < 0.01                       # not the EM's noise
    loc.update(2.1, ac, np.array([2.003, 2.0]), start_set=lambda: [(ac, truth)])
    assert loc.starts == 2                                                    # updated, not restarted
    em_leads(2.5, 20)                                      # the TDOAs stop for 1.0 s: the EM leads
    loc.update(3.1, ac, np.array([2.005, 2.0]), start_set=lambda: [(ac, truth)])
    assert loc.starts == 2                                                    # a short gap: no start
    em_leads(3.2, 60)                                      # 3 s of EM readings alone
    loc.update(6.2, ac, np.array([2.006, 2.0]), start_set=lambda: [(ac, np.array([2.006, 2.0]))])
    assert loc.starts == 3                                                    # a long one: started over


def test_an_excluded_sensor_comes_back_after_a_window_of_agreeing_fixes():
    """Excluded, a sensor's measurements are held out; it is readmitted by a start of its own
    once a fix from them has agreed with the filter at every check (one a second) for the
    monitor's window, and a fix that disagrees starts the count again."""
    from hippoloc.localization.localizer import Localizer

    class Acoustic(PositionSensor):
        sensor = "acoustic"

    class Em(PositionSensor):
        sensor = "em"

        def linearize(self, x):
            return np.asarray(x, float)[:2].copy(), np.eye(2), np.array([0.1, 0.1])

    em, ac = Em(), Acoustic()
    truth = np.array([2.0, 2.0])
    other = Localizer(2, np.zeros(2), np.full(2, 10.0))            # the EM readings' own filter
    loc = Localizer(2, np.zeros(2), np.full(2, 10.0), process="constant_velocity")
    for k in range(20):
        other.update(0.05 * k, em, truth, start_set=lambda: [(em, truth)])
        loc.update(0.05 * k, ac, truth, start_set=lambda: [(ac, truth)])
    loc.exclude("acoustic", 0.95, other, "test")
    assert "acoustic" in loc.excluded and loc.counters.sensor_exclusions == {"acoustic": 1}
    wrong = truth + np.array([1.0, 0.0])
    t = 1.0
    for _ in range(8):                                        # a wrong fix: held out throughout
        assert loc.update(t, ac, wrong, start_set=lambda: [(ac, wrong)]) is None
        t += 0.5
    assert "acoustic" in loc.excluded
    agreed_from = t
    while "acoustic" in loc.excluded and t < agreed_from + 20:
        loc.update(t, ac, truth, start_set=lambda: [(ac, truth)])
        t += 0.5
    # readmitted at the fifth agreeing check (1 s apart): 4-5 s after the first
    assert "acoustic" not in loc.excluded and 4.0 <= t - agreed_from <= 6.0
    assert loc.counters.held_out > 8 and np.linalg.norm(loc._filter.position - truth) < 0.01
