"""EM readings of beacons, not of whatever else transmits (issue 11): captures of the 433 MHz
ISM band made by tests/foreign/iq.py (phase-accumulator CW beacons with oscillator phase noise,
continuous-phase 2-FSK key fobs 77 kHz wide at 4.8 kbaud, Manchester OOK sensors, the dongle's
8-bit quantizer), not by hippoloc's I/Q simulator."""

import collections
import shutil
from pathlib import Path

import numpy as np
import pytest

from foreign.iq import FC, FS, Fsk, Ook, make_capture
from hippoloc.config import load_tank_config
from hippoloc.dataset import load_dataset
from hippoloc.em.rss import RssExtractor
from hippoloc.iq import open_cu8
from hippoloc.localization.replay import replay

BUNDLED = Path(__file__).resolve().parents[1] / "datasets" / "em-rectangle-inside"
TANK = load_tank_config(BUNDLED / "tank.toml")
BEACONS = [b.frequency_hz for b in TANK.em.beacons]        # 433.90 ... 434.35 MHz


def _readings(d):
    rec = open_cu8(d / "capture.cu8", FS, FC)
    ex = RssExtractor(TANK.em)
    return [ex.process(b) for b in rec.iter_blocks(ex.block_samples(FS))]


def _count(readings, k):
    return collections.Counter(r.reasons[k] for r in readings)


def test_clean_beacons_and_weak_ones_are_read(tmp_path):
    for i, level in enumerate((-30, -60)):
        rs = _readings(make_capture(tmp_path / str(i), 1.0, BEACONS, [level, level - 1, level - 2, level - 3], seed=i))
        for k in range(4):
            assert _count(rs, k) == {"ok": 20}, (level, k, _count(rs, k))
            assert all(np.isfinite(r.rss_db[k]) for r in rs)


def test_interference_alone_gives_no_reading(tmp_path):
    """No beacon on: a key fob with one tone in B2's window, another at the edge of B3's, OOK
    sensors inside B1's and B4's windows. Before: valid readings with SNR up to 25 dB."""
    d = make_capture(tmp_path, 2.0, BEACONS, [None] * 4,
                     fsk=[Fsk(434.05e6 + 10e3, -30, [(0, 2)]), Fsk(434.25e6, -30, [(0.3, 0.9)])],
                     ook=[Ook(433.92e6, -30, [(0, 2)]), Ook(434.33e6, -35, [(0, 1)])], seed=1)
    rs = _readings(d)
    assert all(not r.valid.any() for r in rs), [r.reasons for r in rs if r.valid.any()]
    strong = [r for r in rs if (r.snr_db > 10).any()]
    assert strong and all(set(r.reasons) <= {"wide", "two tones", "unstable", "low snr"} for r in strong)


def test_beacon_readings_during_an_interference_burst_are_flagged(tmp_path):
    d = make_capture(tmp_path, 2.0, BEACONS, [-30, -35, -40, -45],
                     fsk=[Fsk(434.20e6 + 20e3, -38, [(0.5, 1.0)])], seed=2)
    rs = _readings(d)
    during = [r for r in rs if 0.5 <= r.t_s - 0.025 and r.t_s + 0.025 <= 1.0]
    outside = [r for r in rs if r.t_s + 0.025 <= 0.5 or r.t_s - 0.025 >= 1.0]
    assert len(during) >= 8
    assert all(r.reasons[2] != "ok" and np.isnan(r.rss_db[2]) for r in during)
    assert all(r.reasons[2] == "ok" for r in outside)
    assert all(r.reasons[k] == "ok" for r in rs for k in (0, 1, 3))   # the others untouched


def test_a_clipped_reading_is_rejected_for_every_beacon(tmp_path):
    d = make_capture(tmp_path, 2.0, BEACONS, [-30, -35, -40, -45], fsk=[Fsk(434.6e6, 0.5, [(0.5, 1.5)])], seed=3)
    rs = _readings(d)
    clipped = [r for r in rs if r.clipped_fraction > 1e-3]
    assert len(clipped) >= 18
    assert all(r.reasons == ("clipped",) * 4 and not r.valid.any() for r in clipped)
    assert all(r.valid.all() for r in rs if r.clipped_fraction == 0)


def test_no_estimate_from_interference_alone(tmp_path):
    d = tmp_path / "ds"
    make_capture(d, 2.0, BEACONS, [None] * 4,
                 fsk=[Fsk(434.05e6 + 10e3, -30, [(0, 2)])], ook=[Ook(433.92e6, -30, [(0, 2)])], seed=4)
    shutil.copy(BUNDLED / "tank.toml", d / "tank.toml")
    r = replay(load_dataset(d))
    assert r.estimates == [] and r.counters.readings_used == 0


