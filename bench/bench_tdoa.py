"""TDOA extraction as a multiple of real time at 117 kHz on one core, against
scipy.signal.correlate on the same slot windows, in the same process.

  correlate  scipy.signal.correlate(window_k, window_k+1, method="fft") per pair of
             consecutive windows, then the peak within the physical lag window
  xcorr      hippoloc's thesis-style chain (one real FFT per window, reused for both pairs)
  known      hippoloc's known-burst chain (matched filter, envelope direct path)
Both hippoloc figures include reading the WAV and the schedule tracking.
Target: >= 1000x real time.   Run: python bench/bench_tdoa.py
"""

import sys
import tempfile
from pathlib import Path

import _common  # noqa: F401
from _common import best_time

import numpy as np
import scipy.signal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.acoustic import chain  # noqa: E402
from hippoloc.acoustic.simulate import AcousticSimSettings, simulate_acoustic  # noqa: E402
from hippoloc.acoustic.tdoa import TdoaSettings  # noqa: E402
from hippoloc.dataset import load_dataset  # noqa: E402


def main():
    with tempfile.TemporaryDirectory() as tmp:
        d = simulate_acoustic(Path(tmp) / "a", AcousticSimSettings(duration_s=20.0, seed=2))
        ds = load_dataset(d)
        c = chain.sound_speed(ds)
        duration = ds.audio.open(0).duration_s
        ex = chain.make_extractor(ds, TdoaSettings(mode="xcorr"), c)
        windows = [x.copy() for _, _, x in ex._windows()]
        lag = int(ex.max_lag_s.max() * ex.fs) + 2

        def baseline():
            for a, b in zip(windows[:-1], windows[1:]):
                r = scipy.signal.correlate(b, a, mode="full", method="fft")
                mid = a.size - 1
                np.argmax(r[mid - lag: mid + lag + 1])

        def run(mode):
            def f():
                for _ in chain.make_extractor(ds, TdoaSettings(mode=mode), c).run():
                    pass
            return f

        res = {"correlate": duration / best_time(baseline, repeat=7),
               "xcorr": duration / best_time(run("xcorr"), repeat=7),
               "known": duration / best_time(run("known"), repeat=7)}
    print(f"TDOA extraction, {duration:g} s at {ex.fs / 1e3:g} kHz, {len(windows)} slots, one core")
    for k, v in res.items():
        print(f"  {k:<10} {v:8.0f} x real time")
    print(f"  xcorr / correlate = {res['xcorr'] / res['correlate']:.1f}, known / correlate = "
          f"{res['known'] / res['correlate']:.1f}; target >= 1000x: "
          f"xcorr {'met' if res['xcorr'] >= 1000 else 'NOT met'}, known {'met' if res['known'] >= 1000 else 'NOT met'}")


if __name__ == "__main__":
    main()
