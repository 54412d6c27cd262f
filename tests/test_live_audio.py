"""The live microphone path against a fake input stream (sounddevice's callback interface) that
plays a recording, with overflows, a full queue and a stall; live acoustic localization of the
bundled dataset through replay's pipeline, recorded while it runs."""

import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from hippoloc.config import AcousticReceiver, load_tank_config
from hippoloc.drivers.fake_microphone import FakeInputStream
from hippoloc.drivers.microphone_source import MicrophoneSource, open_input_stream
from hippoloc.errors import HippolocError
from hippoloc.localization.live_inputs import arrival_order

from conftest import REPO

BUNDLED = REPO / "datasets" / "acoustic-reverb-water"
# where the bundled recording's receiver starts (its truth.csv): near the tank's centre, where the
# rectangle's assignments crowd within 0.35 m of each other, a start given to 0.7 m cannot tell
# them apart (chain.find_shift)
BUNDLED_START = (1.85, 1.11)


def _collect(src):
    return list(src.blocks())


def test_overflows_are_counted_and_filled_with_silence():
    fs, bs = 48000.0, 1024
    x = np.random.default_rng(0).uniform(-0.5, 0.5, 40 * bs).astype(np.float32)
    src = MicrophoneSource(AcousticReceiver(sample_rate_hz=fs), block_frames=bs,
                           stream_factory=lambda cb, n: FakeInputStream(x, fs, cb, n, drop_every=5, speed=20))
    blocks = _collect(src)
    out = np.concatenate([b.samples for b in blocks])
    # buffers 5, 10, ..., 40 were lost; the last one has nothing after it, so 7 show as overflows
    assert src.stats.overflows == 7
    assert src.stats.lost_frames == 7 * bs
    assert out.size == 39 * bs                        # the sample clock never skipped
    lost = np.zeros(out.size, bool)
    for k in range(4, 39, 5):
        lost[k * bs:(k + 1) * bs] = True
    assert np.array_equal(out[~lost], x[:out.size][~lost]) and not out[lost].any()
    t = np.array([b.t0_s for b in blocks])
    n = np.cumsum([0] + [b.samples.size for b in blocks[:-1]])
    assert np.allclose(t - t[0], n / fs)              # time stamps follow the sample clock


def test_overflows_without_adc_times_are_sized_by_the_clock():
    fs, bs = 48000.0, 1024
    x = np.ones(30 * bs, np.float32)
    src = MicrophoneSource(AcousticReceiver(sample_rate_hz=fs), block_frames=bs,
                           stream_factory=lambda cb, n: FakeInputStream(x, fs, cb, n, drop_every=6, adc_times=False))
    out = np.concatenate([b.samples for b in _collect(src)])
    assert src.stats.overflows == 4                   # buffers 6, 12, 18, 24 (30 has nothing after it)
    assert out.size == 29 * bs and src.stats.lost_frames == 4 * bs
    assert (out == 0).sum() == 4 * bs


def test_a_slow_consumer_loses_blocks_not_the_clock():
    fs, bs = 48000.0, 512
    x = np.ones(60 * bs, np.float32)
    src = MicrophoneSource(AcousticReceiver(sample_rate_hz=fs), block_frames=bs, queue_blocks=2,
                           stream_factory=lambda cb, n: FakeInputStream(x, fs, cb, n, speed=10))
    total = 0
    for b in src.blocks():
        time.sleep(0.01)                              # slower than the 1 ms the buffers come in
        total += b.samples.size
    assert src.stats.overflows > 0
    assert total == 60 * bs                            # dropped buffers came out as silence
    assert src.stats.lost_frames == src.stats.overflows * bs


def test_a_stalled_input_is_one_clear_error():
    class Silent:
        def start(self):
            pass

        def stop(self):
            pass

        def close(self):
            pass

    src = MicrophoneSource(AcousticReceiver(), stream_factory=lambda cb, n: Silent(), stall_timeout_s=0.3)
    with pytest.raises(HippolocError, match="delivered nothing for 0.3 s"):
        _collect(src)


def test_sounddevice_missing_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "sounddevice", None)      # import fails as without PortAudio
    with pytest.raises(HippolocError, match="sounddevice is not usable.*libportaudio2"):
        open_input_stream(AcousticReceiver(), lambda *a: None, 1024)


