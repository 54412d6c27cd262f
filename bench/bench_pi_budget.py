"""What `localize --live` needs per configured stream, in core-seconds per second of stream, and
what the Raspberry Pi options save, all in one run (ratios against the full EM stream):

  em full        RSS extraction of the whole 2.048 MS/s stream at 20 readings a second
                 (what live does by default: 100 segments of 1024 per reading)
  em 16 seg      the same with em.processing.segments_per_reading = 16 (a sixth of the stream)
  em 1.6 MS/s    the whole stream at 1.6 MS/s (the lowest rate the example tank's beacon plan fits)
  acoustic       TDOA extraction (known burst, schedule tracking included) at 117 kHz
  filter         the EKF's updates at 20 readings a second (4 beacons)
  live path      the whole of `localize --live` for EM (a fake dongle delivering buffers at
                 real-time pace, the reader thread, queues, extraction, filter, CSV sink), at
                 the default and with segments_per_reading = 16, after its first second

The extraction is what grows with the stream; the live path adds the per-reading Python work
and the copies the fake dongle makes (librtlsdr's USB transfers on a real one, not measured). For a Pi the figures are
divided by a single-core speed ratio: sysbench's CPU test (primes, one thread) run here against
the figures published at https://leoncode.co.uk/articles/raspberry-pi-benchmarks (sysbench
1.0.20, `sysbench cpu --threads=1`: Pi 4 1477.83, Pi 5 2737.49 events/s). sysbench counts
integer work; the FFTs here lean on SIMD floating point, where a Pi 4's Cortex-A72 is relatively
weaker, so treat the Pi figures as optimistic by up to 2x and measure on the Pi itself
(`hippoloc doctor` does).

Run: python bench/bench_pi_budget.py [--seconds 4] [--live-seconds 8]
"""

import argparse
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401  (one thread for numpy/BLAS)

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.config import load_tank_config  # noqa: E402
from hippoloc.em.model import RssModel  # noqa: E402
from hippoloc.em.rss import RssExtractor  # noqa: E402
from hippoloc.config import example_tank_path  # noqa: E402
from hippoloc.em.simulate import synthesize_burst  # noqa: E402
from hippoloc.ops.doctor import acoustic_cost, em_cost  # noqa: E402  (what `hippoloc doctor` times)
from hippoloc.localization.localizer import EMLocalizer  # noqa: E402

PI_SYSBENCH = {"Pi 4": 1477.83, "Pi 5": 2737.49}     # leoncode.co.uk, sysbench 1.0.20, 1 thread


def filter_cost(tank, seconds: float) -> float:
    model = RssModel.from_config(tank.em, tank.water, dims=2, plane_z_m=0.4)
    rng = np.random.default_rng(1)
    zs = [model.sample(np.array([2.0, 1.2]), rng) for _ in range(int(20 * seconds))]
    loc = EMLocalizer(model, np.zeros(2), np.array(tank.tank.size_m[:2]))
    t = time.process_time()
    for k, z in enumerate(zs):
        loc.add_rss(k / 20.0, z)
    return (time.process_time() - t) / seconds


def live_path_cost(tank, seconds: float) -> float:
    """CPU seconds per second of the whole live EM path, from the estimate after the first
    second to the last (the first pays imports and the filter's start)."""
    from hippoloc.drivers.fake_rtlsdr import FakeRtlSdr
    from hippoloc.drivers.rtlsdr_source import RtlSdrSource
    from hippoloc.localization.live import localize_live
    from hippoloc.localization.live_inputs import LiveIQRecording

    em = tank.em
    fs, fc = em.receiver.sample_rate_hz, em.receiver.center_frequency_hz
    block = RssExtractor(em).block_samples(fs)
    model = RssModel.from_config(em, tank.water, dims=3)
    rng = np.random.default_rng(0)
    offsets = np.array([b.frequency_hz for b in em.beacons]) - fc
    data = np.concatenate([synthesize_burst(model.sample(np.array([2.0, 1.2, 0.4]), rng), offsets, fs,
                                            block, rng, -50.0, 0j) for _ in range(20)])
    marks = []
    source = RtlSdrSource(em.receiver, block, device_factory=lambda: FakeRtlSdr(data, fs), log=lambda *x: None)
    n_blocks = int(seconds * fs / block)
    localize_live(tank, LiveIQRecording(source, stop_after_s=n_blocks * block / fs),
                  on_estimate=lambda est: marks.append((time.process_time(), time.perf_counter())))
    rate = fs / block
    (c0, w0), (c1, w1) = marks[min(int(rate), len(marks) - 2)], marks[-1]
    return (c1 - c0) / (w1 - w0)


def sysbench_events() -> float | None:
    if shutil.which("sysbench") is None:
        return None
    out = subprocess.run(["sysbench", "cpu", "--threads=1", "--time=5", "run"], capture_output=True,
                         text=True).stdout
    for line in out.splitlines():
        if "events per second" in line:
            return float(line.split(":")[1])
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--live-seconds", type=float, default=8.0, help="real time per live-path run")
    a = ap.parse_args()
    tank = load_tank_config(example_tank_path())
    em = tank.em
    rows = {
        "em full (2.048 MS/s, 20 Hz)": em_cost(em, a.seconds),
        "em 16 segments per reading": em_cost(replace(em, processing=replace(em.processing, segments_per_reading=16)),
                                              a.seconds),
        "em 1.6 MS/s": em_cost(replace(em, receiver=replace(em.receiver, sample_rate_hz=1.6e6)), a.seconds),
        "acoustic 117 kHz (known burst)": acoustic_cost(
            replace(tank, acoustic=replace(tank.acoustic, receiver=replace(tank.acoustic.receiver,
                                                                           sample_rate_hz=117e3))),
            a.seconds * 3),
        "filter (EKF, 20 Hz, 4 beacons)": filter_cost(tank, a.seconds * 5),
        "live path, EM, default": live_path_cost(tank, a.live_seconds),
        "live path, EM, 16 segments": live_path_cost(
            replace(tank, em=replace(em, processing=replace(em.processing, segments_per_reading=16))),
            a.live_seconds),
    }
    base = rows["em full (2.048 MS/s, 20 Hz)"]
    events = sysbench_events()
    print(f"core-seconds per second of stream on this machine (one core), {a.seconds:g} s of I/Q")
    heads = "".join(f"{k:>12}" for k in PI_SYSBENCH) if events else ""
    print(f"  {'stream':34s}{'here':>10}{'/ em full':>11}{heads}")
    for name, cost in rows.items():
        pis = "".join(f"{cost * events / v:12.3f}" for v in PI_SYSBENCH.values()) if events else ""
        print(f"  {name:34s}{cost:10.4f}{cost / base:11.2f}{pis}")
    if events:
        print(f"sysbench here {events:.0f} events/s; Pi columns = here x {events:.0f} / "
              + ", ".join(f"{k} {v:g}" for k, v in PI_SYSBENCH.items()))
    else:
        print("sysbench not found (apt install sysbench): no Pi columns")


if __name__ == "__main__":
    main()
