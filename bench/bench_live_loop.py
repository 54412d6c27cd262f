"""`follow --live --synthesize` on vehicle-sim: the loop on the vehicle, measured.

vehicle-sim (PX4) runs in its own process, as the autopilot would; this process runs the
synthesized dongle (em/synthesizer.py), the live RTL-SDR source, RSS extraction at the tank's
20 readings a second, with ``--inputs fused`` (the default) also the synthesized microphone and
the TDOA chain on the acoustic schedule, the Localizer, RHSC at 10 Hz and the MAVLink link, on
`tank-loop`.

  CPU       this process's CPU seconds per second of the run, less the synthesizers' (timed
            in their own blocks, thread CPU time): hippoloc's share; target <= 0.3 of one core
  latency   from a block's arrival (the dongle's read returning) to the first setpoint sent
            after the estimate made from it; p50 and p99, target p99 <= 100 ms

With ``--burners N`` (issue 31: a Pi running other services) the same run is made twice in
one invocation, idle and then beside N CPU burners (one busy process per core), and the
loaded figures are given as ratios to the idle ones.

Run: python bench/bench_live_loop.py [--seconds 20] [--burners 2]
"""

import argparse
import socket
import subprocess
import sys
import time
import types
from pathlib import Path

import _common  # noqa: F401

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import hippoloc.acoustic.synthesizer as audio_synthesizer  # noqa: E402
import hippoloc.em.synthesizer as synthesizer  # noqa: E402
from hippoloc.config import load_tank_config  # noqa: E402
from hippoloc.control.commands import live_inputs  # noqa: E402
from hippoloc.control.mavlink_loop import follow_over_mavlink  # noqa: E402
from hippoloc.control.paths import load_path  # noqa: E402
from hippoloc.drivers.mavlink_link import MavlinkLink  # noqa: E402
from hippoloc.localization.live_inputs import LiveIQRecording  # noqa: E402
from hippoloc.vehicle import default_vehicle  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--inputs", choices=("em", "fused"), default="fused",
                    help="the EM beacons alone, or with the acoustic schedule (the target's case)")
    ap.add_argument("--burners", type=int, default=0,
                    help="also run it beside this many CPU burners and give the ratios (default 0: idle only)")
    a = ap.parse_args()
    idle = run_once(a)
    if a.burners > 0:
        burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.burners)]
        try:
            print(f"-- beside {a.burners} CPU burners")
            loaded = run_once(a)
        finally:
            for b in burners:
                b.kill()
        for key in ("share", "p50", "p99"):
            if idle.get(key) and loaded.get(key) is not None:
                print(f"  loaded / idle {key}: {loaded[key] / idle[key]:.2f}")
        print(f"  ended by: idle {idle['ended']}, loaded {loaded['ended']}")


