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
from hippoloc.live_inputs import arrival_order

from conftest import REPO

BUNDLED = REPO / "datasets" / "acoustic-reverb-water"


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

    items = list(arrival_order(slow("a", 5, 0.02), slow("b", 2, 0.045)))
    assert sorted(items) == sorted([("a", k) for k in range(5)] + [("b", 0), ("b", 1)])
    assert items.index(("b", 0)) < items.index(("a", 4))   # not one source after the other

    def failing():
        yield ("c", 0)
        raise HippolocError("unplugged")

    with pytest.raises(HippolocError, match="unplugged"):
        list(arrival_order(slow("a", 50, 0.01), failing()))


def test_live_acoustic_localizes_and_records_the_bundled_dataset(tmp_path):
    """The bundled reverberant dataset (117 kHz) through the live path at 4x real time: no
    schedule start and no first beacon are known live, the rectangle's half-turn symmetry is
    resolved by a rough start position; the WAV recorded on the way equals the input."""
    from hippoloc.dataset import load_dataset
    from hippoloc.live import localize_live
    from hippoloc.live_inputs import LiveAudioRecording
    from hippoloc.recording.wav import WavRecorder
    import soundfile

    ds = load_dataset(BUNDLED)
    x = ds.audio.open(0).read_all()[: int(10 * 117000)]
    tank = ds.tank
    receiver = replace(tank.acoustic.receiver, sample_rate_hz=117000.0)
    src = MicrophoneSource(receiver, block_frames=2048,
                           stream_factory=lambda cb, n: FakeInputStream(x, 117000.0, cb, n, speed=4))
    rec = LiveAudioRecording(src, WavRecorder(tmp_path / "audio.wav", 117000))
    estimates = []
    localize_live(tank, audio=rec, plane_depth_m=0.5, on_estimate=estimates.append, start_near=(1.2, 0.9))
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
        "--duration must be > 0")


def test_acoustic_receiver_config_is_checked(tmp_path, tank_text):
    from hippoloc.errors import HippolocError as E

    bad = tank_text.replace('[acoustic]\nchannel = 0', '[acoustic]\nchannel = 1\n[acoustic.receiver]\nchannels = 1')
    assert bad != tank_text
    (tmp_path / "t.toml").write_text(bad)
    with pytest.raises(E, match="acoustic.channel: channel 1 does not exist"):
        load_tank_config(tmp_path / "t.toml")
    ok = tank_text.replace('[acoustic]\n', '[acoustic]\nreceiver = { device = 2, sample_rate_hz = 192000, medium = "air" }\n')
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
                             "--start-near", "1.2", "0.9", "--out", str(tmp_path / "e.csv")],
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
