"""How far is there to go (issue 22): the total variance of the thesis belief after the same
number of samples as a mission takes (vehicles x steps, taken vehicles at a time), placed by a
greedy A-optimal design free of motion limits: each next sample where it reduces the total
predictive variance at the inner vertices most, over a 0.1 m grid of the domain. Greedy
selection is the standard stand-in for the A-optimal design (the exact one is combinatorial);
no controller whose vehicles move at 0.5 m/s can place its samples better than a design that
can put each one anywhere, so its second-half average is the floor the table is measured from.

Run:  python studies/explore_bound.py [SCENARIO]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def greedy_design(belief, candidates, samples: int, per_step: int) -> np.ndarray:
    """The total inner variance after each group of ``per_step`` samples, chosen greedily."""
    lat = belief.lattice
    inner = lat.inner()
    idx, w = lat.cells(candidates)
    A = np.zeros((len(candidates), lat.n))
    np.add.at(A, (np.arange(len(candidates))[:, None], idx), w)
    cov = belief.cov.copy()
    out = [np.trace(cov[np.ix_(inner, inner)])]
    for k in range(samples):
        S = A @ cov                                   # rows: Sigma a_c
        gain = np.sum(S[:, inner] ** 2, axis=1) / (belief.noise_var + np.sum(S * A, axis=1))
        c = int(np.argmax(gain))
        s = S[c]
        cov -= np.outer(s, s) / (belief.noise_var + s @ A[c])
        if (k + 1) % per_step == 0:
            out.append(np.trace(cov[np.ix_(inner, inner)]))
    return np.array(out)


def main(argv=None) -> int:
    from hippoloc.explore.gmrf import GMRFBelief
    from hippoloc.explore.scenario import load_scenario

    argv = sys.argv[1:] if argv is None else argv
    path = argv[0] if argv else str(ROOT / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml")
    sc = load_scenario(path)
    belief = GMRFBelief(sc.lattice, sc.concentration_var)
    size = sc.lattice.size_m
    g = np.arange(0.0, size[0] + 1e-9, 0.1)
    h = np.arange(0.0, size[1] + 1e-9, 0.1)
    candidates = np.array([(x, y) for x in g for y in h])
    steps = int(round(sc.duration_s / sc.pi.dt_s))
    # as a mission's series (fleet.explore): the prior's, then the total variance after each
    # step's samples (vehicles of them), steps + 1 values; the second half averaged
    series = greedy_design(belief, candidates, sc.vehicles * steps, sc.vehicles)
    half = len(series) // 2
    print(f"{sc.name}: {sc.vehicles} x {steps} samples placed by a greedy A-optimal design, "
          f"{len(candidates)} candidate points")
    print(f"  total variance: prior {series[0]:.2f}, after {sc.vehicles} samples {series[1]:.2f}, after all {series[-1]:.2f}")
    print(f"  second-half average (the table's metric): {series[half:].mean():.2f}")
    below = np.nonzero(series < sc.crossing_variance)[0]
    print(f"  crossing {sc.crossing_variance:g}: after {below[0] * sc.pi.dt_s:g} s" if below.size else "  never crosses")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