def run_once(a) -> dict:
    """One measured run; its figures (printed too)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    wpath = load_path(ROOT / "hippoloc" / "examples" / "paths" / "tank-loop.toml")
    tank = load_tank_config(wpath.tank_file)
    start = [str(v) for v in wpath.waypoints_m[0]]
    sim = subprocess.Popen([sys.executable, "-m", "hippoloc", "vehicle-sim", "--listen", f"udpin:127.0.0.1:{port}",
                            "--autopilot", "px4", "--start", *start],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # instruments: the dongle's reads (arrival, and the synthesizer's own CPU), the blocks the
    # pipeline takes, the estimates, the setpoints
    arrivals, synth_cpu, taken, estimates, setpoints = [], [0.0], [], [], []
    block = synthesizer.SynthesizedRtlSdr._block

    def timed_block(self, rss, m):
        c = time.thread_time()
        out = block(self, rss, m)
        synth_cpu[0] += time.thread_time() - c
        return out

    read = synthesizer.SynthesizedRtlSdr.read_bytes

    def arriving(self, n):
        out = read(self, n)
        arrivals.append(time.monotonic())
        return out

    audio_block = audio_synthesizer.SynthesizedInputStream._block

    def timed_audio_block(self, n0):
        c = time.thread_time()
        out = audio_block(self, n0)
        synth_cpu[0] += time.thread_time() - c
        return out

    audio_synthesizer.SynthesizedInputStream._block = timed_audio_block
    synthesizer.SynthesizedRtlSdr._block = timed_block
    synthesizer.SynthesizedRtlSdr.read_bytes = arriving
    iter_blocks = LiveIQRecording.iter_blocks

    def counting(self, n):
        for b in iter_blocks(self, n):
            taken.append(len(taken))
            yield b

    LiveIQRecording.iter_blocks = counting
    args = types.SimpleNamespace(synthesize=True, seed=1, calibration=None, process_noise=1.0, mavlink="udp",
                                 em=True, acoustic=a.inputs == "fused")
    build = live_inputs(args, tank, lambda m: None, float(np.mean(wpath.waypoints_m[:, 2])),
                        tuple(wpath.waypoints_m[0][:2]))

    def instrumented(link, truth_of):
        live = build(link, truth_of)
        on = live._on_estimate

        def on_estimate(e):
            on(e)
            estimates.append((len(taken) - 1, time.monotonic()))
        live._on_estimate = on_estimate
        step = live.step

        def stepping(t, truth=None):
            before = live._sent_t_s
            out = step(t, truth)
            if live._sent_t_s != before:
                setpoints.append(("new", time.monotonic()))
            return out
        live.step = stepping
        return live

    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    for name in ("send_velocity", "send_attitude_target"):
        send = getattr(link, name)

        def sent(*args_, _send=send, **kw):
            if setpoints and setpoints[-1][0] == "new":
                setpoints[-1] = ("sent", time.monotonic(), setpoints[-1][1])
            return _send(*args_, **kw)
        setattr(link, name, sent)
    t_end = {}

    def stop():
        t_end.setdefault("t0", time.monotonic())
        if "cpu0" not in t_end:
            t_end["cpu0"], t_end["synth0"] = time.process_time(), synth_cpu[0]
        return time.monotonic() - t_end["t0"] > a.seconds

    try:
        link.wait_autopilot(10.0)
        run = follow_over_mavlink(wpath, default_vehicle(), link, "rhsc", "live", tank=tank, log=lambda m: None,
                                  live=instrumented, margin_m=max(wpath.margin_m, 0.1), stop=stop)
        wall = time.monotonic() - t_end["t0"]
        cpu = time.process_time() - t_end["cpu0"]
        synth = synth_cpu[0] - t_end["synth0"]
    finally:
        link.close()
        sim.terminate()
        sim.wait()
    # block index -> arrival: the i-th block taken is the i-th read (no drops in a run that keeps
    # up; the count is checked)
    by_est = {}
    for idx, t in estimates:
        by_est.setdefault(idx, t)
    lat = []
    est_times = sorted(estimates, key=lambda e: e[1])
    for kind, *ts in setpoints:
        if kind != "sent":
            continue
        t_sent, t_new = ts
        # the estimate picked up at t_new: the newest made before it
        made = [e for e in est_times if e[1] <= t_new]
        if made and made[-1][0] < len(arrivals):
            lat.append(t_sent - arrivals[made[-1][0]])
    lat = np.array(lat) * 1e3
    print(f"follow --live --synthesize ({a.inputs}) on vehicle-sim (PX4, another process), tank-loop, {wall:.1f} s "
          f"of following, ended by {run.ended_by or 'the time limit'}")
    print(f"  blocks read {len(arrivals)}, taken {len(taken)}; estimates {len(estimates)}; setpoints after a new "
          f"estimate {len(lat)}")
    share = (cpu - synth) / wall
    print(f"  CPU: this process {cpu / wall:.3f} of one core, the synthesizer {synth / wall:.3f}, hippoloc "
          f"{share:.3f} (target <= 0.3: {'met' if share <= 0.3 else 'NOT met'})")
    out = {"share": share, "ended": run.ended_by or "the time limit", "p50": None, "p99": None}
    if lat.size:
        out["p50"], out["p99"] = float(np.percentile(lat, 50)), float(np.percentile(lat, 99))
        print(f"  latency block arrival -> first setpoint after its estimate: p50 {out['p50']:.0f} ms, "
              f"p99 {out['p99']:.0f} ms (target p99 <= 100 ms: {'met' if out['p99'] <= 100 else 'NOT met'})")
    return out


if __name__ == "__main__":
    main()
