"""How far is there to go (issue 22): the total variance of the thesis belief after the same
number of samples as a mission takes (vehicles x steps, taken vehicles at a time), placed by a
greedy A-optimal design free of motion limits: each next sample where it reduces the total
predictive variance at the inner vertices most, over a 0.1 m grid of the domain. Greedy
selection is the standard stand-in for the A-optimal design (the exact one is combinatorial);
no controller whose vehicles move at 0.5 m/s can place its samples better than a design that
can put each one anywhere, so its second-half average is the floor the table is measured from.
With the scenario's forgetting (the advection-diffusion case) the design's belief forgets as
the fleet's does; in depth layers the candidates are a 0.25 m grid of the volume.

Run:  python studies/explore_bound.py [SCENARIO]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def greedy_design(belief, candidates, samples: int, per_step: int, forgetting: float = 1.0) -> np.ndarray:
    """The total inner variance after each group of ``per_step`` samples, chosen greedily; with
    ``forgetting`` < 1 the belief forgets (eq. 4.33) before each group, as the fleet's does.
    S = A Sigma (the candidates' Sigma a) is kept up to date by the same rank-one downdates as
    Sigma, O(candidates x vertices) a sample, so that a 3-D lattice's 20,000 candidates fit."""
    lat = belief.lattice
    inner = lat.inner()
    A = lat.observation(candidates)                   # sparse (candidates, n)
    cov = belief.cov.copy()
    prior = belief.prior_cov
    S = np.asarray(A @ cov)
    S_prior = np.asarray(A @ prior)
    out = [np.trace(cov[np.ix_(inner, inner)])]
    for k in range(samples):
        if forgetting < 1.0 and k % per_step == 0:
            f2 = forgetting * forgetting
            cov = f2 * cov + (1 - f2) * prior
            S = f2 * S + (1 - f2) * S_prior
        a_s = np.asarray(A.multiply(S).sum(axis=1)).ravel()             # a_c^T Sigma a_c
        gain = np.sum(S[:, inner] ** 2, axis=1) / (belief.noise_var + a_s)
        c = int(np.argmax(gain))
        s = S[c].copy()
        d = belief.noise_var + a_s[c]
        cov -= np.outer(s, s) / d
        S -= np.outer(np.asarray(A @ s).ravel(), s) / d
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
    step = 0.1 if len(size) == 2 else 0.25            # in depth layers: 0.25 m (21,800 points)
    axes = [np.arange(0.0, L + 1e-9, step) for L in size]
    candidates = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(size))
    steps = int(round(sc.duration_s / sc.pi.dt_s))
    # as a mission's series (fleet.explore): the prior's, then the total variance after each
    # step's samples (vehicles of them), steps + 1 values; the second half averaged
    series = greedy_design(belief, candidates, sc.vehicles * steps, sc.vehicles, sc.forgetting)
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
