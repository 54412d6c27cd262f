import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from hippoloc.calibration.file import load_calibration, write_calibration
from hippoloc.calibration.fit import fit_beacon
from hippoloc.calibration.run import calibrate
from hippoloc.cli import main
from hippoloc.dataset import load_dataset
from hippoloc.em import ursm
from hippoloc.em.simulate import EMSimSettings, simulate_em
from hippoloc.errors import HippolocError
from hippoloc.localization.replay import replay, summarize

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
from calibration_coverage import coverage, reflection_bias  # noqa: E402


@pytest.fixture(scope="session")
def cal_grid(tmp_path_factory):
    return simulate_em(tmp_path_factory.mktemp("cal") / "grid", EMSimSettings("calibration-grid", seed=21))


def test_fit_recovers_the_true_model(cal_grid):
    ds = load_dataset(cal_grid)
    result = calibrate(ds)
    true = {b.id: b for b in load_calibration(ds.true_model_path).beacons}
    for f in result.fits:
        t = true[f.id]
        assert abs(f.alpha_np_per_m - t.alpha_np_per_m) < 3.5 * f.alpha_se
        assert abs(f.gamma_db - t.gamma_db) < 3.5 * f.gamma_se
        assert f.alpha_se < 0.05 and f.gamma_se < 0.5
        assert 0.5 < f.noise_sigma0_db < 1.5 and 0.0 <= f.noise_slope_db_per_m < 1.0
        assert 0.02 < f.cv_range_error_m < 0.2


def test_small_coverage_study():
    # The seeded, small version of studies/calibration_coverage.py.
    c = coverage(range(500, 506))
    assert c["all"] >= 0.8, c


def test_small_reflection_study():
    r = reflection_bias(range(600, 603))
    assert abs(r["robust"]["gamma_pooled_se"]) < 1.0 and abs(r["robust"]["alpha_pooled_se"]) < 1.0, r
    assert r["plain"]["gamma_pooled_se"] > 1.0 or abs(r["plain"]["alpha_pooled_se"]) > 1.0, r


def test_replay_with_the_fitted_calibration_is_as_good_as_the_truth(cal_grid, tmp_path):
    cal = load_dataset(cal_grid)
    fitted = tmp_path / "fitted.toml"
    write_calibration(fitted, calibrate(cal).range_calibration(cal.name))
    traj = simulate_em(tmp_path / "rect", EMSimSettings("rectangle-inside", seed=22,
                                                        true_model_path=str(cal.true_model_path)))
    ds = load_dataset(traj)
    for method in ("ekf", "pf"):
        with_truth = summarize(replay(ds, method), ds.truth())           # manifest: the true model
        with_fit = summarize(replay(ds, method, calibration_path=fitted), ds.truth())
        assert with_fit["rmse_m"] <= 1.10 * with_truth["rmse_m"], (method, with_fit, with_truth)


def test_calibrate_command(cal_grid, tmp_path, capsys):
    out, js, fig = tmp_path / "cal.toml", tmp_path / "s.json", tmp_path / "fit.png"
    assert main(["calibrate", str(cal_grid), "--out", str(out), "--summary-json", str(js),
                 "--plot", str(fig), "--no-progress"]) == 0
    cal = load_calibration(out)
    assert [b.id for b in cal.beacons] == ["B1", "B2", "B3", "B4"]
    s = json.loads(js.read_text())
    assert set(s["alpha_z"]) == {"B1", "B2", "B3", "B4"} and set(s["gamma_z"]) == set(s["alpha_z"])
    assert fig.read_bytes()[:4] == b"\x89PNG"
    text = capsys.readouterr().out
    assert "CV range m" in text and "alpha_z" in text
    # a calibration is never overwritten without --force (figures and summaries are replaced)
    before = out.read_bytes()
    out.write_text(out.read_text() + "# the operator's notes\n")
    kept = out.read_bytes()
    assert main(["calibrate", str(cal_grid), "--out", str(out), "--no-progress"]) == 2
    assert "give --force to replace it" in capsys.readouterr().err and out.read_bytes() == kept
    assert main(["calibrate", str(cal_grid), "--out", str(out), "--no-progress", "--force"]) == 0
    assert out.read_bytes() != kept and load_calibration(out).beacons == load_calibration_bytes(before, tmp_path)


