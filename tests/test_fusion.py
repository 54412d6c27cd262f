"""Honest fusion (issue 30): the EM readings' noise from their innovations, correlation in time
included; a fused run puts out an estimate for the measurements that carry information, and
`replay --sensors` compares a fused run with each sensor alone. The dataset with both sensors
comes from generators that are not hippoloc's (tests/foreign/fused.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from hippoloc.estimation.noise_scale import ReadingNoiseScale  # noqa: E402
from hippoloc.localization.localizer import information_share  # noqa: E402


def _ar1(rng, n, k, rho, sigma):
    e = np.zeros((n, k))
    for t in range(1, n):
        e[t] = rho * e[t - 1] + np.sqrt(1 - rho * rho) * sigma * rng.standard_normal(k)
    return e


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9])
def test_reading_noise_finds_the_correlation_of_the_errors(rho):
    rng = np.random.default_rng(3)
    ns = ReadingNoiseScale()
    e = _ar1(rng, 400, 4, rho, 1.0)
    for row in e:
        ns.observe(row, np.zeros(4), np.ones(4))            # stated 1 dB, as they are
    assert abs(ns.rho - rho) < 0.1
    assert ns.scale == pytest.approx(1.0, abs=0.35)
    assert ns.correlation_factor == pytest.approx((1 + ns.rho) / (1 - ns.rho))
    if rho == 0.0:
        assert ns.factor < 1.25                             # white and as stated: left alone


def test_reading_noise_scales_a_spread_beyond_the_stated_and_not_below():
    rng = np.random.default_rng(4)
    wide, narrow = ReadingNoiseScale(), ReadingNoiseScale()
    for _ in range(200):
        wide.observe(2.0 * rng.standard_normal(4), np.zeros(4), np.ones(4))      # twice the stated sigma
        narrow.observe(0.5 * rng.standard_normal(4), np.zeros(4), np.ones(4))    # half of it
    assert wide.scale == pytest.approx(4.0, rel=0.3)
    assert narrow.scale == 1.0                                               # never below what is stated
    # missing components (NaN) and the filter's own share of the innovation (hph) are allowed for
    ns = ReadingNoiseScale()
    for _ in range(200):
        z = np.sqrt(3.0) * rng.standard_normal(4)
        z[0] = np.nan
        ns.observe(z, np.full(4, 2.0), np.ones(4))          # hph 2 + r 1 = 3: consistent
    assert ns.scale < 1.6                                   # 3 if hph were taken for noise


def test_information_share_is_the_gain_of_a_scalar_update():
    P, R = 4.0, 12.0
    post = P * R / (P + R)
    assert information_share([[P]], [[post]]) == pytest.approx(P / (P + R))
    # 2-D: the direction the update informed most
    assert information_share(np.eye(2), np.diag([0.5, 1.0])) == pytest.approx(0.5)
    assert information_share(np.eye(2), np.eye(2)) == pytest.approx(0.0)


@pytest.fixture(scope="module")
def fused_mild(tmp_path_factory):
    from foreign.fused import fused_room

    return fused_room(tmp_path_factory.mktemp("fused") / "mild", 0.84, seed=1, duration_s=12.0)


def _replay(d, sensors, tmp_path, capsys):
    from hippoloc.cli import main

    out = tmp_path / f"{sensors}.json"
    code = main(["replay", str(d), "--sensors", sensors, "--start-near", "1.2", "0.9", "--no-progress",
                 "--summary-json", str(out), "--out", str(tmp_path / f"{sensors}.csv")])
    capsys.readouterr()
    return code, json.loads(out.read_text())


def test_fused_is_no_worse_than_the_better_sensor_on_independent_data(fused_mild, tmp_path, capsys):
    runs = {s: _replay(fused_mild, s, tmp_path, capsys) for s in ("em", "acoustic", "all")}
    assert all(code == 0 for code, _ in runs.values())
    rmse = {s: r["rmse_m"] for s, (_, r) in runs.items()}
    assert runs["all"][1]["sensors"] == "all" and runs["em"][1]["sensors"] == "em"
    assert rmse["acoustic"] < 0.2 * rmse["em"]                   # the acoustic is the better one here
    # measured 0.42 against 0.39 cm (12 s, walls 0.84, seed 1); before, 0.59 (1.5x)
    assert rmse["all"] <= 1.15 * rmse["acoustic"], rmse
    # EM alone keeps its gain (7.28 cm before and after) but its covariance now allows for the
    # readings' correlation: 2-sigma coverage 0.97 (0.55 before), none outside the level
    em = runs["em"][1]
    assert em["rmse_m"] == pytest.approx(0.0728, abs=0.003)
    assert em["within_2sigma"] > 0.8 and em["outside_protection"] < 0.01
    s = runs["all"][1]
    # EM readings beside TDOAs are judged but not fused while the acoustic holds, and counted
    assert s["em_readings_held_back"] > 0.5 * s["readings"]
    assert 0.8 <= s["within_2sigma"] <= 1.0
    rows = (tmp_path / "all.csv").read_text().splitlines()[1:]
    t = np.array([float(r.split(",")[0]) for r in rows])
    assert np.diff(t).max() <= 0.2 + 0.08                        # never more than MAX_OUTPUT_GAP_S + a slot


def test_sensors_missing_from_the_dataset_is_one_line(tmp_path, capsys):
    from hippoloc.cli import main

    root = Path(__file__).resolve().parents[1] / "datasets"
    assert main(["replay", str(root / "em-rectangle-inside"), "--sensors", "acoustic", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dataset.toml" in err[0] and "--sensors acoustic: the dataset has no audio" in err[0]
    assert main(["replay", str(root / "acoustic-reverb-water"), "--sensors", "em", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--sensors em: the dataset has no EM recording" in err[0]


@pytest.fixture(scope="module")
def fused_half_minute(tmp_path_factory):
    from foreign.fused import fused_room

    return fused_room(tmp_path_factory.mktemp("fused") / "anechoic30", None, seed=1, duration_s=30.0)


def test_a_wrong_audio_start_is_found_and_fails_the_run(fused_half_minute, tmp_path, capsys):
    """The manifest's audio.start_s 1.5 s off (the audio truly starts with the I/Q): each
    sensor alone is consistent in its own time, fused the EM readings fit the acoustic track
    1.5 s later. Measured: 1.65 +- 0.21 s found (30 s, anechoic, seed 1), fused 15 cm off; the
    true start gives 0.26 +- 0.23 s, not an offset."""
    from hippoloc.cli import main

    good = tmp_path / "good.json"
    assert main(["replay", str(fused_half_minute), "--start-near", "1.2", "0.9", "--no-progress",
                 "--summary-json", str(good)]) == 0
    capsys.readouterr()
    s = json.loads(good.read_text())
    assert s["clock_offset_found"] is False and s["integrity"] == "held"
    wrong = tmp_path / "wrong"
    import shutil

    shutil.copytree(fused_half_minute, wrong)
    m = (wrong / "dataset.toml").read_text()
    (wrong / "dataset.toml").write_text(m.replace('medium = "water"\n', 'medium = "water"\nstart_s = 1.5\n', 1))
    out = tmp_path / "wrong.json"
    assert main(["replay", str(wrong), "--start-near", "1.2", "0.9", "--no-progress",
                 "--summary-json", str(out)]) == 3
    # (the other line: the estimates, 1.5 s later, outlast the truth: a warning)
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if "integrity" in ln]
    assert len(err) == 1 and "audio.start_s" in err[0] and "late" in err[0] and "lower it by" in err[0]
    s = json.loads(out.read_text())
    assert s["clock_offset_found"] is True and s["integrity"] == "not held"
    assert abs(s["clock_offset_s"] - 1.5) < 4 * s["clock_offset_sigma_s"]
    assert "audio and I/Q clocks disagree" in s["integrity_reasons"]


def test_the_em_readings_take_over_when_the_tdoas_stop(fused_mild, tmp_path, capsys):
    """The audio cut at 6 s of the 12: the EM readings, held back while the TDOAs held, are
    fused again within EM_AIDS_AFTER_S and the estimates go on to the end, at the EM's accuracy."""
    import shutil

    import scipy.io.wavfile

    from hippoloc.cli import main
    from hippoloc.localization.em_referee import EmReferee

    d = tmp_path / "cut"
    shutil.copytree(fused_mild, d)
    fs, pcm = scipy.io.wavfile.read(d / "audio.wav")
    scipy.io.wavfile.write(d / "audio.wav", fs, pcm[: 6 * fs])
    out = tmp_path / "cut.json"
    main(["replay", str(d), "--start-near", "1.2", "0.9", "--no-progress", "--summary-json", str(out),
          "--out", str(tmp_path / "cut.csv")])
    capsys.readouterr()
    s = json.loads(out.read_text())
    rows = np.array([[float(v) for v in r.split(",")[:3]] for r in (tmp_path / "cut.csv").read_text().splitlines()[1:]])
    t = rows[:, 0]
    assert s["em_readings_held_back"] > 0
    after = t[t > 6.0]
    assert after.size > 20 and after[-1] > 11.0                     # on to the end
    assert np.diff(after).max() <= 0.2 + 0.08                        # at the fused output's rate
    assert np.diff(t[(t > 5.5) & (t < 6.5 + EmReferee.EM_AIDS_AFTER_S)]).max() < 0.6   # no gap at the cut
    truth = np.genfromtxt(d / "truth.csv", delimiter=",", names=True)
    late = t > 7.0
    err = np.hypot(rows[late, 1] - np.interp(t[late], truth["t_s"], truth["x_m"]),
                   rows[late, 2] - np.interp(t[late], truth["t_s"], truth["y_m"]))
    # measured 7.40 cm (EM alone on the whole recording: 7.28)
    assert np.sqrt(np.mean(err ** 2)) < 0.25


