"""The acoustic chain on recordings it did not make (tests/foreign/acoustic.py: the thesis'
gapless schedule, a sum-of-sinusoids JONSWAP burst, Lanczos fractional delays, image sources
plus a statistical late tail, 16-bit PCM from scipy), and the beacons' own burst as a file."""

import json

import numpy as np
import pytest
import soundfile

from foreign.acoustic import TANK, make_recording, write_manifest
from hippoloc.acoustic.bursts import load_burst_file, make_burst, write_burst_file
from hippoloc.cli import main
from hippoloc.dataset import load_dataset
from hippoloc.errors import HippolocError
from hippoloc.localization.replay import replay, summarize

FS, SLOT = 117e3, 0.075
NEAR = (0.8, 0.8)                 # the receiver starts at (0.7, 0.7); the square is symmetric


def _foreign(path, with_burst_file: bool, **kw):
    info = make_recording(path, fs=FS, slot_s=SLOT, **kw)
    if with_burst_file:
        write_burst_file(path / "burst.wav", info["burst"], FS)
        write_manifest(path, FS, SLOT, burst_file="burst.wav")
    return info


def _errors(r, truth):
    t, x, _ = r.arrays()
    return t, x, np.hypot(x[:, 0] - np.interp(t, truth["t_s"], truth["x_m"]),
                          x[:, 1] - np.interp(t, truth["t_s"], truth["y_m"]))


@pytest.mark.parametrize("mode", ["xcorr", "known"])
def test_gapless_thesis_design_anechoic_blind_schedule(tmp_path, mode):
    """Goal: RMSE <= 1.0 cm with the schedule found blind (no start, no first beacon given),
    and the summary shows the schedule it found."""
    info = _foreign(tmp_path, with_burst_file=(mode == "known"), duration_s=24.0, seed=3)
    from hippoloc.acoustic.tdoa import TdoaSettings

    ds = load_dataset(tmp_path)
    assert ds.audio.schedule_start_s is None and ds.audio.first_beacon is None
    s = summarize(replay(ds, tdoa_settings=TdoaSettings(mode=mode), start_near=NEAR), ds.truth())
    assert s["rmse_m"] <= 0.010, s
    assert s["schedule_found"] is True
    # the schedule found: slot 0 within the delay spread (1.8 ms) after a true slot start ...
    lag = (s["schedule_start_s"] - info["schedule_start_s"]) % SLOT
    assert lag < 2.5e-3 or lag > SLOT - 0.5e-3, (s["schedule_start_s"], info["schedule_start_s"])
    # ... sent by the beacon the generator had send then, with the drift's sign and size
    k = int(round((s["schedule_start_s"] - info["schedule_start_s"]) / SLOT))
    first = (int(info["first_beacon"][1:]) - 1 + k) % 4
    assert s["first_beacon"] == f"A{first + 1}"
    assert abs(s["clock_drift_ppm"] - info["drift_ppm"]) < 8, s


def test_gapless_reverberant_tank_stays_inside_and_within_30cm(tmp_path):
    """Walls 0.84 and a -0.95 surface (pressure reflection), the beacons' own burst given as a
    file: p95 <= 30 cm (goal), no estimate outside the tank."""
    _foreign(tmp_path, with_burst_file=True, duration_s=12.0, seed=2, walls=0.84, surface=-0.95)
    ds = load_dataset(tmp_path)
    for echo in ("off", "auto"):                    # auto, the default: the echo fit in water
        # the thesis-like burst takes the envelope detector, whose paths (CLEAN) include the
        # surface echo: the echo model is not needed and the two give the same (p95 1.8 cm;
        # before CLEAN 30 cm without the echo fit, 3 cm with it)
        r = replay(ds, start_near=NEAR, surface_echo=echo, process="constant_velocity")
        t, x, err = _errors(r, ds.truth())
        assert np.percentile(err, 95) <= 0.03, (echo, np.percentile(err, 95))
        assert np.all((x[:, 0] >= 0) & (x[:, 0] <= TANK[0]) & (x[:, 1] >= 0) & (x[:, 1] <= TANK[1]))
        # the TDOA noise the filter is told follows what the innovations show: 2-sigma
        # coverage near its 0.865 with the default (constant-velocity) model: 0.78 here (the
        # random walk: 0.98, its noise then over-told as the TDOAs got better)
        assert 0.7 <= summarize(r, ds.truth())["within_2sigma"] <= 0.95


