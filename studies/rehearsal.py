"""The rehearsal as a user runs it: `hippoloc follow tank-loop --live --synthesize` against
`hippoloc vehicle-sim`, each in its own process, per autopilot, sensors (acoustic, EM, both)
and seed: cross-track RMS / max, the localization's RMS against the vehicle's truth, the share
of its estimates whose integrity was ok, how it ended, the exit status.

The runs are real-time loops whose timing is part of the figures, so they run one after the
other on an otherwise idle machine (not on Dask: two rehearsals side by side load each other's
loop; see docs/control.md on a loaded run).

Run:  python studies/rehearsal.py [--seeds 1,2,3] [--autopilots px4,ardusub] [--sensors acoustic,em,fused] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PATH = ROOT / "hippoloc" / "examples" / "paths" / "tank-loop.toml"
HIPPOLOC = [sys.executable, "-m", "hippoloc"]
FLAGS = {"acoustic": ["--acoustic"], "em": ["--em"], "fused": ["--em", "--acoustic"]}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one(autopilot: str, sensors: str, seed: int, tmp: Path) -> dict:
    import tomllib

    start = tomllib.loads(PATH.read_text())["start_m"]
    port = free_port()
    sim = subprocess.Popen(HIPPOLOC + ["vehicle-sim", "--listen", f"udpin:127.0.0.1:{port}", "--autopilot", autopilot,
                                       "--start", *map(str, start)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = tmp / f"{autopilot}-{sensors}-{seed}.json"
    try:
        time.sleep(1.0)
        p = subprocess.run(HIPPOLOC + ["follow", str(PATH), "--mavlink", f"udpout:127.0.0.1:{port}", "--live",
                                       *FLAGS[sensors], "--synthesize", "--seed", str(seed), "--allow-unsigned",
                                       "--summary-json", str(out)], capture_output=True, text=True, timeout=600)
    finally:
        sim.terminate()
        sim.wait(10)
    s = json.loads(out.read_text()) if out.exists() else {}
    s["exit"] = p.returncode
    s["stderr"] = (p.stderr.strip().splitlines() or [""])[-1]
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--autopilots", default="px4,ardusub")
    ap.add_argument("--sensors", default="acoustic,em,fused")
    ap.add_argument("--keep", type=Path, metavar="DIR",
                    help="keep each run's summary JSON there (AUTOPILOT-SENSORS-SEED.json, with its exit "
                         "status and last stderr line), e.g. to see why one ended by a failsafe")
    a = ap.parse_args()
    print("| autopilot | sensors | seed | cross-track RMS / max m | localization RMS m | estimates ok | ended | exit |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for autopilot in a.autopilots.split(","):
            for sensors in a.sensors.split(","):
                for seed in map(int, a.seeds.split(",")):
                    s = one(autopilot, sensors, seed, Path(tmp))
                    if a.keep is not None:
                        a.keep.mkdir(parents=True, exist_ok=True)
                        (a.keep / f"{autopilot}-{sensors}-{seed}.json").write_text(json.dumps(s, indent=1))
                    f = lambda k: s.get(k, float("nan"))  # noqa: E731
                    print(f"| {autopilot} | {sensors} | {seed} | {f('cross_track_rms_m'):.3f} / "
                          f"{f('cross_track_max_m'):.2f} | {f('localization_rms_m'):.3f} | "
                          f"{f('estimates_ok_share'):.2f} | "
                          f"{s.get('ended_by', '-')} | {s['exit']} |", flush=True)
                    if s["exit"]:
                        print(f"|   {s['stderr'][:200]} |", flush=True)


if __name__ == "__main__":
    main()
