"""Calibration studies over simulated calibration grids (full chain: I/Q -> RSS -> fit).

1. Coverage: over N seeds, how often the true alpha_i and Gamma_i lie inside the fitted 95 %
   intervals (estimate +- 1.96 standard errors). Target: 90 % to 99 %.
2. Reflections: with a share of the grid positions biased by a reflection, the mean error of
   the robust fit and of plain least squares, in standard errors. Target: robust below one,
   plain above.

Run:  python studies/calibration_coverage.py [--seeds 100] [--reflection-seeds 20]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hippoloc.calibration.file import load_calibration  # noqa: E402
from hippoloc.calibration.run import calibrate  # noqa: E402
from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.em.simulate import EMSimSettings, simulate_em  # noqa: E402


def errors_in_se(seed: int, method: str = "robust", **sim) -> tuple[np.ndarray, np.ndarray]:
    """(alpha error, Gamma error) per beacon, each in units of its fitted standard error."""
    return errors_by_method(seed, (method,), **sim)[method]


def errors_by_method(seed: int, methods, **sim) -> dict:
    """errors_in_se for each fitting method on one simulated grid (the simulation is most of
    the cost: made once for all methods)."""
    with tempfile.TemporaryDirectory() as tmp:
        d = simulate_em(Path(tmp) / "cal", EMSimSettings("calibration-grid", seed=seed, **sim))
        ds = load_dataset(d)
        true = {b.id: b for b in load_calibration(ds.true_model_path).beacons}
        out = {}
        for method in methods:
            result = calibrate(ds, method)
            out[method] = (
                np.array([(f.alpha_np_per_m - true[f.id].alpha_np_per_m) / f.alpha_se for f in result.fits]),
                np.array([(f.gamma_db - true[f.id].gamma_db) / f.gamma_se for f in result.fits]))
    return out


def coverage(seeds: range) -> dict:
    z = np.array([np.concatenate(errors_in_se(s)) for s in seeds])   # (seeds, 2 N)
    n = z.shape[1] // 2
    inside = np.abs(z) <= 1.96
    return {"alpha": float(inside[:, :n].mean()), "gamma": float(inside[:, n:].mean()),
            "all": float(inside.mean()), "intervals": int(inside.size)}


def reflection_bias(seeds: range, fraction: float = 0.1, bias_db: float = 6.0) -> dict:
    out = {}
    methods = ("robust", "plain")
    per_seed = [errors_by_method(s, methods, reflection_fraction=fraction, reflection_bias_db=bias_db)
                for s in seeds]
    for method in methods:
        z = np.array([np.concatenate(e[method]) for e in per_seed])
        n = z.shape[1] // 2
        # The bias of the fit in standard errors: the mean error over seeds, per parameter.
        out[method] = {"alpha_bias_se": float(np.abs(z[:, :n].mean(0)).max()),
                       "gamma_bias_se": float(np.abs(z[:, n:].mean(0)).max()),
                       # every beacon gets the same corruption: pooled over beacons too
                       "alpha_pooled_se": float(z[:, :n].mean()),
                       "gamma_pooled_se": float(z[:, n:].mean())}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--reflection-seeds", type=int, default=20)
    a = ap.parse_args()
    c = coverage(range(a.seeds))
    print(f"coverage of the 95 % intervals over {a.seeds} seeds ({c['intervals']} intervals): "
          f"alpha {c['alpha']:.1%}, Gamma {c['gamma']:.1%}, all {c['all']:.1%} (target 90-99 %)")
    r = reflection_bias(range(1000, 1000 + a.reflection_seeds))
    for m, v in r.items():
        print(f"10 % of positions +6 dB, {m:>6}: mean error over {a.reflection_seeds} seeds, worst "
              f"beacon: alpha {v['alpha_bias_se']:.2f} SE, Gamma {v['gamma_bias_se']:.2f} SE; "
              f"pooled over beacons: alpha {v['alpha_pooled_se']:+.2f} SE, "
              f"Gamma {v['gamma_pooled_se']:+.2f} SE")


if __name__ == "__main__":
    main()