def test_arrival_order_interleaves_live_sources_and_passes_errors_on():
    def slow(tag, n, dt):
        for k in range(n):
            time.sleep(dt)
            yield (tag, k)

    items = list(arrival_order(slow("a", 10, 0.03), slow("b", 3, 0.07)))
    assert items.index(("a", 0)) < items.index(("b", 0)) < items.index(("a", 4))   # as they come
    assert ("b", 2) in items
    assert ("a", 9) not in items                           # "b" ended first: so did the merge

    def failing():
        yield ("c", 0)
        raise HippolocError("unplugged")

    with pytest.raises(HippolocError, match="unplugged"):
        list(arrival_order(slow("a", 50, 0.01), failing()))


def test_live_acoustic_localizes_and_records_the_bundled_dataset(tmp_path):
    """The bundled reverberant dataset (117 kHz) through the live path in real time: no
    schedule start and no first beacon are known live, the rectangle's half-turn symmetry is
    resolved by a rough start position; the WAV recorded on the way equals the input."""
    from hippoloc.dataset import load_dataset
    from hippoloc.localization.live import localize_live
    from hippoloc.localization.live_inputs import LiveAudioRecording
    from hippoloc.recording.wav import WavRecorder
    import soundfile

    ds = load_dataset(BUNDLED)
    x = ds.audio.open(0).read_all()[: int(10 * 117000)]
    tank = ds.tank
    receiver = replace(tank.acoustic.receiver, sample_rate_hz=117000.0)
    # real time, as live: at 4x a loaded 2-core machine fell behind (19-36 of 552 blocks
    # overflowed under the full suite), which says nothing about the live path
    src = MicrophoneSource(receiver, block_frames=2048,
                           stream_factory=lambda cb, n: FakeInputStream(x, 117000.0, cb, n, speed=1))
    rec = LiveAudioRecording(src, WavRecorder(tmp_path / "audio.wav", 117000))
    estimates = []
    localize_live(tank, audio=rec, plane_depth_m=0.5, on_estimate=estimates.append, start_near=BUNDLED_START)
    rec.recorder.close()
    truth = ds.truth()
    t = np.array([e.t_s for e in estimates]) - src.t0_s          # back to the recording's time
    p = np.array([e.x for e in estimates])
    err = np.hypot(p[:, 0] - np.interp(t, truth["t_s"], truth["x_m"]),
                   p[:, 1] - np.interp(t, truth["t_s"], truth["y_m"]))[t > 1.0]
    assert len(estimates) > 100
    assert np.sqrt(np.mean(err ** 2)) < 0.02, np.sqrt(np.mean(err ** 2))
    assert src.stats.overflows == 0
    y, fs = soundfile.read(tmp_path / "audio.wav", dtype="float32")
    assert fs == 117000 and y.size == x.size - x.size % 2048
    assert np.max(np.abs(y - x[: y.size])) < 1e-4               # 16-bit PCM of the same audio


def test_live_acoustic_cli_bad_inputs(sim_inside, tmp_path, capsys, monkeypatch):
    from hippoloc.cli import main

    def err(args, pattern):
        assert main([str(a) for a in args]) == 2
        e = capsys.readouterr().err.strip()
        assert len(e.splitlines()) == 1 and pattern in e, e

    text = (sim_inside / "tank.toml").read_text()
    (tmp_path / "em-only.toml").write_text(text[:text.index("[acoustic]")])
    err(["localize", "--live", "--acoustic", "--tank", tmp_path / "em-only.toml"], "no [acoustic] section")
    monkeypatch.setitem(sys.modules, "sounddevice", None)
    err(["localize", "--live", "--acoustic", "--tank", sim_inside / "tank.toml"], "sounddevice is not usable")
    err(["localize", "--live", "--tank", BUNDLED / "tank.toml", "--fake-mic", sim_inside],
        "--fake-mic needs a dataset with audio")
    err(["localize", "--live", "--tank", BUNDLED / "tank.toml", "--fake-mic", BUNDLED, "--duration", "-1"],
        "--duration must be a finite number")
    # no autopilot: one line, and the recording directory is left without a recording
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    def err_after_info(args, pattern):       # the fake microphone says its rate first
        assert main([str(a) for a in args]) == 2
        e = capsys.readouterr().err.strip().splitlines()
        assert [x for x in e if "error" in x] == e[-1:] and pattern in e[-1], e

    rec = tmp_path / "rec"
    err_after_info(["localize", "--live", "--tank", BUNDLED / "tank.toml", "--fake-mic", BUNDLED, "--record", rec,
                    "--mavlink", f"udpout:127.0.0.1:{port}", "--wait", "0.5"], "no autopilot heartbeat")
    assert not rec.exists()
    (tmp_path / "a-file").write_text("")
    err_after_info(["localize", "--live", "--tank", BUNDLED / "tank.toml", "--fake-mic", BUNDLED,
                    "--record", tmp_path / "a-file", "--out", tmp_path / "e.csv"], "cannot record there")