def test_walls_095_with_the_surface_echo_fit_within_10cm(tmp_path):
    """Walls 0.95 and a -0.95 surface (the issue's hardest case), seed 103 of the study: p95
    13.7 cm before the start covariance came from the start's own TDOAs (the first reflection
    after a good start dragged a 0.3 m-sigma filter 34 cm off for 4 s); 2.4 cm now. The study
    (5 seeds) gives a median p95 of 8.8 cm, worst seed 20.7 cm."""
    _foreign(tmp_path, with_burst_file=True, duration_s=20.0, seed=103, walls=0.95, surface=-0.95)
    ds = load_dataset(tmp_path)
    r = replay(ds, start_near=NEAR, surface_echo="on")
    t, x, err = _errors(r, ds.truth())
    keep = t >= t[0] + 1.0                          # summarize's warm-up
    assert np.percentile(err[keep], 95) <= 0.10, np.percentile(err[keep], 95)
    assert np.median(err[t < t[0] + 4.0]) < 0.05    # the start is not dragged away


def test_the_start_covariance_is_what_the_start_knows():
    """TDOAs fix a start to millimetres: the EKF starts with that (plus half a grid step), not
    with 0.3 m; a start the measurements barely fix is capped at 0.3 m."""
    from hippoloc.acoustic.model import TdoaModel
    from hippoloc.localization.localizer import Localizer

    beacons = np.array([[0.5, 0.3, 0.3], [2.1, 0.3, 0.3], [2.1, 2.1, 0.3], [0.5, 2.1, 0.3]])
    model = TdoaModel(beacons, 1482.0, 2, 0.5, ("A1", "A2", "A3", "A4"))
    loc = Localizer(2, np.zeros(2), np.array([2.4, 2.4]))
    x0 = np.array([1.0, 1.2])
    pairs = [(model.pair(i, (i + 1) % 4, 3e-5), np.array([0.0])) for i in range(4)] * 3
    P = loc._start_covariance(x0, pairs)
    assert np.all(np.sqrt(np.linalg.eigvalsh(P)) < 0.03) and np.all(np.linalg.eigvalsh(P) >= 0.025 ** 2 - 1e-9)
    weak = [(model.pair(0, 1, 1.0), np.array([0.0]))] * 3        # 1 s of TDOA noise: knows nothing
    assert np.allclose(np.linalg.eigvalsh(loc._start_covariance(x0, weak)), 0.3 ** 2)


