"""Filter consistency study: NEES of the EKF and the particle filter over Monte Carlo runs.

The truth follows the filters' own process model (a random walk, reflected at the edges of the
beacons' bounding box shrunk by 0.3 m, so that it stays off the beacons where the URSM is
singular) and the readings come from the shared RSS measurement model. For N runs, the NEES
averaged over the runs at each step lies in [chi2.ppf(0.025, N d), chi2.ppf(0.975, N d)] / N for
a consistent filter (Bar-Shalom, Li, Kirubarajan, Estimation with Applications to Tracking and
Navigation, 5.4.2), at about 95 % of the steps; the grand average is near d.

The constant-velocity EKF is checked the same way on a truth that moves with white
acceleration (drawn by this script's own generator, reflected at the same box).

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
from hippoloc.config import example_tank_path  # noqa: E402
from hippoloc.localization.localizer import EMLocalizer  # noqa: E402
from hippoloc.simulation.receiver_paths import random_walk_path  # noqa: E402

WARMUP_S = 5.0
CV_Q = 1e-4        # m^2/s^3, runs of CV_DURATION_S: speeds of ~0.05 m/s, most motions stay in the tank
CV_DURATION_S = 40.0


def constant_velocity_path(low, high, duration_s: float, dt_s: float, q: float, rng,
                           tries: int = 1000) -> np.ndarray:
    """Positions (n, 2) of a constant-velocity motion driven by white acceleration of spectral
    density q (exact discretisation, drawn from its 2x2 covariance per axis by this script,
    not by the filter's code), from rest near the middle of the box [low, high]. A motion that
    leaves the box is drawn again (a reflection would be an acceleration the model does not
    have, and the NEES would measure that instead of the filter)."""
    n = int(round(duration_s / dt_s)) + 1
    L = np.linalg.cholesky(q * np.array([[dt_s ** 3 / 3, dt_s ** 2 / 2], [dt_s ** 2 / 2, dt_s]]))
    for _ in range(tries):
        p = rng.uniform(low + 0.4 * (high - low), high - 0.4 * (high - low))
        w = np.einsum("ij,kjl->kil", L, rng.standard_normal((n - 1, 2, 2)))   # (steps, pos/vel, axes)
        v = np.vstack([np.zeros(2), np.cumsum(w[:, 1], axis=0)])
        out = np.vstack([p, p + np.cumsum(dt_s * v[:-1] + w[:, 0], axis=0)])
        if np.all(out >= low) and np.all(out <= high):
            return out
    raise RuntimeError("no motion stayed inside the box: lower q or the duration")


def nees_run(method: str, seed: int, duration_s: float, rate_hz: float = 5.0, q: float = 2e-3,
             n_particles: int = 2000, process: str = "random_walk") -> np.ndarray:
    """NEES of the position at each step after the warm-up of one simulated run; with
    ``process="constant_velocity"`` the truth moves with white acceleration of density q
    (m^2/s^3) and the EKF runs the constant-velocity model."""
    tank = load_tank_config(example_tank_path())
    model = RssModel.from_config(tank.em, tank.water, dims=2, plane_z_m=0.4)
    rng = np.random.default_rng(seed)
    b = model.beacons_m[:, :2]
    low, high = b.min(0) + 0.3, b.max(0) - 0.3
    if process == "constant_velocity":
        size = np.asarray(tank.tank.size_m[:2])
        pts = constant_velocity_path(np.full(2, 0.3), size - 0.3, duration_s, 1.0 / rate_hz, q, rng)
        path = type("P", (), {"times_s": np.arange(len(pts)) / rate_hz, "points_m": pts})
    else:
        path = random_walk_path(low, high, duration_s, 1.0 / rate_hz, q, rng, z_m=0.4)
    loc = EMLocalizer(model, np.zeros(2), np.asarray(tank.tank.size_m[:2]), method, q,
                      n_particles, seed, process=process)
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
    for method, kw in (("ekf", {}), ("pf", {}),
                       ("ekf", {"process": "constant_velocity", "q": CV_Q})):
        r = consistency(method, a.runs, CV_DURATION_S if kw else a.duration, **kw)
        name = method + (" constant-velocity" if kw else " random walk")
        print(f"{name}: grand average NEES {r['grand_mean']:.3f} (consistent: 2); "
              f"{a.runs}-run average inside its 95 % band [{r['band'][0]:.3f}, {r['band'][1]:.3f}] "
              f"at {r['share_inside']:.1%} of {r['steps']} steps")


if __name__ == "__main__":
    main()
