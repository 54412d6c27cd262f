"""Live acoustic localization from a fake microphone playing the bundled reverberant dataset
(117 kHz) at real-time pace, through `localize --live`'s pipeline:

  age   when an estimate comes out, less its measurement time (how old it is on arrival)
  CPU   process CPU seconds per second of stream, after the first 5 s (the start pays imports
        and the search for which beacon sends first)

with TDOAs extracted one slot at a time (what `localize --live` does) against batches of 4,
in the same run. Run: python bench/bench_live_acoustic.py [--seconds 12]
"""

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.drivers.fake_microphone import FakeInputStream  # noqa: E402
from hippoloc.drivers.microphone_source import MicrophoneSource  # noqa: E402
from hippoloc.localization.live import localize_live  # noqa: E402
from hippoloc.localization.live_inputs import LiveAudioRecording  # noqa: E402


def run(ds, x, batch: int):
    origin = time.monotonic()
    fs = ds.audio.sample_rate_hz
    src = MicrophoneSource(replace(ds.tank.acoustic.receiver, sample_rate_hz=fs), block_frames=2048,
                           clock_origin=origin, stream_factory=lambda cb, n: FakeInputStream(x, fs, cb, n))
    marks = []      # (measurement time, time out, process CPU)

    def on(e):
        marks.append((e.t_s, time.monotonic() - origin, time.process_time()))

    localize_live(ds.tank, audio=LiveAudioRecording(src), plane_depth_m=0.5, on_estimate=on,
                  start_near=(1.2, 0.9), tdoa_batch=batch)
    m = np.array(marks)
    steady = m[m[:, 1] > 5.0]           # after the start
    age = steady[:, 1] - steady[:, 0]
    cpu = (steady[-1, 2] - steady[0, 2]) / (steady[-1, 1] - steady[0, 1])
    return age, cpu


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    a = ap.parse_args()
    ds = load_dataset(REPO / "datasets" / "acoustic-reverb-water")
    x = ds.audio.open(0).read_all()[: int(a.seconds * ds.audio.sample_rate_hz)]
    print(f"live acoustic, {a.seconds:g} s at {ds.audio.sample_rate_hz / 1e3:g} kHz, fake microphone, one process")
    for batch in (1, 4):
        age, cpu = run(ds, x, batch)
        print(f"  TDOA batch {batch}: estimate age median {np.median(age) * 1e3:.0f} ms, "
              f"p95 {np.percentile(age, 95) * 1e3:.0f} ms; CPU {cpu:.3f} CPU s per s of stream")


if __name__ == "__main__":
    main()
