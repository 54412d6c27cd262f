"""replay --smooth (issue 11): Rauch-Tung-Striebel on the random-walk model, for the EKF and on
the particle filter's moments."""

import json
from pathlib import Path

import numpy as np

from foreign.iq import moving_receiver_dataset
from hippoloc.cli import main
from hippoloc.dataset import load_dataset
from hippoloc.estimation.smoother import rts_random_walk
from hippoloc.localization.replay import replay, smoothed, summarize

BUNDLED = Path(__file__).resolve().parents[1] / "datasets"


def test_rts_equals_the_batch_gaussian_posterior():
    """Against its closed form: a 1-D random walk observed directly, the smoothed means and
    variances equal the posterior of the whole batch (dense Gaussian conditioning)."""
    rng = np.random.default_rng(0)
    n, q, r, p0 = 30, 0.04, 0.09, 4.0
    t = np.cumsum(rng.uniform(0.1, 0.3, n))
    z = np.cumsum(rng.normal(0, 0.2, n)) + rng.normal(0, 0.3, n)
    xf, Pf, x, P, t_prev = [], [], 0.0, p0, t[0]      # the forward Kalman filter
    for k in range(n):
        P += q * (t[k] - t_prev)
        t_prev = t[k]
        g = P / (P + r)
        x, P = x + g * (z[k] - x), (1 - g) * P
        xf.append([x])
        Pf.append([[P]])
    xs, Ps = rts_random_walk(t, np.array(xf), np.array(Pf), q)
    # batch: x ~ N(0, K) with K_ij = p0 + q (min(t_i, t_j) - t_0), z = x + v
    K = p0 + q * (np.minimum.outer(t, t) - t[0])
    post_cov = K - K @ np.linalg.solve(K + r * np.eye(n), K)
    post_mean = K @ np.linalg.solve(K + r * np.eye(n), z)
    assert np.allclose(xs[:, 0], post_mean, atol=1e-9)
    assert np.allclose(Ps[:, 0, 0], np.diag(post_cov), atol=1e-9)


def test_smoothing_the_bundled_em_replay():
    ds = load_dataset(BUNDLED / "em-rectangle-inside")
    for method in ("ekf", "pf"):
        r = replay(ds, method)
        f, s = summarize(r, ds.truth()), summarize(smoothed(r), ds.truth())
        assert s["rmse_m"] <= 0.75 * f["rmse_m"], (method, s["rmse_m"], f["rmse_m"])   # 0.71 measured
        assert 0.8 <= s["within_2sigma"] <= 0.995, s


def test_smoothing_an_independent_moving_receiver(tmp_path, capsys):
    d = moving_receiver_dataset(tmp_path / "ds", seconds=6.0, seed=1)
    out = tmp_path / "s.csv"
    assert main(["replay", str(d), "--smooth", "--out", str(out), "--summary-json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["smoothed"] is True and s["rmse_m"] < s["filter_rmse_m"], s
    assert len(out.read_text().splitlines()) > 100
    assert main(["replay", str(d), "--smooth", "--process-model", "constant-velocity"]) == 2
    assert "random-walk process model only" in capsys.readouterr().err


def test_a_restart_cuts_the_chain():
    t = np.arange(6.0)
    x = np.array([[0.0], [0.0], [0.0], [5.0], [5.0], [5.0]])
    P = np.full((6, 1, 1), 0.01)
    xs, _ = rts_random_walk(t, x, P, 1.0, segment=np.array([0, 0, 0, 1, 1, 1]))
    assert np.allclose(xs[:3], 0.0) and np.allclose(xs[3:], 5.0)
