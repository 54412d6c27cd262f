"""Issue 22: are the planner's plans flyable? The thesis case's fleet planned by pi-lookahead,
once moving by the planner's own unicycle (eq. 4.44) and once flown on the vehicle file's 6-DOF
model under the velocity loop (``explore(vehicle=...)``: the plan kept within the limits the
6-DOF model's steady states give, the rollouts with its first-order response), per seed: the
variance reduction from the first step's belief to the second half's average, flown against
the unicycle's (the issue asks >= 90 %), and the second-half total variance of both. On Dask.

Run:  python studies/explore_6dof.py [--runs 10] [--duration 120]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def pair(task) -> dict:
    from hippoloc.explore.fleet import explore
    from hippoloc.vehicle import default_vehicle

    seed, duration = task
    kin = explore(controller="pi-lookahead", seed=seed, duration_s=duration).total_variance
    six = explore(controller="pi-lookahead", seed=seed, duration_s=duration, vehicle=default_vehicle()).total_variance
    h = len(kin) // 2
    return {"seed": seed, "ratio": float((kin[1] - six[h:].mean()) / (kin[1] - kin[h:].mean())),
            "unicycle": float(kin[h:].mean()), "six_dof": float(six[h:].mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--dask", default=None)
    args = ap.parse_args(argv)
    from hippoloc.explore.campaigns import run_campaign

    t0 = time.perf_counter()
    rows = run_campaign(pair, [(s, args.duration) for s in range(args.runs)], args.dask)
    print(f"{len(rows)} pairs in {time.perf_counter() - t0:.0f} s, seeds 0-{args.runs - 1}, {args.duration:g} s each")
    for r in rows:
        print(f"  seed {r['seed']:3d}: reduction flown / planned {r['ratio'] * 100:6.1f} %, second half "
              f"{r['unicycle']:.2f} unicycle, {r['six_dof']:.2f} 6-DOF ({(r['six_dof'] / r['unicycle'] - 1) * 100:+.1f} %)")
    ratio = np.array([r["ratio"] for r in rows])
    print(f"reduction flown / planned: min {ratio.min() * 100:.1f} %, median {np.median(ratio) * 100:.1f} %, "
          f"max {ratio.max() * 100:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
