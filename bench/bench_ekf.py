"""EKF updates per second (predict + update with 4 RSS beacons, 2-D) against filterpy's
ExtendedKalmanFilter on the same problem and readings, in the same process.

filterpy needs R as a fixed matrix per call and has no gating; hippoloc's PositionEKF also
evaluates the range-dependent R, gates the innovation (chi-square) and uses the Joseph form.
Target: at least filterpy's rate.   Run: python bench/bench_ekf.py
"""

import sys
from pathlib import Path

import _common  # noqa: F401
from _common import best_time, example_problem

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.estimation.ekf import PositionEKF  # noqa: E402

DT, Q, STEPS = 0.05, 2e-3, 2000


def main():
    model, truth, readings = example_problem(STEPS)
    x0 = np.array([1.9, 1.1])

    def run_filterpy():
        f = ExtendedKalmanFilter(dim_x=2, dim_z=4)
        f.x = x0.copy()
        f.P = np.eye(2) * 0.01
        f.Q = np.eye(2) * Q * DT
        f.F = np.eye(2)
        for z in readings:
            f.predict()
            f.R = np.diag(model.sigma(f.x) ** 2)
            f.update(z, model.H, model.h)
        return f.x

    def run_ours():
        f = PositionEKF(x0, np.eye(2) * 0.01, Q)
        for z in readings:
            f.predict(DT)
            f.update(model, z)
        return f.x

    a, b = run_filterpy(), run_ours()
    assert np.linalg.norm(a - b) < 0.01, (a, b)   # same problem, same answer
    rate_fp = STEPS / best_time(run_filterpy, repeat=3)
    rate_ours = STEPS / best_time(run_ours, repeat=3)
    print("EKF predict + update, 4 RSS beacons, 2-D, one core")
    print(f"  filterpy ExtendedKalmanFilter {rate_fp:9.0f} updates/s")
    print(f"  hippoloc PositionEKF          {rate_ours:9.0f} updates/s  ({rate_ours / rate_fp:.2f}x)")
    print(f"  target >= filterpy: {'met' if rate_ours >= rate_fp else 'NOT met'}")


if __name__ == "__main__":
    main()
