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


def test_a_2d_estimate_takes_its_plane_from_the_depth_sensor(tmp_path):
    """A receiver 0.6 m below the manifest's 2-D plane (I/Q from tests/foreign/iq.py, not
    hippoloc's simulator): with the dataset's depth file the models are evaluated at the depth
    it reads (sources.on_plane) and the error is that of a receiver on the plane (6.6 cm on
    this path, measured 6.9 cm); on the fixed plane it is 22 cm (issue 31: the EM estimate of
    tank-loop's legs 0.1 m off the plane stood still at a corner on ArduSub SITL)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from foreign.iq import moving_receiver_dataset

    ds = load_dataset(moving_receiver_dataset(tmp_path / "deep", seconds=6.0, seed=1, depth_m=1.0))
    follows = summarize(replay(ds), ds.truth())
    fixed = summarize(replay(ds, plane_of=lambda t_s: None), ds.truth())
    assert follows["rmse_m"] < 0.09 < 0.15 < fixed["rmse_m"], (follows["rmse_m"], fixed["rmse_m"])
    # per sensor: the EM readings' plane alone, the one given (the TDOAs', here none, ignored)
    em_fixed = summarize(replay(ds, plane_of={"rss": None, "tdoa": lambda t_s: 1.0}), ds.truth())
    em_deep = summarize(replay(ds, plane_of={"rss": lambda t_s: 1.0}), ds.truth())
    assert em_fixed["rmse_m"] == fixed["rmse_m"] and em_deep["rmse_m"] < 0.09, (em_fixed, em_deep)


def test_the_loops_live_localization_puts_its_plane_at_the_autopilots_depth(monkeypatch, example_tank):
    """follow --live: the 2-D estimate's plane is the autopilot's depth at each reading, the
    path's mean depth only until the autopilot has reported one."""
    import hippoloc.localization.live as live_module
    from hippoloc.config import load_tank_config
    from hippoloc.control.live_localization import LiveLocalization

    seen = {}
    monkeypatch.setattr(live_module, "localize_live", lambda *a, plane_of=None, **kw: seen.setdefault("p", plane_of))
    depth = [None]
    live = LiveLocalization(load_tank_config(example_tank), link=None, plane_depth_m=0.6,
                            depth_of=lambda: depth[0])
    live._run()
    assert seen["p"](3.0) is None                 # not known yet: the model's plane (0.6 m)
    depth[0] = 0.72
    assert seen["p"](3.1) == 0.72 and live.depth_of() == 0.72


def test_fused_the_loops_live_localization_moves_the_tdoas_plane_alone(monkeypatch, example_tank):
    """follow --live with both sensors: the TDOAs' plane follows the autopilot's depth, the EM
    readings keep the fixed plane (LiveLocalization._plane_of says why)."""
    import hippoloc.localization.live as live_module
    from hippoloc.config import load_tank_config
    from hippoloc.control.live_localization import LiveLocalization

    seen = {}
    monkeypatch.setattr(live_module, "localize_live", lambda *a, plane_of=None, **kw: seen.setdefault("p", plane_of))
    live = LiveLocalization(load_tank_config(example_tank), link=None, iq=object(), audio=object(),
                            plane_depth_m=0.6, depth_of=lambda: 0.72)
    live._run()
    assert seen["p"]["rss"] is None and seen["p"]["tdoa"](3.0) == 0.72