def test_acoustic_receiver_config_is_checked(tmp_path, tank_text):
    from hippoloc.errors import HippolocError as E

    bad = tank_text.replace('[acoustic]\nchannel = 0', '[acoustic]\nchannel = 1')
    assert bad != tank_text
    (tmp_path / "t.toml").write_text(bad)
    with pytest.raises(E, match="acoustic.channel: channel 1 does not exist"):
        load_tank_config(tmp_path / "t.toml")
    ok = (tank_text.replace('device = ""', 'device = 2').replace('sample_rate_hz = 96000', 'sample_rate_hz = 192000')
          .replace('medium = "water"', 'medium = "air"'))
    (tmp_path / "t.toml").write_text(ok)
    r = load_tank_config(tmp_path / "t.toml").acoustic.receiver
    assert (r.device, r.sample_rate_hz, r.medium) == ("2", 192000.0, "air")
    (tmp_path / "t.toml").write_text(ok.replace("192000", "1000000"))
    with pytest.raises(E, match="acoustic.receiver.sample_rate_hz"):
        load_tank_config(tmp_path / "t.toml")


def test_a_killed_live_audio_recording_is_a_readable_dataset(tmp_path):
    import os
    import signal
    import subprocess

    import soundfile

    from hippoloc.dataset import load_dataset

    rec = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "hippoloc", "localize", "--live", "--tank",
                             str(BUNDLED / "tank.toml"), "--fake-mic", str(BUNDLED), "--record", str(rec),
                             "--start-near", "1.85", "1.11", "--out", str(tmp_path / "e.csv")],
                            cwd="/", stderr=subprocess.PIPE)
    wav = rec / "audio.wav"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (wav.exists() and wav.stat().st_size > 2 * 117000 * 1.5):
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)              # no chance to finalize anything
    proc.wait()
    ds = load_dataset(rec)                          # the manifest was there from the start
    assert ds.audio.sample_rate_hz == 117000.0 and ds.audio.medium == "water"
    y, fs = soundfile.read(wav, dtype="float32")
    assert y.size >= 117000                         # at least the first second's flush
    assert ds.audio.open(0).n_frames == y.size
    x = load_dataset(BUNDLED).audio.open(0).read_all()[: y.size]
    assert np.max(np.abs(y - x)) < 1e-4


