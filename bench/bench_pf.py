"""Particle filter: time per update (random-walk prediction + weighting + resampling when the
effective sample size drops) for M = 1e3, 1e4, 1e5, against a plain numpy SIR update run on
the same readings in the same process.

  plain     float64 (M, 2) particles, Generator.standard_normal, broadcast likelihood,
            resampling (searchsorted) at every step, as a direct transcription of eqs. 3.24-3.26
  hippoloc  hippoloc.estimation.pf.ParticleFilter (float32 column layout, Box-Muller noise,
            O(M) systematic resampling when ESS < M/2)
Target: M = 1e4 in <= 0.5 ms.   Run: python bench/bench_pf.py
"""

import sys
from pathlib import Path

import _common  # noqa: F401
from _common import best_time, example_problem

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.em import ursm  # noqa: E402
from hippoloc.estimation.pf import ParticleFilter  # noqa: E402

DT, Q, STEPS = 0.05, 2e-3, 200


class PlainSIR:
    def __init__(self, m, model, rng):
        self.m, self.model, self.rng = m, model, rng
        self.x = rng.uniform([0, 0], [4.0, 2.4], size=(m, 2))

    def step(self, z):
        mdl = self.model
        self.x += self.rng.standard_normal(self.x.shape) * np.sqrt(Q * DT)
        d = self.x[:, None, :] - mdl.beacons_m[None, :, :2]
        r = np.sqrt((d**2).sum(-1) + (mdl.plane_z_m - mdl.beacons_m[:, 2]) ** 2)
        h = ursm.rss_db(r, mdl.alpha_np_per_m, mdl.gamma_db)
        sig = mdl.sigma0_db + mdl.slope_db_per_m * r
        ll = (-0.5 * ((z - h) / sig) ** 2 - np.log(sig)).sum(1)
        w = np.exp(ll - ll.max())
        w /= w.sum()
        idx = np.searchsorted(np.cumsum(w), (self.rng.random() + np.arange(self.m)) / self.m)
        self.x = self.x[np.minimum(idx, self.m - 1)]
        return self.x.mean(0)


def main():
    model, truth, readings = example_problem(STEPS)
    print("particle filter update (predict + weight + resample), 4 beacons, 2-D, one core")
    print(f"{'M':>8} {'plain ms':>10} {'hippoloc ms':>12} {'speed-up':>9}")
    per = {}
    for m in (1_000, 10_000, 100_000):
        steps = STEPS if m < 100_000 else 40

        def run_plain():
            f = PlainSIR(m, model, np.random.default_rng(1))
            for z in readings[:steps]:
                f.step(z)

        def run_ours():
            f = ParticleFilter(m, [0, 0], [4.0, 2.4], Q, np.random.default_rng(1))
            for z in readings[:steps]:
                f.predict(DT)
                f.update(model, z)

        tp = best_time(run_plain, repeat=3) / steps
        to = best_time(run_ours, repeat=3) / steps
        per[m] = to
        print(f"{m:>8} {tp * 1e3:>10.3f} {to * 1e3:>12.3f} {tp / to:>8.1f}x")
    print(f"scaling: 1e3->1e4 x{per[10_000] / per[1_000]:.1f}, 1e4->1e5 x{per[100_000] / per[10_000]:.1f}; "
          f"target M=1e4 <= 0.5 ms: {'met' if per[10_000] <= 5e-4 else 'NOT met'}")


if __name__ == "__main__":
    main()
