"""The acoustic chain's decisions follow from the recording (issue 19), on recordings made by
pyroomacoustics (tests/foreign/room.py), which shares nothing with hippoloc's simulator:

- the direct-path detector is chosen from the correlation's side peak, with bursts on both
  sides of the decision and near it, and the summary says which ran and why;
- xcorr takes the highest cross-correlation peak (its earliest peaks are cross terms);
- the drift tracker refuses a drift no pair of crystals has, and says so (either side of the
  bound);
- the burst hint blames the burst only where the burst match says it is not in the recording.
"""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("pyroomacoustics", reason="pyroomacoustics is part of the test extras")

from foreign.room import Room, burst_family, make_room_recording  # noqa: E402
from hippoloc.acoustic import chain  # noqa: E402
from hippoloc.acoustic.bursts import BURST_MATCH_MIN  # noqa: E402
from hippoloc.acoustic.tdoa import (RAW_SIDE_PEAK_MARGIN, ExtractorStats, TdoaSettings,  # noqa: E402
                                    fft_size, side_peak_ratio)
from hippoloc.cli import main  # noqa: E402
from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402
from hippoloc.localization.replay import replay, summarize  # noqa: E402

FS = 117000
ROOM = Room(size_m=(2.4, 2.4, 1.0))
START = (0.3 * 2.4, 0.3 * 2.4)


def _side(b):
    win = fft_size(2 * b.size)
    return side_peak_ratio(np.abs(np.fft.rfft(b, win)) ** 2, win)


def test_side_peak_ratio_of_known_shapes():
    """A tone's autocorrelation has side peaks of nearly its main peak's height; white noise
    none to speak of; a chirp few; and the measure is scale-free."""
    t = np.arange(4000) / FS
    tone = np.sin(2 * np.pi * 10e3 * t) * np.hanning(t.size)
    assert _side(tone) > 0.9 and np.isclose(_side(5 * tone), _side(tone))
    noise = np.random.default_rng(0).standard_normal(4000)
    assert _side(noise) < 0.1
    chirp = burst_family("chirp", FS, 0.03, np.random.default_rng(0), f0=5e3, f1=40e3)
    assert _side(chirp) < 0.2


@pytest.mark.parametrize("width", [0.3, 0.35, 0.4, 0.6])
def test_the_detector_follows_the_bursts_correlation_on_both_sides_of_the_decision(tmp_path, width):
    """JONSWAP-like bursts whose side peaks fall on both sides of RAW_SIDE_PEAK_MARGIN x
    peak_fraction (0.35) and near it (width 0.3: 0.50, 0.35: 0.41, 0.4: 0.33-0.35, 0.6: 0.33):
    the detector that ran is the one the side peak asks for, and in an anechoic tank every one
    gives sub-centimetre positions in known mode (a decision near its threshold changes the
    cost, never the answer)."""
    burst = burst_family("jonswap", FS, 0.075, np.random.default_rng(1), width=width)
    make_room_recording(tmp_path, ROOM, burst, duration_s=4.0, seed=1)
    ds = load_dataset(tmp_path)
    r = replay(ds, start_near=START)
    s = summarize(r, ds.truth())
    side = _side(burst)
    threshold = RAW_SIDE_PEAK_MARGIN * TdoaSettings().peak_fraction
    assert r.acoustic["detector"] == ("envelope" if side >= threshold else "raw")
    assert np.isclose(r.acoustic["detector_side_peak"], side, atol=0.01)   # the file is 16-bit
    assert r.acoustic["detector_envelope_from_side_peak"] == pytest.approx(threshold)
    assert s["rmse_m"] < 0.01 and s["p95_m"] < 0.015, s


def test_xcorr_takes_the_highest_peak_in_a_reverberant_room(tmp_path):
    """Walls 0.5, a blind schedule: the cross-correlation's earliest peak above half is a cross
    term (the direct path of one slot against a reflection in the other); the highest peak is
    the direct pair. The old default (earliest) is kept as an option and is far worse here."""
    room = Room(size_m=(3.0, 2.5, 1.5), walls=0.5, surface=-0.9)
    burst = burst_family("jonswap", FS, 0.075, np.random.default_rng(2), width=0.5)
    info = make_room_recording(tmp_path, room, burst, duration_s=4.0, seed=2)
    ds = load_dataset(tmp_path)
    start = (0.9, 0.75)
    highest = summarize(replay(ds, start_near=start, tdoa_settings=TdoaSettings(mode="xcorr")), ds.truth())
    assert highest["rmse_m"] < 0.05, highest
    # the earliest peak's TDOAs are so far off that no assignment's position is near the start
    # (0.81 m and 1.03 m from it): the schedule cannot be told, one clear error (before the
    # schedule fit was robust, a run 2x worse than the highest peak's)
    with pytest.raises(HippolocError, match="the start position given does not decide it"):
        replay(ds, start_near=start, tdoa_settings=TdoaSettings(mode="xcorr", xcorr_direct_path=True))
    # told who sends first, it runs, and far worse
    manifest = tmp_path / "dataset.toml"
    manifest.write_text(manifest.read_text().replace("[audio]\n", f'[audio]\nfirst_beacon = "{info["first_beacon"]}"\n'))
    earliest = summarize(replay(load_dataset(tmp_path), tdoa_settings=TdoaSettings(mode="xcorr", xcorr_direct_path=True)),
                         ds.truth())
    assert earliest["rmse_m"] > 2 * highest["rmse_m"], (highest, earliest)


