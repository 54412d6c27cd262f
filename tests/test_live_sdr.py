"""The live SDR path against a fake device that plays recorded buffers at real-time pace, with
dropped buffers and an unplug."""

import numpy as np

from hippoloc.config import load_tank_config
from hippoloc.drivers.fake_rtlsdr import FakeRtlSdr
from hippoloc.drivers.rtlsdr_source import RtlSdrSource
from hippoloc.em.simulate import synthesize_burst
from hippoloc.localization.live import localize_live
from hippoloc.localization.live_inputs import LiveIQRecording


def _recording(tank, seconds=0.6, seed=0):
    """A static receiver at (2.0, 1.2, 0.4): continuous cu8 at 2.048 MS/s."""
    from hippoloc.em.model import RssModel

    em = tank.em
    fs, fc = em.receiver.sample_rate_hz, em.receiver.center_frequency_hz
    model = RssModel.from_config(em, tank.water, dims=3)
    rng = np.random.default_rng(seed)
    offsets = np.array([b.frequency_hz for b in em.beacons]) - fc
    n_block = 102400
    chunks = [synthesize_burst(model.sample(np.array([2.0, 1.2, 0.4]), rng), offsets, fs, n_block,
                               rng, -50.0, 0j) for _ in range(int(seconds * fs / n_block))]
    return np.concatenate(chunks)


def test_fake_dongle_with_drops_and_an_unplug(example_tank):
    tank = load_tank_config(example_tank)
    data = _recording(tank)
    state = {"pos": 0, "reads": 0, "unplugged": False}
    opened = []

    def factory():
        opened.append(1)
        return FakeRtlSdr(data, tank.em.receiver.sample_rate_hz, drop_every=7, unplug_after=12, state=state)

    logs = []
    src = RtlSdrSource(tank.em.receiver, 102400, device_factory=factory, backoff_s=(0.05,), log=logs.append)
    estimates = []
    # 35 blocks of stream time (1.75 s), through replay's pipeline
    result = localize_live(tank, LiveIQRecording(src, stop_after_s=35 * 102400 / 2.048e6),
                           on_estimate=estimates.append)
    # the fake lost every 7th read (5 of ~35) and was unplugged once; lost blocks are time, not data
    assert 3 <= src.stats.dropped_blocks <= 9, src.stats      # 5 lost by the fake, a few more on a busy machine
    assert src.stats.blocks + src.stats.dropped_blocks >= 35
    assert src.stats.reconnects == 1 and len(opened) == 2
    assert any("stopped answering" in m for m in logs)
    assert len(estimates) >= 20
    assert np.linalg.norm(estimates[-1].x - [2.0, 1.2]) < 0.1
    assert result.counters.readings == src.stats.blocks


def test_a_dongle_that_opens_but_never_reads_is_retried_with_backoff_then_given_up(example_tank):
    """A device whose every read fails right after it opens (a flaky cable, a half-gone dongle):
    the source reopens once at once, then with the open's backoff, and gives up after
    max_retries with one error; it used to reopen in a tight loop, a log line each time
    (400,000 lines in a rehearsal's few seconds)."""
    import pytest

    from hippoloc.errors import HippolocError

    tank = load_tank_config(example_tank)

    class Dead:
        def read_bytes(self, n):
            raise OSError("LIBUSB_ERROR_IO")

        def close(self):
            pass

    logs = []
    src = RtlSdrSource(tank.em.receiver, 102400, device_factory=Dead, backoff_s=(0.02, 0.04),
                       max_retries=4, log=logs.append)
    with pytest.raises(HippolocError, match="opens but does not read after 4 reopens"):
        for _ in src.blocks():
            pass
    assert src.stats.reconnects == 5 and len(logs) == 4, logs      # the fifth failure is the error
    assert "stopped answering" in logs[0] and all("still not answering" in m for m in logs[1:])


def test_a_killed_live_recording_is_readable(sim_inside, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from hippoloc.iq import open_sigmf

    rec = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "hippoloc", "localize", "--live", "--tank",
                             str(sim_inside / "tank.toml"), "--fake-sdr", str(sim_inside), "--record", str(rec),
                             "--out", str(tmp_path / "e.csv")], cwd="/", stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        meta = rec / "em.sigmf-meta"
        if meta.exists() and b'"hippoloc:flushed_samples": 0' not in meta.read_bytes():
            break
        time.sleep(0.1)
    time.sleep(1.5)
    os.kill(proc.pid, signal.SIGKILL)              # no chance to finalize anything
    proc.wait()
    r = open_sigmf(rec / "em.sigmf-meta")
    assert r.n_samples >= 2.048e6                  # at least the first second's flush
    assert r.sample_rate_hz == 2.048e6 and r.captures[0].center_frequency_hz == 433.75e6
    n = sum(b.n_samples for b in r.iter_blocks(1 << 20))
    assert n == r.n_samples