def test_an_acoustic_solution_the_em_readings_and_its_own_data_doubt_is_excluded(fused_mild, tmp_path, capsys):
    """An acoustic beacon 0.6 m from where the tank file puts it: the TDOAs are biased, the
    acoustic solution wrong. Alone, the run fails; fused, the EM readings' solution and the acoustic's disagree while
    the acoustic's own window refuses its TDOAs, so the acoustic is excluded, the estimates go
    on from the EM readings' filter (about EM alone's accuracy) and the run fails its
    integrity (exit 3). The correct tank file excludes nothing (the other side)."""
    import shutil

    from hippoloc.cli import main

    code, good = _replay(fused_mild, "all", tmp_path, capsys)
    assert code == 0 and "sensor_exclusions" not in good
    wrong = tmp_path / "wrong-beacon"
    shutil.copytree(fused_mild, wrong)
    tank = (wrong / "tank.toml").read_text()
    assert "position_m = [3.52, 2.64, 0.45]" in tank
    (wrong / "tank.toml").write_text(tank.replace("position_m = [3.52, 2.64, 0.45]", "position_m = [2.92, 2.64, 0.45]"))
    # alone: never exit 0 (12 s: integrity not held; over 30 s the chain gives up, its line
    # naming the beacons' positions: tests/test_acoustic_evidence.py)
    assert main(["replay", str(wrong), "--sensors", "acoustic", "--start-near", "1.2", "0.9", "--no-progress"]) in (2, 3)
    capsys.readouterr()
    em_code, em = _replay(wrong, "em", tmp_path, capsys)
    out = tmp_path / "fused-wrong.json"
    assert main(["replay", str(wrong), "--start-near", "1.2", "0.9", "--no-progress", "--summary-json", str(out)]) == 3
    line = [ln for ln in capsys.readouterr().err.splitlines() if "integrity not held" in ln]
    assert len(line) == 1 and "acoustic: excluded" in line[0]
    s = json.loads(out.read_text())
    assert s["sensor_exclusions"] == {"acoustic": 1} and s["measurements_held_out"] > 0
    assert em_code == 0 and s["rmse_m"] <= 1.2 * em["rmse_m"], (s["rmse_m"], em["rmse_m"])


