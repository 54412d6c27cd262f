import filecmp

import numpy as np
import pytest

from hippoloc.dataset import load_dataset
from hippoloc.em.simulate import EMSimSettings, simulate_em
from hippoloc.localization.replay import replay, summarize


@pytest.mark.parametrize("method", ["ekf", "pf"])
def test_rectangle_inside_reaches_the_crlb(sim_inside, method):
    ds = load_dataset(sim_inside)
    s = summarize(replay(ds, method), ds.truth())
    assert s["rmse_m"] <= 1.5 * s["crlb_rms_m"], s
    assert s["update_rate_hz"] == pytest.approx(5.0, rel=0.02)
    assert s["within_2sigma"] > 0.75


def test_rectangle_outside_is_worse(sim_inside, sim_outside):
    inside = load_dataset(sim_inside)
    outside = load_dataset(sim_outside)
    a = summarize(replay(inside, "pf"), inside.truth())
    b = summarize(replay(outside, "pf"), outside.truth())
    assert b["rmse_m"] > 1.5 * a["rmse_m"]
    assert b["crlb_rms_m"] > a["crlb_rms_m"]
    assert b["rejected_missing"] > 50 and a["rejected_missing"] == 0


def test_3d_replay_fuses_depth(sim_inside):
    ds = load_dataset(sim_inside)
    r = replay(ds, "ekf", dims=3)
    s = summarize(r, ds.truth())
    t, x, P = r.arrays()
    assert s["dims"] == 3 and r.counters.depth_updates > 100
    assert np.sqrt(np.mean((x[t > 1, 2] - 0.4) ** 2)) < 0.02
    assert s["rmse_m"] <= 1.5 * s["crlb_rms_m"], s


def test_prior_calibration_is_worse_than_true_model(sim_inside, tmp_path):
    # Without the dataset's calibration the prior Gamma is off by the simulated spread.
    ds = load_dataset(sim_inside)
    text = (sim_inside / "dataset.toml").read_text().replace('calibration = "true-model.toml"\n', "")
    import shutil
    dst = tmp_path / "nocal"
    shutil.copytree(sim_inside, dst)
    (dst / "dataset.toml").write_text(text)
    prior = load_dataset(dst)
    assert prior.calibration_path is None
    a = summarize(replay(ds, "ekf"), ds.truth())
    b = summarize(replay(prior, "ekf"), prior.truth())
    assert b["rmse_m"] > a["rmse_m"]


def test_simulation_is_reproducible(tmp_path):
    a = simulate_em(tmp_path / "a", EMSimSettings("static", seed=5, reading_rate_hz=2.0))
    b = simulate_em(tmp_path / "b", EMSimSettings("static", seed=5, reading_rate_hz=2.0))
    names = sorted(p.name for p in a.iterdir())
    match, mismatch, errors = filecmp.cmpfiles(a, b, names, shallow=False)
    assert not mismatch and not errors and len(match) == 7


def test_every_scenario_simulates_and_replays(tmp_path):
    # The particle filter: the calibration grid passes over beacons B1 and B4, which share
    # x = 1 m, where the EKF can follow the mirror image x -> 2 - x (docs/replay.md).
    for name in ("static", "calibration-grid", "random-walk"):
        d = simulate_em(tmp_path / name, EMSimSettings(name, seed=1))
        ds = load_dataset(d)
        s = summarize(replay(ds, "pf"), ds.truth())
        assert s["readings"] > 100 and s["rmse_m"] < 0.15, (name, s)


def test_replay_with_the_constant_velocity_model(tmp_path, capsys):
    from hippoloc.cli import main

    from conftest import REPO

    ds = REPO / "datasets" / "em-rectangle-inside"
    out_rw, out_cv = tmp_path / "rw.json", tmp_path / "cv.json"
    assert main(["replay", str(ds), "--summary-json", str(out_rw)]) == 0
    assert main(["replay", str(ds), "--process-model", "constant-velocity", "--summary-json", str(out_cv)]) == 0
    import json

    rw, cv = json.loads(out_rw.read_text()), json.loads(out_cv.read_text())
    assert cv["rmse_m"] < rw["rmse_m"] and cv["within_2sigma"] > 0.8
    capsys.readouterr()
    assert main(["replay", str(ds), "--method", "pf", "--process-model", "constant-velocity"]) == 2
    assert "constant-velocity works with --method ekf only" in capsys.readouterr().err


def test_error_figures_only_where_the_truth_was_logged(dataset_copy, tmp_path, capsys):
    """Issue 12: np.interp held the truth's last position for every later estimate, so a
    truth log cut short (or of another run) gave figures of nothing, without a word."""
    import json

    from hippoloc.cli import main

    truth = (dataset_copy / "truth.csv").read_text().splitlines()
    full = summarize(replay(load_dataset(dataset_copy)), load_dataset(dataset_copy).truth())
    (dataset_copy / "truth.csv").write_text("\n".join(truth[: len(truth) // 2]) + "\n")
    js = tmp_path / "s.json"
    assert main(["replay", str(dataset_copy), "--summary-json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["estimates_without_truth"] > 50 and s["rmse_m"] < 2 * full["rmse_m"]
    assert "the ground truth does not cover" in capsys.readouterr().err
    # a truth of another time altogether: no error figures, and a warning saying so
    shifted = [truth[0]] + [f"{float(r.split(',')[0]) + 1000:.3f}," + r.split(",", 1)[1] for r in truth[1:]]
    (dataset_copy / "truth.csv").write_text("\n".join(shifted) + "\n")
    assert main(["replay", str(dataset_copy), "--summary-json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert "rmse_m" not in s and s["estimates_without_truth"] > 100
    assert "none at all: no error figures" in capsys.readouterr().err


def test_a_singular_fisher_matrix_is_an_infinite_bound():
    from hippoloc.estimation.crlb import information_inverse

    F = np.array([[[2.0, 0.0], [0.0, 8.0]], [[1.0, 1.0], [1.0, 1.0]], [[np.nan, 0], [0, 1]]])
    C = information_inverse(F)
    np.testing.assert_allclose(C[0], [[0.5, 0], [0, 0.125]])
    assert np.all(np.isinf(C[1])) and np.all(np.isinf(C[2]))
