"""Path following study: RHSC against the ALOS baseline on the thesis' Table 2.1 path, both
scenarios, the same seeds for both controllers, on Dask (hippoloc/explore/campaigns.py).

Cross-track figures count from the first time the error falls below 0.1 m (docs/control.md).
Issue 9's bounds: realistic RHSC max <= 0.3 m and RMS <= 0.10 m on every seed, ideal RMS
<= 0.03 m, RHSC's RMS below ALOS's.

Run:  python studies/path_following.py [--seeds 20] [--scheduler tcp://HOST:8786]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PATH = Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "paths" / "thesis-table-2.1.toml"


def one_run(task):
    from hippoloc.control.closed_loop import Scenario, follow
    from hippoloc.control.paths import load_path
    from hippoloc.vehicle import default_vehicle

    controller, scenario, seed = task
    s = follow(load_path(PATH), default_vehicle(), controller, Scenario.named(scenario), seed=seed).summary
    return task, s


def main():
    from hippoloc.explore.campaigns import run_campaign

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scheduler", help="a Dask scheduler address (default: a LocalCluster)")
    args = ap.parse_args()
    tasks = [(c, sc, s) for sc in ("ideal", "realistic") for c in ("rhsc", "alos") for s in range(args.seeds)]
    results = run_campaign(one_run, tasks, args.scheduler)
    table = {}
    for (c, sc, seed), s in results:
        table.setdefault((c, sc), []).append(s)
    print(f"Table 2.1, seeds 0..{args.seeds - 1}; cross-track after first convergence (m)")
    print(f"{'controller':10} {'scenario':10} {'RMS mean':>9} {'RMS max':>8} {'max mean':>9} {'max max':>8} "
          f"{'roll RMS':>9} {'ended':>6} {'rt x min':>8} {'solver p99':>10}")
    for (c, sc), runs in sorted(table.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        f = lambda k: np.array([r[k] for r in runs], float)  # noqa: E731
        print(f"{c:10} {sc:10} {f('cross_track_rms_m').mean():9.3f} {f('cross_track_rms_m').max():8.3f} "
              f"{f('cross_track_max_m').mean():9.3f} {f('cross_track_max_m').max():8.3f} "
              f"{f('roll_rms_deg').mean():8.1f}d {int(f('reached_end').sum()):3d}/{len(runs):<2d} "
              f"{f('realtime_factor').min():8.1f} {np.nanmax(f('solver_ms_p99')):9.2f}ms")
    for sc in ("ideal", "realistic"):
        r = np.array([x["cross_track_rms_m"] for x in table[("rhsc", sc)]])
        a = np.array([x["cross_track_rms_m"] for x in table[("alos", sc)]])
        print(f"{sc}: RHSC RMS below ALOS's on {int((r < a).sum())} of {len(r)} seeds")


if __name__ == "__main__":
    main()