@pytest.mark.parametrize("drift_ppm,beyond", [(150.0, False), (-150.0, False), (450.0, True)])
def test_the_drift_tracker_follows_a_crystal_and_not_what_no_crystal_does(tmp_path, capsys, drift_ppm, beyond):
    """A receiver at rest, anechoic: a drift of +-150 ppm (within the +-200 ppm two crystals
    allow) is found within 5 ppm in 20 s; one of 450 ppm leaves the tracked period at the bound,
    never beyond, and replay says so in one line (a warning, or in its error) and fails."""
    burst = burst_family("chirp", FS, 0.075, np.random.default_rng(3))
    make_room_recording(tmp_path, ROOM, burst, duration_s=20.0, seed=3, drift_ppm=drift_ppm, speed=0.0)
    if not beyond:
        r = replay(load_dataset(tmp_path), start_near=START)
        a = r.acoustic
        assert a["clock_closures_implausible"] == 0 and a["clock_closures_at_bound"] == 0, a
        assert abs(a["clock_drift_ppm"] - drift_ppm) < 5, a
        return
    code = main(["replay", str(tmp_path), "--start-near", *map(str, START)])
    said = [ln for ln in capsys.readouterr().err.splitlines() if "200 ppm bound" in ln]
    # an error (2: no usable TDOAs, the tracker at its bound), or the run's integrity not held
    # (3: 79 % of the TDOAs poor, just under the hint's 80 %, and 38 cm off): never exit 0
    assert len(said) == 1 and code in (2, 3)


def test_the_burst_hint_blames_the_burst_only_where_it_is_not_in_the_recording(tmp_path):
    """Below BURST_MATCH_MIN the configured burst is named as the suspect; at or above it (near
    it too) the hint says the burst is there and the arrivals failed."""
    burst = burst_family("chirp", FS, 0.075, np.random.default_rng(4))
    make_room_recording(tmp_path, ROOM, burst, duration_s=1.0, seed=4)
    ds = load_dataset(tmp_path)
    poor = ExtractorStats(tdoas=50, poor=48)
    blame = chain.burst_hint(ds, TdoaSettings(), poor, BURST_MATCH_MIN * 0.99)
    assert "does not stand out" in blame and "burst_file" in blame
    for match in (BURST_MATCH_MIN, BURST_MATCH_MIN * 1.01, 6.0):
        there = chain.burst_hint(ds, TdoaSettings(), poor, match)
        assert "is in the recording" in there and "does not stand out" not in there
    # the drift tracker at its bound: the slot length, the sample rate or a beacon's position
    # (biased TDOAs drive it there too: tests/test_fusion.py's wrong beacon)
    bound = chain.burst_hint(ds, TdoaSettings(), ExtractorStats(tdoas=50, poor=48, closures=10, closures_at_bound=9), 6.0)
    assert "ppm bound" in bound and "slot_s" in bound and "acoustic.beacons' positions" in bound
    assert chain.burst_hint(ds, TdoaSettings(), ExtractorStats(tdoas=50, poor=30), 0.5) == ""  # most are good
    assert chain.burst_hint(ds, TdoaSettings(mode="xcorr"), poor, 0.5) == ""


def test_the_first_beacon_error_does_not_ask_for_what_was_given(tmp_path, capsys):
    """A recording with no bursts in it: the first-beacon search fails for too few good TDOAs;
    the message says so with the counts, and suggests --start-near only where it was not
    given."""
    burst = burst_family("chirp", FS, 0.075, np.random.default_rng(5))
    make_room_recording(tmp_path, ROOM, burst, duration_s=3.0, seed=5, snr_db=-40.0)
    assert main(["replay", str(tmp_path), "--tdoa-mode", "xcorr", "--start-near", "0.7", "0.7"]) == 2
    err = capsys.readouterr().err
    assert "too few good TDOAs" in err and "--start-near" not in err and len(err.splitlines()) == 1
    assert main(["replay", str(tmp_path), "--tdoa-mode", "xcorr"]) == 2
    err = capsys.readouterr().err
    assert "--start-near" in err or "which beacon sends first" in err


