"""The acoustic chain: sound speed, bursts, the TDOA model, the simulator, extraction and
replay, and its bad inputs."""


import numpy as np
import pytest
import soundfile

from hippoloc.acoustic.bursts import autocorrelation_stats, make_burst
from hippoloc.acoustic.model import TdoaModel
from hippoloc.acoustic.simulate import AcousticSimSettings, image_sources, simulate_acoustic
from hippoloc.acoustic.sound_speed import air_sound_speed, estimate_sound_speed, water_sound_speed
from hippoloc.acoustic.tdoa import TdoaSettings
from hippoloc.cli import main
from hippoloc.dataset import load_dataset
from hippoloc.errors import HippolocError
from hippoloc.localization.replay import replay, summarize


def test_sound_speed_formulas():
    assert water_sound_speed(20.0) == pytest.approx(1482.4, abs=0.5)
    assert water_sound_speed(10.0) < water_sound_speed(20.0) < water_sound_speed(20.0, 35.0)
    assert air_sound_speed(20.0) == pytest.approx(343.2, abs=0.3)


def test_sound_speed_from_tdoas():
    rng = np.random.default_rng(0)
    dd = rng.uniform(-2, 2, 200)
    c, se = estimate_sound_speed(dd, dd / 1490.0 + 2e-6 * rng.standard_normal(200))
    assert abs(c - 1490.0) < 4 * se and se < 1.0


def test_burst_designs():
    fs = 117e3
    th = autocorrelation_stats(make_burst("thesis", fs, 0.03, 1), fs)
    wb = autocorrelation_stats(make_burst("wideband", fs, 0.03, 1), fs)
    assert th.mainlobe_s > 4 * wb.mainlobe_s            # the narrow burst's peak is much wider
    assert th.mainlobe_s * 1482 > 0.2 > wb.mainlobe_s * 1482   # > 20 cm of path vs < 20 cm
    np.testing.assert_array_equal(make_burst("wideband", fs, 0.03, 5), make_burst("wideband", fs, 0.03, 5))