def load_calibration_bytes(data: bytes, tmp_path):
    p = tmp_path / "copy.toml"
    p.write_bytes(data)
    return load_calibration(p).beacons


def _err(args, pattern, capsys, out):
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and pattern in err, err
    assert not out.exists()


def test_calibrate_bad_inputs(cal_grid, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    d = tmp_path / "d"
    shutil.copytree(cal_grid, d)
    truth = (d / "truth.csv").read_text().splitlines()
    truth[10] = "0.45,4.2,1.0,0.4"          # past the wall: calibration's own check
    (d / "truth.csv").write_text("\n".join(truth) + "\n")
    _err(["calibrate", d, "--out", out], "truth.csv: line 11: position [4.2, 1.0, 0.4] is outside the tank", capsys, out)
    truth[10] = "0.45,5.5,1.0,0.4"          # far past it: no truth of this tank at all
    (d / "truth.csv").write_text("\n".join(truth) + "\n")
    _err(["calibrate", d, "--out", out], "truth.csv: line 11: x_m is 5.5, outside -0.5 to 4.5", capsys, out)

    manifest = (d / "dataset.toml").read_text()
    (d / "dataset.toml").write_text(manifest.replace('[ground_truth]\npath = "truth.csv"\n', ""))
    _err(["calibrate", d, "--out", out], "calibration needs ground truth", capsys, out)

    (d / "dataset.toml").write_text(manifest)
    shutil.copy(cal_grid / "truth.csv", d / "truth.csv")
    tank = (d / "tank.toml").read_text()
    (d / "tank.toml").write_text(tank.replace("frequency_hz = 434.20e6", "frequency_hz = 434.45e6"))
    _err(["calibrate", d, "--out", out], "beacon B3 was never heard", capsys, out)


def test_fit_rejects_data_that_cannot_determine_the_parameters():
    rng = np.random.default_rng(0)
    R = np.repeat([0.5, 0.8, 1.1], 5)                      # three positions
    y = ursm.rss_db(R, 1.2, -28) + rng.standard_normal(R.size)
    with pytest.raises(HippolocError, match="heard at 3 position"):
        fit_beacon("B1", R, y, np.repeat([0, 1, 2], 5), None, 6.0)
    R = np.repeat([0.80, 0.85, 0.9, 0.95], 5)              # a spread of 0.15 m
    y = ursm.rss_db(R, 1.2, -28) + rng.standard_normal(R.size)
    with pytest.raises(HippolocError, match="ranges span only 0.15 m"):
        fit_beacon("B1", R, y, np.repeat([0, 1, 2, 3], 5), None, 6.0)


def test_speed_of_sound_calibration_corrects_a_wrong_temperature(tmp_path, capsys):
    from hippoloc.acoustic.simulate import AcousticSimSettings, simulate_acoustic

    d = simulate_acoustic(tmp_path / "ac", AcousticSimSettings(scenario="static", sample_rate_hz=50e3,
                                                              duration_s=40, seed=3))
    tank = (d / "tank.toml").read_text()
    assert "temperature_c = 20.0" in tank
    (d / "tank.toml").write_text(tank.replace("temperature_c = 20.0", "temperature_c = 12.0"))
    wrong = load_dataset(d)
    # the CLI's process model for audio (constant velocity; the random walk's lag is a bias of its
    # own: 10.8 mm before, 5.8 mm after)
    before = summarize(replay(wrong, process="constant_velocity"), wrong.truth())   # c at 12 degC: 1456 m/s
    cal = tmp_path / "cal.toml"
    js = tmp_path / "s.json"
    assert main(["calibrate", str(d), "--out", str(cal), "--summary-json", str(js)]) == 0
    a = json.loads(js.read_text())["acoustic"]
    assert abs(a["sound_speed_m_per_s"] - 1482.36) < max(4 * a["sound_speed_se_m_per_s"], 1.0), a
    assert a["formula_sound_speed_m_per_s"] < 1460
    assert "speed of sound from" in capsys.readouterr().out
    after = summarize(replay(wrong, calibration_path=cal, process="constant_velocity"), wrong.truth())
    assert after["sound_speed_m_per_s"] == pytest.approx(a["sound_speed_m_per_s"])
    assert after["rmse_m"] < 0.5 * before["rmse_m"], (before["rmse_m"], after["rmse_m"])