def test_live_em_and_acoustic_fused(tmp_path):
    """A fake dongle and a fake microphone at real-time pace, both hearing a receiver on one
    path: the two live streams are merged in arrival order into one filter."""
    from hippoloc.acoustic.simulate import AcousticSimSettings, simulate_acoustic
    from hippoloc.dataset import load_dataset
    from hippoloc.drivers.fake_rtlsdr import FakeRtlSdr
    from hippoloc.drivers.rtlsdr_source import RtlSdrSource
    from hippoloc.em.model import RssModel
    from hippoloc.em.simulate import synthesize_burst
    from hippoloc.localization.live import localize_live
    from hippoloc.localization.live_inputs import LiveAudioRecording, LiveIQRecording

    seconds = 5.0
    ds = load_dataset(simulate_acoustic(tmp_path / "ac", AcousticSimSettings(sample_rate_hz=50e3,
                                                                             duration_s=seconds + 4, seed=12)))
    tank, truth = ds.tank, ds.truth()
    em = tank.em
    fs, block = em.receiver.sample_rate_hz, 102400                 # 20 readings a second
    model = RssModel.from_config(em, tank.water, dims=3)
    rng = np.random.default_rng(0)
    offsets = np.array([b.frequency_hz for b in em.beacons]) - em.receiver.center_frequency_hz
    t_blocks = (np.arange(int((seconds + 4) * fs / block)) + 0.5) * block / fs   # never wraps around
    path = np.column_stack([np.interp(t_blocks, truth["t_s"], truth[c]) for c in ("x_m", "y_m", "z_m")])
    iq = np.concatenate([synthesize_burst(model.sample(p, rng), offsets, fs, block, rng, -50.0, 0j) for p in path])
    audio = ds.audio.open(0).read_all()

    origin = time.monotonic()

    def live_dongle():
        # the dongle is opened once the acoustic chain has found its schedule (a few seconds
        # in); a real one hears the present, so the fake starts where the path is by then
        skip = int((time.monotonic() - origin - (mic.t0_s or 0.0)) * fs) * 2   # path time 0 = audio's first sample
        return FakeRtlSdr(iq, fs, state={"pos": skip, "reads": 0, "unplugged": False})

    sdr = RtlSdrSource(em.receiver, block, device_factory=live_dongle, log=lambda m: None, clock_origin=origin)
    mic = MicrophoneSource(replace(tank.acoustic.receiver, sample_rate_hz=50e3), block_frames=2048,
                           clock_origin=origin,
                           stream_factory=lambda cb, n: FakeInputStream(audio, 50e3, cb, n))
    estimates = []
    result = localize_live(tank, LiveIQRecording(sdr),
                           LiveAudioRecording(mic, stop_after_s=seconds), plane_depth_m=float(truth["z_m"][0]),
                           on_estimate=estimates.append, start_near=(truth["x_m"][0], truth["y_m"][0]))
    assert result.rss_model is not None and result.tdoa_model is not None
    assert sdr.stats.blocks >= 20 and result.counters.readings > sdr.stats.blocks + 50   # + ~65 TDOAs
    # each source's time axis starts where it started on the shared clock: within a few ms
    t = np.array([e.t_s for e in estimates]) - (mic.t0_s or 0.0)
    p = np.array([e.x for e in estimates])
    err = np.hypot(p[:, 0] - np.interp(t, truth["t_s"], truth["x_m"]),
                   p[:, 1] - np.interp(t, truth["t_s"], truth["y_m"]))[t > 3.0]
    # measured (at the estimates): fused 3.9 mm (the EM readings judged, not fused, while the
    # TDOAs hold: estimates at the TDOAs), EM alone 3.1 cm, acoustic alone 3.3 mm; before the
    # EM readings were held back, fused 8.4 mm with an estimate at every EM reading too. The
    # pace is real time (issue 33: a virtual clock): on a loaded machine (the suite's 4 workers
    # on 2 cores) the audio comes late, the EM readings aid after 0.3 s without a TDOA, as
    # designed, and it measured 8.0 mm; an EM-led fusion would be near EM alone's 3 cm
    assert err.size > 20 and np.sqrt(np.mean(err ** 2)) < 0.012, np.sqrt(np.mean(err ** 2))