def test_the_em_variance_growth_takes_the_correlation_at_every_lag():
    """A steady filter's error variance under correlated readings, 1 + 2 sum a^l rho_l: for
    AR(1) errors it is the AR(1) formula (1 + a rho) / (1 - a rho); where a slow error rides
    on them (a multipath fixed in space, seconds long) the measured correlations at long lags
    make it larger than the lag-one AR(1) says, which would leave the slow part out."""
    rng = np.random.default_rng(8)
    a = 0.95
    fast = ReadingNoiseScale()
    for row in _ar1(rng, 600, 4, 0.6, 1.0):
        fast.observe(row, np.zeros(4), np.ones(4))
    assert fast.acf is not None
    ar1 = (1 + a * fast.rho) / (1 - a * fast.rho)
    assert fast.variance_growth(a) == pytest.approx(ar1, rel=0.25)
    slow = ReadingNoiseScale()
    e = 0.8 * _ar1(rng, 600, 4, 0.3, 1.0) + 0.6 * _ar1(rng, 600, 4, 0.99, 1.0)
    for row in e:
        slow.observe(row, np.zeros(4), np.ones(4))
    ar1 = (1 + a * slow.rho) / (1 - a * slow.rho)
    assert slow.variance_growth(a) > 1.5 * ar1, (slow.variance_growth(a), ar1)
    assert ReadingNoiseScale().variance_growth(a) == pytest.approx(1.0)     # nothing seen: independent


def test_a_tdoa_model_takes_the_plane_it_is_given():
    from hippoloc.acoustic.model import TdoaModel
    from hippoloc.localization.sources import on_plane

    m = TdoaModel(np.array([[0.0, 0.0, 0.3], [3.0, 0.0, 0.3], [3.0, 2.0, 0.3]]), 1480.0, 2, 0.6, ("a", "b", "c"))
    assert on_plane(m, None, 1.0) is m and on_plane(m, lambda t: None, 1.0) is m
    deeper = on_plane(m, lambda t: 0.9, 1.0)
    assert deeper.plane_z_m == 0.9 and np.allclose(deeper.positions(np.array([1.0, 1.0])), [1.0, 1.0, 0.9])
    x = np.array([0.5, 0.5])
    assert abs(float(deeper.tdoa(x, 0, 1)) - float(m.tdoa(x, 0, 1))) > 1e-6     # the depth matters