def test_the_family_generator_keeps_its_physics(tmp_path):
    """The generator itself: the direct path arrives where distance / c says (pyroomacoustics'
    delay taken out), and a pressure-release surface inverts the first surface image."""
    from foreign.room import C_WATER, room_rir

    room = Room(size_m=(3.0, 2.0, 1.0), walls=0.5, surface=-0.9, max_order=1)
    src, mic = np.array([0.5, 0.5, 0.3]), np.array([2.0, 1.2, 0.5])
    rir, lag = room_rir(room, src, mic, FS)
    kd = int(round(np.linalg.norm(src - mic) / C_WATER * FS + lag))
    # nothing before the direct path but the fractional-delay filter's own ringing (lag taps)
    assert np.abs(rir[:kd - lag - 1]).max() < 0.01 * np.abs(rir).max()
    assert rir[kd - 1:kd + 2].max() > 0.5 * np.abs(rir).max()        # the direct path, upright
    image = src * np.array([1, 1, -1])                 # mirrored in the surface (z = 0)
    k = int(round(np.linalg.norm(image - mic) / C_WATER * FS + lag))
    assert rir[k - 1:k + 2][np.argmax(np.abs(rir[k - 1:k + 2]))] < 0
    anechoic = dataclasses.replace(room, walls=None)
    r0, _ = room_rir(anechoic, src, mic, FS)
    assert abs(r0[k]) < 0.05 * np.max(np.abs(r0))


def test_a_tdoa_is_stamped_at_the_bursts_energy_centroid(tmp_path):
    """A correlation peak measures the delay averaged over the burst's energy: for a receiver
    whose range changes during a 75 ms burst (continuously, sample by sample, not the fixed
    position per burst of the room generators), the matched filter's peak is the delay at the
    burst's energy centroid, not at its start; the extractor stamps its TDOAs there."""
    from foreign.acoustic import sinusoid_burst

    b = sinusoid_burst(FS, 0.075, np.random.default_rng(1))
    n = np.arange(b.size + 4000)
    alpha = 0.3 / 1482.0                      # a 0.3 m/s range rate, in samples per sample
    tau = 500.0 + alpha * n                   # the delay at each received sample
    y = np.interp(n - tau, np.arange(b.size), b, left=0.0, right=0.0)
    size = 1 << 15
    r = np.fft.irfft(np.fft.rfft(y, size) * np.conj(np.fft.rfft(b, size)), size)
    k = int(np.argmax(r))
    peak = k + 0.5 * (r[k - 1] - r[k + 1]) / (r[k - 1] - 2 * r[k] + r[k + 1])
    energy = b ** 2
    centroid = float(np.sum(np.arange(b.size) * energy) / energy.sum())
    at_centroid = 500.0 + alpha * (500.0 + centroid)
    at_start = 500.0 + alpha * 500.0
    assert abs(peak - at_centroid) < 0.02 < 0.5 < abs(peak - at_start)

    make_room_recording(tmp_path, ROOM, b, duration_s=1.0, seed=1)
    ex = chain.make_extractor(load_dataset(tmp_path), TdoaSettings(), 1482.0)
    for _ in ex.run():
        pass
    assert ex.centroid_s == pytest.approx(centroid / FS, rel=1e-3)


def test_the_blind_phase_holds_in_a_tank_with_walls_095(tmp_path):
    """pyroomacoustics, the thesis' 4 x 3 x 1.5 m tank with walls 0.95 and its 75 ms burst in
    gapless slots: the phase found is the first direct path (within 0.3 ms of the true slot
    start plus the nearest beacon's delay); the earliest peak above half within one delay
    spread of the strongest (a reflection 6.5 ms after the first direct path) was 5.5 ms late
    there and the replay 90 cm off."""
    from foreign.acoustic import sinusoid_burst

    room = Room(size_m=(4.0, 3.0, 1.5), walls=0.95, surface=-0.95)
    burst = sinusoid_burst(FS, 0.075, np.random.default_rng(1))
    info = make_room_recording(tmp_path, room, burst, duration_s=3.0, seed=1)
    ex = chain.make_extractor(load_dataset(tmp_path), TdoaSettings(), 1482.0)
    for _ in ex.run():
        pass
    from foreign.room import receiver_path

    p = receiver_path(room, np.array([0.0]), 0.1)[0]
    nearest = np.min(np.linalg.norm(room.beacons() - p, axis=1)) / 1482.0
    expect = (info["schedule_start_s"] + nearest) % 0.075
    assert abs((ex.phase - expect + 0.0375) % 0.075 - 0.0375) < 3e-4, (ex.phase, expect)