def test_sigterm_finalises_the_recording_and_leaves_the_vehicle_neutral(tmp_path):
    import os
    import signal
    import socket
    import subprocess

    pytest.importorskip("pymavlink")
    from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    rec = tmp_path / "rec"
    try:
        proc = subprocess.Popen([sys.executable, "-m", "hippoloc", "localize", "--live", "--tank",
                                 str(BUNDLED / "tank.toml"), "--fake-mic", str(BUNDLED), "--record", str(rec),
                                 "--start-near", "1.85", "1.11", "--depth", "0.5",
                                 "--mavlink", f"udpout:127.0.0.1:{port}", "--out", str(tmp_path / "e.csv")],
                                cwd="/", stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(sim.positions) < 20:
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        t_end = time.monotonic()
        time.sleep(0.3)
    finally:
        sim.stop()
    assert proc.returncode == 0, err
    assert "stopped" in err
    # the WAV is complete: its header declares every byte on disk
    import soundfile

    info = soundfile.info(rec / "audio.wav")
    assert os.path.getsize(rec / "audio.wav") == 44 + 2 * info.frames and info.frames > 117000
    # the last thing the vehicle heard from us was a neutral MANUAL_CONTROL, after the last position
    assert len(sim.positions) >= 20
    last_neutral = max(m[0] for m in sim.manual_controls if m[1:] == (0, 0, 500, 0))
    assert last_neutral >= sim.positions[-1].t_wall and last_neutral <= t_end


def test_live_acoustic_through_lost_audio():
    """5 % of the buffers lost (every 20th): the silence keeps the slots in place and the
    estimate degrades gently (measured over the whole bundled recording: 0 % 6.2 mm RMSE,
    2 % 6.6 mm, 5 % 7.8 mm, 14 % 9.5 mm)."""
    from hippoloc.dataset import load_dataset
    from hippoloc.localization.live import localize_live
    from hippoloc.localization.live_inputs import LiveAudioRecording

    ds = load_dataset(BUNDLED)
    x = ds.audio.open(0).read_all()[: int(10 * 117000)]
    src = MicrophoneSource(replace(ds.tank.acoustic.receiver, sample_rate_hz=117000.0), block_frames=2048,
                           stream_factory=lambda cb, n: FakeInputStream(x, 117000.0, cb, n, speed=4, drop_every=20))
    est = []
    localize_live(ds.tank, audio=LiveAudioRecording(src), plane_depth_m=0.5, on_estimate=est.append,
                  start_near=BUNDLED_START)
    truth = ds.truth()
    t = np.array([e.t_s for e in est]) - src.t0_s
    p = np.array([e.x for e in est])
    err = np.hypot(p[:, 0] - np.interp(t, truth["t_s"], truth["x_m"]),
                   p[:, 1] - np.interp(t, truth["t_s"], truth["y_m"]))[t > 1.0]
    assert src.stats.overflows >= 20 and src.stats.lost_frames == src.stats.overflows * 2048
    assert len(est) > 100 and np.sqrt(np.mean(err ** 2)) < 0.02, np.sqrt(np.mean(err ** 2))


def test_a_killed_fused_recording_knows_where_its_audio_starts(sim_inside, tmp_path):
    import os
    import signal
    import subprocess

    from hippoloc.dataset import load_dataset

    rec = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "hippoloc", "localize", "--live", "--em", "--acoustic",
                             "--tank", str(BUNDLED / "tank.toml"), "--fake-sdr", str(sim_inside),
                             "--fake-mic", str(BUNDLED), "--record", str(rec), "--start-near", "1.85", "1.11",
                             "--out", str(tmp_path / "e.csv")], cwd="/", stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            meta = rec / "em.sigmf-meta"
            if meta.exists() and b'"hippoloc:flushed_samples": 0' not in meta.read_bytes():
                break                                # the I/Q is flowing and flushed once
            time.sleep(0.1)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    ds = load_dataset(rec)
    # the acoustic chain reads 2.4 s or more of audio before the dongle is opened
    assert ds.iq is not None and -10.0 < ds.audio.start_s < -2.0, ds.audio.start_s


def test_a_microphone_that_goes_silent_ends_the_live_run_with_one_error():
    from hippoloc.dataset import load_dataset
    from hippoloc.localization.live import localize_live
    from hippoloc.localization.live_inputs import LiveAudioRecording

    ds = load_dataset(BUNDLED)
    x = ds.audio.open(0).read_all()
    src = MicrophoneSource(replace(ds.tank.acoustic.receiver, sample_rate_hz=117000.0), block_frames=2048,
                           stall_timeout_s=0.5,
                           stream_factory=lambda cb, n: FakeInputStream(x, 117000.0, cb, n, speed=4, stall_after=400))
    est = []
    t0 = time.monotonic()
    with pytest.raises(HippolocError, match="audio input delivered nothing for 0.5 s"):
        localize_live(ds.tank, audio=LiveAudioRecording(src), plane_depth_m=0.5, on_estimate=est.append,
                      start_near=BUNDLED_START)
    assert len(est) > 50 and time.monotonic() - t0 < 10    # it localized, then stopped on the stall
