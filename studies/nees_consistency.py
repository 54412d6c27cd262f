"""Filter consistency study: NEES of the EKF and the particle filter over Monte Carlo runs.

The truth follows the filters' own process model (a random walk, reflected at the edges of the
beacons' bounding box shrunk by 0.3 m, so that it stays off the beacons where the URSM is
singular) and the readings come from the shared RSS measurement model. For N runs, the NEES
averaged over the runs at each step lies in [chi2.ppf(0.025, N d), chi2.ppf(0.975, N d)] / N for
a consistent filter (Bar-Shalom, Li, Kirubarajan, Estimation with Applications to Tracking and
Navigation, 5.4.2), at about 95 % of the steps; the grand average is near d.

Run:  python studies/nees_consistency.py [--runs 20] [--duration 600]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hippoloc.config import load_tank_config  # noqa: E402
from hippoloc.em.model import RssModel  # noqa: E402
from hippoloc.em.simulate import example_tank_path  # noqa: E402
from hippoloc.pipeline import EMLocalizer  # noqa: E402
from hippoloc.trajectories import random_walk_path  # noqa: E402

WARMUP_S = 5.0


def nees_run(method: str, seed: int, duration_s: float, rate_hz: float = 5.0, q: float = 2e-3,
             n_particles: int = 2000) -> np.ndarray:
    """NEES at each step after the warm-up of one simulated run."""
    tank = load_tank_config(example_tank_path())
    model = RssModel.from_config(tank.em, tank.water, dims=2, plane_z_m=0.4)
    rng = np.random.default_rng(seed)
    b = model.beacons_m[:, :2]
    low, high = b.min(0) + 0.3, b.max(0) - 0.3
    path = random_walk_path(low, high, duration_s, 1.0 / rate_hz, q, rng, z_m=0.4)
    loc = EMLocalizer(model, np.zeros(2), np.asarray(tank.tank.size_m[:2]), method, q,
                      n_particles, seed)
    out = []
    for t, p in zip(path.times_s, path.points_m):
        est = loc.add_rss(float(t), model.sample(p[:2], rng))
        if t >= WARMUP_S:
            e = est.x - p[:2]
            out.append(float(e @ np.linalg.solve(est.P, e)))
    return np.array(out)


def consistency(method: str, runs: int, duration_s: float, first_seed: int = 0, dims: int = 2,
                **kw) -> dict:
    nees = np.array([nees_run(method, first_seed + s, duration_s, **kw) for s in range(runs)])
    per_step = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], runs * dims) / runs
    return {"grand_mean": float(nees.mean()), "band": (float(lo), float(hi)),
            "share_inside": float(np.mean((per_step >= lo) & (per_step <= hi))),
            "steps": int(nees.shape[1])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds per run")
    a = ap.parse_args()
    for method in ("ekf", "pf"):
        r = consistency(method, a.runs, a.duration)
        print(f"{method}: grand average NEES {r['grand_mean']:.3f} (consistent: 2); "
              f"{a.runs}-run average inside its 95 % band [{r['band'][0]:.3f}, {r['band'][1]:.3f}] "
              f"at {r['share_inside']:.1%} of {r['steps']} steps")


if __name__ == "__main__":
    main()
