"""Live EM localization at 2.048 MS/s and 100 readings per second, with a fake dongle that
delivers recorded buffers at real-time pace and a pure-Python vehicle on loopback:

  latency   from a buffer's arrival (the dongle's read returning) to the
            VISION_POSITION_ESTIMATE for it being sent; target p99 <= 20 ms, against the
            10 ms block period measured in the same run
  CPU       process CPU seconds per second of stream; target <= 0.25 of one core

Run: python bench/bench_live.py [--seconds 10]
"""

import argparse
import socket
import sys
import time
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.config import load_tank_config  # noqa: E402
from hippoloc.drivers.fake_rtlsdr import FakeRtlSdr  # noqa: E402
from hippoloc.drivers.rtlsdr_source import RtlSdrSource  # noqa: E402
from hippoloc.em.model import RssModel  # noqa: E402
from hippoloc.config import example_tank_path  # noqa: E402
from hippoloc.em.simulate import synthesize_burst  # noqa: E402
from hippoloc.localization.live import Sinks, localize_live  # noqa: E402
from hippoloc.localization.live_inputs import LiveIQRecording  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args()
    tank = load_tank_config(example_tank_path())
    tank = replace(tank, em=replace(tank.em, processing=replace(tank.em.processing, measurement_rate_hz=100.0)))
    em = tank.em
    fs, fc = em.receiver.sample_rate_hz, em.receiver.center_frequency_hz
    block = 20480                                   # 100 readings a second
    model = RssModel.from_config(em, tank.water, dims=3)
    rng = np.random.default_rng(0)
    offsets = np.array([b.frequency_hz for b in em.beacons]) - fc
    data = np.concatenate([synthesize_burst(model.sample(np.array([2.0, 1.2, 0.4]), rng), offsets, fs,
                                            block, rng, -50.0, 0j) for _ in range(100)])
    arrivals, sends = [], []

    class TimedFake(FakeRtlSdr):
        def read_bytes(self, n):
            out = super().read_bytes(n)
            arrivals.append(time.perf_counter())
            return out

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the vehicle is another process (an autopilot is another computer): its CPU is not ours
    import subprocess

    vehicle = subprocess.Popen([sys.executable, "-m", "hippoloc", "vehicle-sim", "--listen",
                                f"udpin:127.0.0.1:{port}"], cwd="/", stderr=subprocess.DEVNULL)
    sinks = Sinks("/dev/null", f"udpout:127.0.0.1:{port}", lambda t: time.time(), 0.4,
                  rate_limit_hz=0.0, log=lambda *x: None)

    marks = []     # (process CPU, wall) at every estimate: CPU is taken over the steady state

    def sink(est):
        sinks(est)
        sends.append(time.perf_counter())
        marks.append((time.process_time(), sends[-1]))

    source = RtlSdrSource(em.receiver, block, device_factory=lambda: TimedFake(data, fs), log=lambda *x: None)
    n_blocks = int(a.seconds * fs / block)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    localize_live(tank, LiveIQRecording(source, stop_after_s=n_blocks * block / fs), on_estimate=sink)
    cpu_all, wall_all = time.process_time() - cpu0, time.perf_counter() - wall0
    # from the 100th estimate on (1 s): the first second pays one-off costs (module imports,
    # the filter's start) that are not what a long run costs per second
    (c0, w0), (c1, w1) = marks[min(100, len(marks) - 2)], marks[-1]
    cpu, wall = c1 - c0, w1 - w0
    sinks.close()
    vehicle.terminate()
    vehicle.wait()
    n = min(len(arrivals), len(sends))
    lat = (np.array(sends[:n]) - np.array(arrivals[:n]))[5:] * 1e3    # skip the filter's start
    period = block / fs * 1e3
    print(f"live EM, {n_blocks} blocks of {block} samples at {fs / 1e6:g} MS/s ({fs / block:g} Hz), one process")
    print(f"  latency arrival -> MAVLink send: median {np.median(lat):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms, "
          f"max {lat.max():.2f} ms (block period {period:.0f} ms; p99 / period = {np.percentile(lat, 99) / period:.2f})")
    print(f"  CPU: {cpu / wall:.3f} CPU s per s of stream after the first second "
          f"({cpu_all / wall_all:.3f} including the start; blocks dropped {source.stats.dropped_blocks}, "
          f"positions sent {sinks.link.sent})")
    print(f"  targets: p99 <= 20 ms {'met' if np.percentile(lat, 99) <= 20 else 'NOT met'}; "
          f"CPU <= 0.25 {'met' if cpu / wall <= 0.25 else 'NOT met'}")


if __name__ == "__main__":
    main()
