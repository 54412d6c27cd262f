import numpy as np
import pytest

from hippoloc.config import load_tank_config
from hippoloc.em import ursm
from hippoloc.em.model import RssModel


def test_inverse_recovers_range():
    r = np.linspace(0.1, 5.0, 50)
    for alpha in (0.0, 0.5, 1.26, 2.1):
        rss = ursm.rss_db(r, alpha, -30.0)
        np.testing.assert_allclose(ursm.range_from_rss(rss, alpha, -30.0), r, rtol=1e-10)


def test_inverse_does_not_overflow_for_weak_signals():
    assert np.isfinite(ursm.range_from_rss(-400.0, 1.26, -30.0))


@pytest.mark.parametrize("sigma,alpha", [(0.05, 1.05), (0.06, 1.26), (0.1, 2.1)])
def test_plane_wave_alpha_matches_published_values(sigma, alpha):
    assert ursm.plane_wave_alpha(sigma, 434e6, 80.0) == pytest.approx(alpha, abs=0.03)


@pytest.fixture
def model3(example_tank):
    cfg = load_tank_config(example_tank)
    return RssModel.from_config(cfg.em, cfg.water, dims=3)


def test_jacobian_matches_finite_differences(model3):
    x = np.array([1.7, 1.1, 0.7])
    eps = 1e-6
    num = np.column_stack([(model3.h(x + eps * e) - model3.h(x - eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(model3.H(x), num, rtol=1e-6, atol=1e-6)


def test_fisher_matches_numerical_gaussian_information(model3):
    # F = J^T C^-1 J + 1/2 tr(C^-1 dC_m C^-1 dC_n), with every derivative taken numerically.
    x = np.array([2.2, 0.9, 0.6])
    eps = 1e-6
    C = lambda p: np.diag(model3.sigma(p) ** 2)
    J = np.column_stack([(model3.h(x + eps * e) - model3.h(x - eps * e)) / (2 * eps) for e in np.eye(3)])
    dC = [(C(x + eps * e) - C(x - eps * e)) / (2 * eps) for e in np.eye(3)]
    Ci = np.linalg.inv(C(x))
    F = J.T @ Ci @ J + 0.5 * np.array([[np.trace(Ci @ dC[m] @ Ci @ dC[n]) for n in range(3)] for m in range(3)])
    np.testing.assert_allclose(model3.fisher(x), F, rtol=1e-5)


def test_particle_residuals_match_model(model3):
    rng = np.random.default_rng(0)
    X = rng.uniform([0.2, 0.2, 0.1], [3.8, 2.2, 1.1], size=(500, 3))
    z = model3.sample(X[0], rng)
    idx = np.array([0, 2, 3])
    e2 = np.empty((3, 500))
    sig = np.empty((3, 500))
    model3.particle_residuals(X.T.copy(), z, idx, e2, sig)
    expect = ((z[idx] - model3.h(X)[:, idx]) / model3.sigma(X)[:, idx]) ** 2
    np.testing.assert_allclose(e2.T, expect, rtol=1e-9)
    np.testing.assert_allclose(sig.T, model3.sigma(X)[:, idx], rtol=1e-12)


@pytest.mark.parametrize("dims", [2, 3])
def test_linearize_agrees_with_h_H_sigma(example_tank, dims):
    cfg = load_tank_config(example_tank)
    m = RssModel.from_config(cfg.em, cfg.water, dims=dims, plane_z_m=0.4 if dims == 2 else None)
    x = np.array([1.3, 0.7, 0.9])[:dims]
    h, H, sig = m.linearize(x)
    np.testing.assert_allclose(h, m.h(x))
    np.testing.assert_allclose(H, m.H(x))
    np.testing.assert_allclose(sig, m.sigma(x))
