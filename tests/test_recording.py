"""Recordings cut off by kill -9 are readable up to their last flush, with correct metadata."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from hippoloc.acoustic.audio import open_wav
from hippoloc.iq import open_sigmf

WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from hippoloc.recording.wav import WavRecorder
    from hippoloc.recording.sigmf import SigmfRecorder
    out = sys.argv[1]
    rng = np.random.default_rng(0)
    wav = WavRecorder(out + "/rec.wav", 48000, flush_s=0.1)
    iq = SigmfRecorder(out + "/rec", 2.048e6, flush_s=0.05)
    k = 0
    while True:
        wav.write(rng.uniform(-0.5, 0.5, 4800))
        iq.append(k * 0.05, rng.integers(0, 256, 2 * 102400, dtype=np.uint8), 433.75e6)
        k += 1
        if k == 5:
            print("running", flush=True)
        time.sleep(0.02)
""")


def test_killed_recorders_leave_readable_files(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE,
                            cwd="/", text=True)
    assert proc.stdout.readline().strip() == "running"
    time.sleep(0.4)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # the same generator, to check the readable prefix sample by sample
    rng = np.random.default_rng(0)
    audio, iq = [], []
    for _ in range(200):
        audio.append(rng.uniform(-0.5, 0.5, 4800))
        iq.append(rng.integers(0, 256, 2 * 102400, dtype=np.uint8))
    wav = open_wav(tmp_path / "rec.wav", 0, 48000)
    got = wav.read_all()
    assert got.size >= 4 * 4800 and got.size % 4800 == 0
    np.testing.assert_allclose(got, np.concatenate(audio)[: got.size], atol=1.0 / 32767)
    rec = open_sigmf(tmp_path / "rec.sigmf-meta")
    assert rec.n_samples >= 4 * 102400 and rec.sample_rate_hz == 2.048e6
    data = np.concatenate([b.data for b in rec.iter_blocks(102400)])
    np.testing.assert_array_equal(data, np.concatenate(iq)[: data.size])
    assert rec.captures[0].center_frequency_hz == 433.75e6