def test_tdoa_model_gradient_and_particles():
    B = np.array([[0.5, 0.3, 0.3], [3.5, 0.3, 0.3], [3.5, 2.1, 0.3], [0.5, 2.1, 0.3]])
    m = TdoaModel(B, 1482.0, 3)
    x = np.array([1.7, 1.0, 0.6])
    eps = 1e-6
    num = np.array([(m.tdoa(x + eps * e, 0, 2) - m.tdoa(x - eps * e, 0, 2)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(m.gradient(x, 0, 2), num, rtol=1e-6)
    pair = m.pair(0, 2, 2e-6)
    X = np.random.default_rng(0).uniform(0.2, 2.0, (3, 50))
    e2, sig = np.empty((1, 50)), np.empty((1, 50))
    pair.particle_residuals(X, np.array([1e-4]), np.array([0]), e2, sig)
    np.testing.assert_allclose(e2[0], ((1e-4 - m.tdoa(X.T, 0, 2)) / 2e-6) ** 2, rtol=1e-8)


def test_image_sources_have_signed_reflections():
    pos, g = image_sources([1.0, 1.0, 0.3], (4.0, 2.4, 1.2), 3.0, 0.9, -0.95, 0.9)
    d = np.linalg.norm(pos - [1.0, 1.0, 0.3], axis=1)
    assert g[np.argmin(d)] == 1.0                           # the direct path
    surface = np.flatnonzero(np.all(np.isclose(pos, [1.0, 1.0, -0.3]), axis=1))
    floor = np.flatnonzero(np.all(np.isclose(pos, [1.0, 1.0, 2.1]), axis=1))
    assert g[surface] == pytest.approx(-0.95) and g[floor] == pytest.approx(0.9)


def _sim(tmp_path, name, **kw):
    return simulate_acoustic(tmp_path / name, AcousticSimSettings(**kw))


def _run(d, **kw):
    ds = load_dataset(d)
    return summarize(replay(ds, **kw), ds.truth())


def test_water_50khz_without_reverberation_reaches_10mm(tmp_path):
    s = _run(_sim(tmp_path, "w", sample_rate_hz=50e3, duration_s=12, seed=3))
    assert s["rmse_m"] <= 0.010, s     # the integer-lag round-off alone is 35 mm


def test_air_47khz_reaches_5mm(tmp_path):
    # with the CLI's process model for audio (constant velocity): 2.2 mm. The random walk lags
    # the moving receiver: 5.2 mm since TDOAs are stamped at the bursts' energy centroid (4.5
    # mm before, when the early stamp at the slot start happened to offset that lag)
    s = _run(_sim(tmp_path, "a", medium="air", duration_s=12, seed=3), process="constant_velocity")
    assert s["rmse_m"] <= 0.005, s


@pytest.fixture(scope="module")
def reverb_water(tmp_path_factory):
    return simulate_acoustic(tmp_path_factory.mktemp("rev") / "r", AcousticSimSettings(reverb=True, duration_s=6, seed=5))


def test_reverberant_tank_with_the_recommended_burst(reverb_water):
    s = _run(reverb_water)
    assert s["p95_m"] <= 0.10, s
    assert s["filter_restarts"] == 0


def test_thesis_chain_in_the_reverberant_tank_flags_its_tdoas(reverb_water):
    # cross-correlation of consecutive slots: the reflections merge with the direct path
    s = _run(reverb_water, tdoa_settings=TdoaSettings(mode="xcorr", direct_path=False))
    known = _run(reverb_water)
    assert s["tdoas_poor"] > 0.5 * s["tdoas"], s
    assert known["p95_m"] < s.get("p95_m", np.inf)


def test_clock_drift_does_not_accumulate(tmp_path):
    d = _sim(tmp_path, "drift", sample_rate_hz=50e3, duration_s=150, drift_ppm=20, seed=6)
    ds = load_dataset(d)
    r = replay(ds)
    s = summarize(r, ds.truth())
    assert abs(s["clock_drift_ppm"] - 20) < 5, s
    t, x, _ = r.arrays()
    truth = ds.truth()
    err = np.hypot(x[:, 0] - np.interp(t, truth["t_s"], truth["x_m"]),
                   x[:, 1] - np.interp(t, truth["t_s"], truth["y_m"]))
    first, last = err[(t > 5) & (t < 40)], err[t > 115]
    assert np.sqrt(np.mean(last**2)) < max(1.5 * np.sqrt(np.mean(first**2)), 0.006)


def test_schedule_found_without_the_controller_log(tmp_path, capsys):
    d = _sim(tmp_path, "auto", sample_rate_hz=50e3, duration_s=10, seed=8)
    text = (d / "dataset.toml").read_text()
    lines = [l for l in text.splitlines() if not l.startswith("schedule_start_s")]
    (d / "dataset.toml").write_text("\n".join(lines) + "\n")
    ds = load_dataset(d)
    assert ds.audio.schedule_start_s is None           # found from the signal envelope
    s = summarize(replay(ds), ds.truth())
    assert s["rmse_m"] < 0.01, s
    # Without who sent first, a rectangle of beacons is ambiguous (a half-cycle shift mirrors
    # the receiver through the centre): a clear error, not a mirrored track ...
    (d / "dataset.toml").write_text("\n".join(l for l in lines if not l.startswith("first_beacon")) + "\n")
    _err(["replay", d], "cannot tell from the recording which beacon sends first", capsys)
    # ... unless a start position tells the two apart: this receiver starts 0.17 m from the
    # tank's centre, where the assignments' positions lie within 0.35 m of each other, so a
    # start given to 5 cm decides, one given to 0.36 m is a clear error (not a coin toss: the
    # nearest was 0.41 m away against 0.41 m, and the pick was luck)
    truth = ds.truth()
    near = (truth["x_m"][0] + 0.04, truth["y_m"][0] - 0.03)
    s = summarize(replay(load_dataset(d), start_near=near), truth)
    assert s["rmse_m"] < 0.01, s
    rough = (truth["x_m"][0] - 0.3, truth["y_m"][0] + 0.2)
    with pytest.raises(HippolocError, match="the start position given does not decide it") as e:
        replay(load_dataset(d), start_near=rough)
    assert "--start-near" not in str(e.value)


def test_a_beacon_that_never_sends(tmp_path):
    d = _sim(tmp_path, "mute", sample_rate_hz=50e3, duration_s=12, seed=9)
    ds = load_dataset(d)
    sched = ds.tank.acoustic.schedule
    y, fs = soundfile.read(d / "audio.wav", dtype="float32")
    order = list(sched.order)
    shift = order.index(ds.audio.first_beacon)
    t0 = ds.audio.schedule_start_s
    for k in range(int(len(y) / fs / sched.slot_s) + 1):       # silence every slot of one beacon
        if order[(k + shift) % len(order)] == "A3":
            a = int((t0 + k * sched.slot_s) * fs)
            y[max(a - 50, 0): a + int((sched.burst_duration_s + 0.004) * fs)] = 0.0
    soundfile.write(d / "audio.wav", y, int(fs), subtype="PCM_16")
    s = _run(d)
    assert s["slots_silent"] >= 30
    assert s["rmse_m"] < 0.02, s


def test_cli_simulate_acoustic_and_burst(tmp_path, capsys):
    assert main(["simulate", "acoustic", str(tmp_path / "d"), "--fs", "50000", "--duration", "4"]) == 0
    assert main(["replay", str(tmp_path / "d"), "--no-progress", "--summary-json", str(tmp_path / "s.json")]) == 0
    assert "rmse_m" in (tmp_path / "s.json").read_text()
    assert main(["burst", "--fs", "117000"]) == 0
    out = capsys.readouterr().out
    assert "thesis" in out and "wideband" in out and "main lobe" in out


@pytest.fixture
def small(tmp_path):
    return _sim(tmp_path, "s", sample_rate_hz=50e3, duration_s=4, seed=2)


def _err(args, pattern, capsys):
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and pattern in err, err


def test_bad_audio_inputs(small, tmp_path, capsys):
    wav = small / "audio.wav"
    y, fs = soundfile.read(wav, dtype="float32")
    out = tmp_path / "e.csv"

    soundfile.write(wav, np.clip(y * 50, -1, 1), int(fs), subtype="PCM_16")       # clipped
    _err(["replay", small, "--out", out], "every slot is clipped", capsys)
    soundfile.write(wav, np.zeros_like(y), int(fs), subtype="PCM_16")              # silent
    _err(["replay", small, "--out", out], "no usable TDOAs", capsys)
    soundfile.write(wav, y, int(fs), subtype="PCM_16")
    text = (small / "dataset.toml").read_text()
    (small / "dataset.toml").write_text(text.replace("sample_rate_hz = 50000.0", "sample_rate_hz = 48000.0"))
    _err(["replay", small, "--out", out], "sample rate 50000 Hz disagrees with the manifest's 48000 Hz", capsys)
    (small / "dataset.toml").write_text(text)
    with open(wav, "r+b") as f:
        f.truncate(wav.stat().st_size // 2)                                        # truncated
    _err(["replay", small, "--out", out], "truncated: the header declares", capsys)
    wav.write_bytes(b"RIFF\x00\x00\x00\x00WAVEnot a wav file at all")               # corrupt
    _err(["replay", small, "--out", out], "not a readable WAV file", capsys)
    wav.unlink()
    _err(["replay", small, "--out", out], "audio.path: names 'audio.wav', which does not exist", capsys)
    assert not out.exists()


def test_a_dataset_with_audio_and_em_fuses_both(tmp_path):
    from hippoloc.em.model import RssModel
    from hippoloc.rsscsv import format_row, rss_header

    d = _sim(tmp_path, "fused", sample_rate_hz=50e3, duration_s=10, seed=12)
    ds = load_dataset(d)
    truth = ds.truth()
    rss_model = RssModel.from_config(ds.tank.em, ds.tank.water, dims=3)
    rng = np.random.default_rng(0)
    t = np.arange(0.1, 9.9, 0.2)
    p = np.column_stack([np.interp(t, truth["t_s"], truth[c]) for c in ("x_m", "y_m", "z_m")])
    rss = rss_model.sample(p, rng)
    lines = [",".join(rss_header(ds.tank.em.ids))]
    lines += [format_row([tt, *r, *([30.0] * len(r))]) for tt, r in zip(t, rss)]
    (d / "rss.csv").write_text("\n".join(lines) + "\n")
    manifest = (d / "dataset.toml").read_text()
    (d / "dataset.toml").write_text(manifest.replace("[ground_truth]", '[rss]\npath = "rss.csv"\n\n[ground_truth]'))
    fused = load_dataset(d)
    r = replay(fused)
    s = summarize(r, fused.truth())
    assert r.rss_model is not None and r.tdoa_model is not None
    assert s["readings"] >= s["tdoas"] + len(t) - 1      # both kinds went into the filter
    assert s["rmse_m"] < 0.01, s


@pytest.mark.parametrize("subtype", ["PCM_16", "PCM_24", "FLOAT"])
def test_wav_reader_streams_any_channel_and_format(tmp_path, subtype):
    from hippoloc.acoustic.audio import open_wav

    x = (np.random.default_rng(1).standard_normal((30000, 3)) * 0.1).astype(np.float32)
    soundfile.write(tmp_path / "m.wav", x, 48000, subtype=subtype)
    rec = open_wav(tmp_path / "m.wav", channel=2, expected_rate_hz=48000)
    blocks = list(rec.iter_blocks(7000))
    assert [b.samples.size for b in blocks] == [7000] * 4 + [2000]
    assert blocks[1].t0_s == pytest.approx(7000 / 48000)
    tol = {"PCM_16": 1e-4, "PCM_24": 1e-6, "FLOAT": 0}[subtype]
    np.testing.assert_allclose(np.concatenate([b.samples for b in blocks]), x[:, 2], atol=tol)
    with pytest.raises(Exception, match="channel 3 does not exist"):
        open_wav(tmp_path / "m.wav", channel=3)