def test_no_estimate_names_the_reasons_the_readings_were_flagged(tmp_path, capsys):
    """Issue 19: replay's refusal blamed "the SNR threshold" when the readings were wide, two-
    toned or unstable (interference, no beacon on): the one line now gives the counts by reason."""
    from hippoloc.cli import main

    d = tmp_path / "ds"
    make_capture(d, 2.0, BEACONS, [None] * 4,
                 fsk=[Fsk(434.05e6 + 10e3, -30, [(0, 2)])], ook=[Ook(433.92e6, -30, [(0, 2)])], seed=4)
    shutil.copy(BUNDLED / "tank.toml", d / "tank.toml")
    out = tmp_path / "e.csv"
    assert main(["replay", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and not out.exists()
    assert "no estimates" in err and "low snr" in err and any(w in err for w in ("wide", "two tones", "unstable"))


@pytest.mark.parametrize("seed", [5])
def test_the_floor_is_not_lifted_by_a_wide_burst_in_the_history(tmp_path, seed):
    """A wide transmitter filling B1's window for 0.4 s of 2 s: the noise floor tracked over
    readings stays where it was, so B1's SNR during the burst stays what it was (a per-reading
    median floor dropped it by about 5 dB); the readings are flagged all the same."""
    d = make_capture(tmp_path, 2.0, BEACONS, [-40, -35, -40, -45], seed=seed,
                     fsk=[Fsk(433.90e6 + 8e3, -45, [(0.8, 1.2)], deviation_hz=20e3, baud=40e3)])
    rs = _readings(d)
    during = [r for r in rs if 0.8 <= r.t_s - 0.025 and r.t_s + 0.025 <= 1.2]
    assert all(r.reasons[0] == "wide" for r in during)
    before = np.median([r.snr_db[0] for r in rs if r.t_s < 0.75])
    while_wide = np.median([r.snr_db[0] for r in during])
    assert abs(before - while_wide) < 1.0, (before, while_wide)


def test_rss_and_spectrum_commands(tmp_path, capsys):
    from hippoloc.cli import main

    d = tmp_path / "ds"
    make_capture(d, 1.0, BEACONS, [-30, None, -40, -45], fsk=[Fsk(434.05e6 + 10e3, -35, [(0, 1)])], seed=7)
    shutil.copy(BUNDLED / "tank.toml", d / "tank.toml")
    out = tmp_path / "rss.csv"
    assert main(["rss", str(d), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "B2: 0 of 20 readings valid" in text and "B1: 20 of 20 readings valid" in text
    lines = out.read_text().splitlines()
    assert lines[0] == "t_s,beacon,rss_db,snr_db,offset_hz,valid,reason,power_db"
    b2 = [l.split(",") for l in lines[1:] if l.split(",")[1] == "B2"]
    assert len(b2) == 20 and all(r[2] == "" and r[5] == "0" and r[6] in ("wide", "two tones") for r in b2)
    b1 = [l.split(",") for l in lines[1:] if l.split(",")[1] == "B1"]
    assert all(r[5] == "1" and abs(float(r[2]) + 30) < 1.5 and abs(float(r[4]) - 2.7e3) < 1.1e3 for r in b1)
    png = tmp_path / "wf.png"
    assert main(["spectrum", str(d), "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000
    # bad inputs: one line each, nothing written
    for args, msg in [(["rss", str(d), "--out", str(tmp_path)], "is a directory"),
                      (["rss", str(d), "--out", str(d / "tank.toml")], "the dataset itself"),
                      (["spectrum", str(d), "--plot", str(tmp_path / "x.xyz")], ".png, .pdf or .svg"),
                      (["spectrum", str(d), "--plot", str(png), "--fft-size", "1000"], "power of two"),
                      (["rss", str(BUNDLED.parent / "acoustic-reverb-water"), "--out", str(tmp_path / "a.csv")],
                       "no I/Q")]:
        capsys.readouterr()
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "a.csv").exists() and not (tmp_path / "x.xyz").exists()


def _gain_dataset(d, recorded_gain_db, manifest_gain_db, cal_gain_db=20.0):
    """A static receiver at (2.2, 1.0) whose beacons read the calibration's model RSS, the
    capture made at ``recorded_gain_db`` (so RSS higher by the tuner steps' difference), the
    manifest saying ``manifest_gain_db``."""
    from hippoloc.calibration.file import load_calibration, write_calibration
    from hippoloc.em.model import RssModel
    from hippoloc.em.tuner import tuner_gain_db
    import dataclasses

    cal = dataclasses.replace(load_calibration(BUNDLED / "true-model.toml"), receiver_gain_db=cal_gain_db)
    model = RssModel.from_config(TANK.em, TANK.water, cal, dims=2, plane_z_m=0.4)
    levels = model.h(np.array([2.2, 1.0])) + tuner_gain_db(recorded_gain_db) - tuner_gain_db(cal_gain_db)
    make_capture(d, 2.0, BEACONS, list(levels), noise_dbfs=-75, seed=8,
                 extra_manifest='calibration = "cal.toml"', iq_extra=f"gain_db = {manifest_gain_db}")
    shutil.copy(BUNDLED / "tank.toml", d / "tank.toml")
    write_calibration(d / "cal.toml", cal)
    (d / "truth.csv").write_text("t_s,x_m,y_m,z_m\n0,2.2,1.0,0.4\n2,2.2,1.0,0.4\n")
    text = (d / "dataset.toml").read_text()
    (d / "dataset.toml").write_text(text.replace("[estimation]", '[ground_truth]\npath = "truth.csv"\n\n[estimation]'))
    return d


def test_a_replay_at_another_gain_is_compensated(tmp_path, capsys):
    """Calibrated at 20 dB (the R820T runs 20.7), recorded at 30 dB (29.7): the RSS are 9 dB
    higher. With the gain in the manifest the calibration's Gamma moves by the tuner steps and
    the position is right; told the wrong gain, it is not."""
    from hippoloc.cli import main
    from hippoloc.localization.replay import summarize

    right = load_dataset(_gain_dataset(tmp_path / "a", 30.0, 30.0))
    wrong = load_dataset(_gain_dataset(tmp_path / "b", 30.0, 20.0))
    s_right = summarize(replay(right), right.truth())
    s_wrong = summarize(replay(wrong), wrong.truth())
    assert s_right["rmse_m"] < 0.05, s_right
    assert s_wrong["rmse_m"] > 4 * s_right["rmse_m"], (s_wrong["rmse_m"], s_right["rmse_m"])
    # a gain no tuner has: one line
    bad = _gain_dataset(tmp_path / "c", 30.0, 80.0)
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "gain_db" in err and len(err.strip().splitlines()) == 1
    bad = _gain_dataset(tmp_path / "d", 30.0, 30.0)
    text = (bad / "cal.toml").read_text().replace("receiver_gain_db = 20.0", "receiver_gain_db = 45.0e3")
    (bad / "cal.toml").write_text(text)
    assert main(["replay", str(bad)]) == 2
    assert "receiver_gain_db" in capsys.readouterr().err


@pytest.mark.parametrize("key,value,msg", [
    ("sample_rate_hz", "0", "must be > 0"),
    ("sample_rate_hz", "-2048000", "must be > 0"),
    ("sample_rate_hz", "2048", "looks like kHz"),
    ("sample_rate_hz", "1024000", "em.receiver.sample_rate_hz is 2.048e+06"),
    ("center_frequency_hz", "433.75", "looks like MHz"),
    ("center_frequency_hz", "433750", "looks like kHz"),
    ("center_frequency_hz", "434.2e6", "434.200000 MHz but the tank's em.receiver.center_frequency_hz is 433.750000"),
])
def test_a_recording_that_does_not_match_the_tank_is_one_line(tmp_path, capsys, key, value, msg):
    """Before: ZeroDivisionError, 'generator raised StopIteration', ValueError tracebacks, or
    exit 0 with the beacons read in the wrong bins."""
    import re

    from hippoloc.cli import main

    d = make_capture(tmp_path, 0.2, BEACONS, [-30, -35, -40, -45], seed=9)
    shutil.copy(BUNDLED / "tank.toml", d / "tank.toml")
    text = (d / "dataset.toml").read_text()
    (d / "dataset.toml").write_text(re.sub(rf"{key} = .*", f"{key} = {value}", text))
    assert main(["replay", str(d)]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("value,msg", [("0", "must be > 0"), ("117", "looks like kHz"), ("5e7", "above")])
def test_an_audio_rate_by_mistake_is_one_line(tmp_path, value, msg):
    import re

    from foreign.acoustic import make_recording
    from hippoloc.errors import HippolocError

    make_recording(tmp_path, duration_s=0.5, seed=1)
    text = (tmp_path / "dataset.toml").read_text()
    (tmp_path / "dataset.toml").write_text(re.sub(r"sample_rate_hz = .*", f"sample_rate_hz = {value}", text))
    with pytest.raises(HippolocError, match=msg):
        load_dataset(tmp_path)


@pytest.mark.parametrize("tuner_offset_hz", [0.0, 500.0, 1000.0, 2700.0, -3900.0])
def test_offset_hz_is_interpolated_between_bins(tmp_path, tuner_offset_hz):
    """offset_hz is the peak's offset from the beacon's nominal frequency, not a whole number of
    2 kHz bins: on the independent synthesizer's tones, within 150 Hz (0.075 bin) of the true
    offset, at a bin centre, a quarter, half a bin off and further (issue 19)."""
    rs = _readings(make_capture(tmp_path, 0.5, BEACONS, [-30, -35, -40, -45],
                                tuner_offset_hz=tuner_offset_hz, seed=5))
    off = np.array([r.offset_hz for r in rs])
    assert np.all(np.abs(off - tuner_offset_hz) < 150), (tuner_offset_hz, off.mean(axis=0))


def test_rejected_readings_show_the_power_that_was_there(tmp_path):
    """`hippoloc rss`: an FSK key fob in B3's window flags its readings (rss_db empty, as the
    filters take it) while power_db shows what was in the channel; a beacon that is off is
    "low snr" with the channel's noise as its power (issue 19)."""
    import csv

    from hippoloc.cli import main

    d = make_capture(tmp_path / "ds", 1.0, BEACONS, [-30, -35, -40, None],
                     fsk=[Fsk(434.20e6 + 20e3, -38, [(0.0, 1.0)])], seed=6)
    shutil.copy(BUNDLED / "tank.toml", d / "tank.toml")
    assert main(["rss", str(d), "--out", str(tmp_path / "rss.csv")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "rss.csv")))
    flagged = [r for r in rows if r["valid"] == "0" and r["reason"] != "low snr"]
    assert flagged and all(r["rss_db"] == "" and r["power_db"] != "" for r in flagged)
    assert all(-60 < float(r["power_db"]) < -20 for r in flagged)
    ok = [r for r in rows if r["valid"] == "1"]
    assert ok and all(abs(float(r["power_db"]) - float(r["rss_db"])) < 1e-3 for r in ok)
    off = [r for r in rows if r["beacon"] == "B4"]
    assert all(r["reason"] == "low snr" and r["rss_db"] == "" and float(r["power_db"]) < -65 for r in off)


@pytest.mark.parametrize("rel_db,baud,max_valid,max_err_db", [
    (-20.0, 4800.0, 20, 0.1),       # weak: every reading kept, barely moved
    (-12.0, 300.0, 20, 0.3),
    (0.0, 9600.0, 0, 0.0),          # as strong as the beacon: fast keying flagged ...
    (0.0, 1200.0, 2, 2.0),
    (0.0, 300.0, 14, 2.0),          # ... but for the slowest keying: most pass, bounded
])
def test_a_co_channel_fsk_is_caught_or_its_error_bounded(tmp_path, rel_db, baud, max_valid, max_err_db):
    """Issue 19: an FSK key fob with one tone 300 Hz from B3's carrier, for 1 s. Readings it
    moves are flagged (unstable: its keying changes the channel's power from segment to
    segment); what still passes is bounded: at equal power and 300 baud 12 of 20 readings pass
    within 2 dB (keying slower than the segments: not caught), 0.3 dB at -12 dB, 0.1 dB at
    -20 dB; at equal power 1 of 20 passes at 1200 baud (1.9 dB), none at 9600."""
    level = -40.0
    d = make_capture(tmp_path, 2.0, BEACONS, [-30, -35, level, -45],
                     fsk=[Fsk(BEACONS[2] + 38.5e3 + 300.0, level + rel_db, [(0.5, 1.5)], baud=baud)], seed=7)
    rs = _readings(d)
    during = [r for r in rs if 0.5 <= r.t_s - 0.025 and r.t_s + 0.025 <= 1.5]
    valid = [r for r in during if np.isfinite(r.rss_db[2])]
    assert len(during) == 20 and len(valid) <= max_valid, [r.reasons[2] for r in during]
    assert all(abs(r.rss_db[2] - level) <= max_err_db for r in valid), [r.rss_db[2] for r in valid]
    assert all(r.reasons[2] in ("unstable", "wide", "two tones") for r in during if not np.isfinite(r.rss_db[2]))
