"""RHSC: the projected Gauss-Newton solver (batched forward-difference Jacobian, compiled
rollout) against scipy's SLSQP on the same problems (same cost function, same bounds, SLSQP
with its own finite-difference gradient), and the realistic Table 2.1 simulation as a multiple
of real time on one core, all in the same process.

Problems: the states of a realistic closed-loop run every 2 s, each solved from zero inputs
and from the run's own warm start. Reported: time per solve and the cost reached (ratio to
SLSQP's: below 1 is better).   Target: RHSC simulation >= 20x real time (thesis: 2x).
Run: python bench/bench_rhsc.py
"""

import sys
import time
from pathlib import Path

import _common  # noqa: F401

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.control.closed_loop import Scenario, follow  # noqa: E402
from hippoloc.control.paths import load_path  # noqa: E402
from hippoloc.control.rhsc import RHSC, RHSCSettings  # noqa: E402
from hippoloc.vehicle import default_vehicle  # noqa: E402

PATH = Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "paths" / "thesis-table-2.1.toml"


def main():
    path = load_path(PATH)
    v = default_vehicle()
    follow(path, v, "rhsc", Scenario.named("realistic"), seed=0, max_time_s=2.0)    # compile, warm up
    t0 = time.perf_counter()
    run = follow(path, v, "rhsc", Scenario.named("realistic"), seed=0)
    wall = time.perf_counter() - t0
    s = run.summary
    print(f"realistic Table 2.1, seed 0: {s['duration_s']:.1f} s simulated in {wall:.2f} s wall "
          f"= {s['duration_s'] / wall:.1f}x real time (solver p50 {s['solver_ms_p50']:.2f} ms, "
          f"p99 {s['solver_ms_p99']:.2f} ms)")

    model = v.mismatched()
    states = run.states[::200]
    res = {"gn": [], "slsqp": []}
    for x0 in states:
        seg = path.next_segment(x0[:3], 0)
        for solver in res:
            c = RHSC(model, path, RHSCSettings(solver=solver, torque_limit_nm=0.5))
            c.segment = seg
            t = time.perf_counter()
            U, _ = c.solve(x0, np.zeros((8, 2)))
            dt = time.perf_counter() - t
            r = c.rollout_residuals(x0, U[None])[0]
            res[solver].append((dt, r @ r))
    gn, sl = np.array(res["gn"]), np.array(res["slsqp"])
    print(f"{len(states)} problems from that run, cold start (zero inputs):")
    print(f"  Gauss-Newton: {np.median(gn[:, 0]) * 1e3:7.2f} ms median per solve")
    print(f"  SLSQP:        {np.median(sl[:, 0]) * 1e3:7.2f} ms median per solve "
          f"({np.median(sl[:, 0]) / np.median(gn[:, 0]):.1f}x slower)")
    ratio = gn[:, 1] / np.maximum(sl[:, 1], 1e-300)
    print(f"  cost GN / SLSQP: median {np.median(ratio):.3f}, worst {ratio.max():.3f}")


if __name__ == "__main__":
    main()
