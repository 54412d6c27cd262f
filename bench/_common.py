"""Shared helpers for the benchmarks: single-threaded maths and best-of-N timing."""

import os

# One core: the numbers are per core, and BLAS/FFT threads would blur the comparison.
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import time  # noqa: E402


def best_time(fn, repeat: int = 5, number: int = 1) -> float:
    """Best wall time of ``number`` calls over ``repeat`` rounds, per call (seconds)."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t) / number)
    return best


def example_problem(steps: int, seed: int = 0):
    """The example tank's 2-D RSS model at 0.4 m depth and ``steps`` readings at one point."""
    import sys
    from pathlib import Path

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from hippoloc.config import load_tank_config
    from hippoloc.em.model import RssModel
    from hippoloc.config import example_tank_path

    tank = load_tank_config(example_tank_path())
    model = RssModel.from_config(tank.em, tank.water, dims=2, plane_z_m=0.4)
    rng = np.random.default_rng(seed)
    truth = np.array([2.0, 1.2])
    return model, truth, [model.sample(truth, rng) for _ in range(steps)]