def test_a_burst_the_beacons_do_not_send_is_named(tmp_path, capsys):
    """The default known-burst mode on beacons that send another burst of the same band: the
    arrivals fail (26 of 27 TDOAs too poor with the envelope detector the thesis design takes),
    and the one error line says why by the burst match, and what to do; nothing is written.
    (Before the detector followed the burst's side peak, this ran on the raw correlation and
    ended with exit 0, a warning and positions made from the wrong burst.)"""
    _foreign(tmp_path, with_burst_file=False, duration_s=6.0, seed=4)
    rc = main(["replay", str(tmp_path), "--start-near", *map(str, NEAR),
               "--summary-json", str(tmp_path / "s.json")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1 and not (tmp_path / "s.json").exists()
    assert "does not stand out" in err and "burst_file" in err and "match 0." in err


def test_burst_write_and_burst_file_round_trip(tmp_path, capsys):
    out = tmp_path / "b.wav"
    assert main(["burst", "--design", "thesis", "--fs", "117000", "--duration", "0.075",
                 "--seed", "5", "--write", str(out)]) == 0
    ref = make_burst("thesis", FS, 0.075, 5)
    back = load_burst_file(out, FS)
    assert back.size == ref.size
    assert np.max(np.abs(back - ref)) < 1e-5
    # written at half the rate, read at the recording's: resampled to the same waveform
    half = make_burst("wideband", 58.5e3, 0.03, 1)
    soundfile.write(tmp_path / "half.wav", (0.5 * half).astype(np.float32), 58500, subtype="FLOAT")
    up = load_burst_file(tmp_path / "half.wav", FS)
    assert up.size == 2 * half.size
    assert np.corrcoef(up[::2], half)[0, 1] > 0.999
    # bad inputs: one line each
    for args, msg in [(["--write", str(tmp_path)], "is a directory"),
                      (["--write", str(tmp_path / "b.txt")], "ending in .wav"),
                      (["--fs", "nan", "--write", str(out)], "finite")]:
        assert main(["burst", *args]) == 2
        assert msg in capsys.readouterr().err


def test_burst_file_errors_are_one_line(tmp_path):
    _foreign(tmp_path, with_burst_file=True, duration_s=1.0, seed=1)
    text = (tmp_path / "tank.toml").read_text()
    from hippoloc.config import load_tank_config

    (tmp_path / "tank.toml").write_text(text.replace('burst_file = "burst.wav"', 'burst_file = "nope.wav"'))
    with pytest.raises(HippolocError, match="burst_file"):
        load_tank_config(tmp_path / "tank.toml")
    (tmp_path / "long.wav").write_bytes(b"")
    soundfile.write(tmp_path / "long.wav", np.ones(20000, np.float32) * 0.1, 117000, subtype="FLOAT")
    (tmp_path / "tank.toml").write_text(text.replace('burst_file = "burst.wav"', 'burst_file = "long.wav"'))
    with pytest.raises(HippolocError, match="longer than the slot"):
        load_tank_config(tmp_path / "tank.toml")
    (tmp_path / "junk.wav").write_bytes(b"RIFF1234WAVEjunk")
    (tmp_path / "tank.toml").write_text(text.replace('burst_file = "burst.wav"', 'burst_file = "junk.wav"'))
    with pytest.raises(HippolocError, match="not a readable WAV"):
        load_tank_config(tmp_path / "tank.toml")
    (tmp_path / "tank.toml").write_text(text.replace("burst_s = 0.075", "burst_s = 0.05"))
    with pytest.raises(HippolocError, match="burst_file is"):
        load_tank_config(tmp_path / "tank.toml")


def test_a_wrong_calibration_is_flagged_and_strict_fails_writing_nothing(tmp_path, capsys):
    """A wrong calibration (two beacons 12 dB off, told to be tight). The readings' noise is
    taken from their innovations (ReadingNoiseScale), so most are used; the run is 48 cm off
    and says so: integrity not held, exit 3; --strict fails and writes nothing."""
    import re
    import shutil
    from pathlib import Path

    d = tmp_path / "ds"
    shutil.copytree(Path(__file__).resolve().parents[1] / "datasets" / "em-rectangle-inside", d)
    cal = d / "true-model.toml"
    text = re.sub(r"gamma_db = -26\.6\d+", "gamma_db = -14.0", cal.read_text())
    text = re.sub(r"gamma_db = -27\.3\d+", "gamma_db = -40.0", text)
    cal.write_text(text.replace("noise_sigma0_db = 1.0", "noise_sigma0_db = 0.3")
                   .replace("noise_slope_db_per_m = 0.5", "noise_slope_db_per_m = 0.0"))
    out = tmp_path / "est.csv"
    # the run's integrity did not hold (49 cm off): exit 3, the outputs written (issue 30)
    assert main(["replay", str(d), "--out", str(out), "--summary-json", str(tmp_path / "s.json")]) == 3
    err = capsys.readouterr().err
    assert "integrity not held" in err and "em: innovations beyond their spread" in err and out.exists()
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["rmse_m"] > 0.3 and s["integrity_ok"] < 0.8
    out.unlink()
    assert main(["replay", str(d), "--strict", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--strict: integrity not held" in err and not out.exists()


def test_strict_fails_on_a_burst_the_beacons_do_not_send(tmp_path, capsys):
    _foreign(tmp_path, with_burst_file=False, duration_s=4.0, seed=6)
    out = tmp_path / "est.csv"
    assert main(["replay", str(tmp_path), "--strict", "--start-near", "0.8", "0.8", "--out", str(out)]) == 2
    assert "does not stand out" in capsys.readouterr().err and not out.exists()


def test_a_symmetric_square_without_first_beacon_names_start_near(tmp_path, capsys):
    _foreign(tmp_path, with_burst_file=True, duration_s=3.0, seed=7)
    assert main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "which beacon sends first" in err and "--start-near" in err and len(err.splitlines()) == 1


def test_the_burst_learned_from_an_anechoic_recording(tmp_path):
    """burst = "learned": the beacons' burst averaged from aligned slots, no file, no seed."""
    from hippoloc.acoustic.tdoa import learned_burst

    info = _foreign(tmp_path, with_burst_file=False, duration_s=24.0, seed=3)
    text = (tmp_path / "tank.toml").read_text()
    (tmp_path / "tank.toml").write_text(text.replace('burst = "thesis"', 'burst = "learned"'))
    ds = load_dataset(tmp_path)
    s = summarize(replay(ds, start_near=NEAR), ds.truth())
    assert s["rmse_m"] <= 0.010, s
    assert "burst_match" not in s                     # nothing to check a learned burst against
    y, fs = soundfile.read(tmp_path / "audio.wav", dtype="float64")
    b = learned_burst(y[: int(3.6 * fs)], fs, SLOT, SLOT, True, 2e-3)
    n = b.size
    c = np.fft.irfft(np.fft.rfft(b, 2 * n) * np.conj(np.fft.rfft(info["burst"], 2 * n)), 2 * n)
    assert np.abs(c).max() / n > 0.95                 # the generator's burst, up to a delay


def test_an_absurd_schedule_start_is_one_line(tmp_path):
    """Issue 12: a schedule start of 1e300 looped for ever."""
    from hippoloc.errors import HippolocError

    _foreign(tmp_path, with_burst_file=False, duration_s=1.0, seed=2)
    text = (tmp_path / "dataset.toml").read_text()
    (tmp_path / "dataset.toml").write_text(text.replace('medium = "water"', 'medium = "water"\nschedule_start_s = 1e300'))
    with pytest.raises(HippolocError, match="schedule_start_s"):
        load_dataset(tmp_path)
