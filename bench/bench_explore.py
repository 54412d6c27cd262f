"""Exploration: one PI-GMRF control step of the thesis configuration (3 vehicles, K = 15,
10 updates, N = 15, 144 vertices plus the border ring) with the compiled rollouts, against a
plain per-rollout Python loop on the same problem (each rollout stepped and its variance read
one point at a time from the belief); and a belief update (3 measurements) by the rank-one
covariance downdate against re-inverting the posterior precision densely. Same process.

Target: <= 10 ms per control step on one core (thesis: ~200 ms on a 2.66 GHz quad core), for
the thesis' form, pi-lookahead (issue 22) and the sequential field cost alike.
Run: python bench/bench_explore.py
"""

import sys
from pathlib import Path

import _common  # noqa: F401
from _common import best_time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.explore.gmrf import GMRFBelief, Lattice  # noqa: E402
from hippoloc.explore.pi_control import PIController, PISettings  # noqa: E402
from hippoloc.explore.rollouts import unicycle_variance_rollouts  # noqa: E402


def main():
    lat = Lattice()
    rng = np.random.default_rng(0)
    conc = GMRFBelief(lat, 0.3)
    conc.update(rng.uniform(0, 10, (90, 2)), rng.normal(size=90))
    zero = np.zeros(lat.n)
    inner = lat.inner()
    s = PISettings()
    states = [np.array([x, 9.5, -np.pi / 2]) for x in (3.0, 5.0, 7.0)]
    geometry = (s.speed_m_s, s.dt_s, *lat.kernel_geometry(), 0.0)

    def start(st):                       # the kernels' start: x, y, z, heading
        return np.array([st[0], st[1], 0.0, st[2]])

    def compiled_rollout(st):
        def run(U):
            K, N, _ = U.shape
            pos, var = np.empty((K, N, 2)), np.empty((K, N))
            rates = np.ascontiguousarray(U[..., 0])
            unicycle_variance_rollouts(start(st), rates, np.zeros_like(rates), *geometry, zero, zero, conc.cov, pos,
                                       var, conc.noise_var, inner)
            return pos, -var
        return run

    def loop_rollout(st):
        def run(U):
            K, N, _ = U.shape
            pos, cost = np.empty((K, N, 2)), np.empty((K, N))
            for k in range(K):
                x, y, a = st
                for m in range(N):
                    a += U[k, m, 0] * s.dt_s
                    x += s.speed_m_s * np.cos(a) * s.dt_s
                    y += s.speed_m_s * np.sin(a) * s.dt_s
                    pos[k, m] = x, y
                    idx, w = lat.cells(np.array([x, y]))
                    sa = (conc.cov[:, idx] * w).sum(axis=1)
                    cost[k, m] = -np.sum(sa[inner] ** 2) / (conc.noise_var + (w * sa[idx]).sum())
            return pos, cost
        return run

    from hippoloc.explore.rollouts import unicycle_sequential_rollouts

    work = np.empty((s.horizon, lat.n))

    def sequential_rollout(st):
        def run(U):
            K, N, _ = U.shape
            pos, gain = np.empty((K, N, 2)), np.empty((K, N))
            rates = np.ascontiguousarray(U[..., 0])
            unicycle_sequential_rollouts(start(st), rates, np.zeros_like(rates), *geometry, zero, zero, conc.cov,
                                         pos, gain, conc.noise_var, inner, work)
            return pos, -gain
        return run

    def step(make, settings=s):
        others = []
        for i, st in enumerate(states):
            c = PIController(settings, np.random.default_rng(i))
            _, path = c.plan(st, None, None, others, rollout=make(st))
            others.append(path)

    import dataclasses

    from hippoloc.explore.fleet import LOOKAHEAD

    look = dataclasses.replace(s, **LOOKAHEAD)
    step(compiled_rollout)
    step(sequential_rollout)
    t_fast = best_time(lambda: step(compiled_rollout), repeat=7, number=3)
    t_look = best_time(lambda: step(compiled_rollout, look), repeat=7, number=3)
    t_seq = best_time(lambda: step(sequential_rollout), repeat=7, number=3)
    t_loop = best_time(lambda: step(loop_rollout), repeat=2, number=1)
    print("one control step, 3 vehicles x 10 updates x 15 rollouts x 15 steps, 196 vertices:")
    print(f"  compiled rollouts:         {t_fast * 1e3:8.2f} ms")
    print(f"  per-rollout Python loop:   {t_loop * 1e3:8.1f} ms   ({t_loop / t_fast:.0f}x slower)")
    print(f"  pi-lookahead (its settings, 24 rollouts x 5 steps): {t_look * 1e3:8.2f} ms "
          f"({t_loop / t_look:.0f}x faster than the loop)")
    print(f"  sequential field cost (thesis settings): {t_seq * 1e3:8.2f} ms ({t_loop / t_seq:.0f}x faster than the loop)")

    pts = rng.uniform(0, 10, (3, 2))
    z = rng.normal(size=3)
    base = GMRFBelief(lat, 0.3)

    def rank_one():
        b = GMRFBelief.__new__(GMRFBelief)
        b.__dict__.update(base.__dict__)
        b.cov, b.mean = base.cov.copy(), base.mean.copy()
        b.update(pts, z)

    A = lat.observation(pts)
    Qd = base.Q.toarray()

    def dense():
        np.linalg.inv(Qd + (A.T @ A).toarray() / 0.3)

    t_r1 = best_time(rank_one, repeat=7, number=20)
    t_dense = best_time(dense, repeat=7, number=5)
    print("belief update, 3 measurements, 196 vertices:")
    print(f"  rank-one downdates:        {t_r1 * 1e3:8.3f} ms")
    print(f"  dense posterior inverse:   {t_dense * 1e3:8.3f} ms   ({t_dense / t_r1:.1f}x slower)")


def large():
    """10,000 vertices (100 x 100 inside, 10,404 with the border) and 1,000 rollouts: the sparse
    belief (SparseGMRFBelief) and the block rollouts; one vehicle's control step (10 updates x
    1,000 rollouts x 15 steps) and one belief update of 3 measurements."""
    import time

    from hippoloc.explore.gmrf import SparseGMRFBelief
    from hippoloc.explore.rollouts import unicycle_block_rollouts

    lat = Lattice((10.0, 10.0), (100, 100))
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    b = SparseGMRFBelief(lat, 0.3)
    t_prior = time.perf_counter() - t
    for _ in range(10):
        b.update(rng.uniform(0, 10, (3, 2)), rng.normal(size=3))
    zero = np.zeros(lat.n)
    s = PISettings(rollouts=1000)
    st = np.array([5.0, 9.5, -np.pi / 2])

    def run(U):
        K, N, _ = U.shape
        pos, var = np.empty((K, N, 2)), np.empty((K, N))
        rates = np.ascontiguousarray(U[..., 0])
        unicycle_block_rollouts(np.array([st[0], st[1], 0.0, st[2]]), rates, np.zeros_like(rates), s.speed_m_s,
                                s.dt_s, *lat.kernel_geometry(), 0.0, zero, zero, b.blocks, pos, var)
        return pos, -var

    c = PIController(s, np.random.default_rng(1))
    c.plan(st, None, None, (), rollout=run)
    t_step = best_time(lambda: c.plan(st, None, None, (), rollout=run), repeat=5, number=1)
    pts, z = rng.uniform(0, 10, (3, 2)), rng.normal(size=3)
    t_upd = best_time(lambda: b.update(pts, z), repeat=3, number=1)
    print(f"{lat.n} vertices, sparse belief (prior blocks {t_prior:.1f} s, once):")
    print(f"  control step, 1 vehicle, 10 updates x 1000 rollouts x 15 steps: {t_step * 1e3:7.1f} ms")
    print(f"  belief update, 3 measurements (factorisation + solves + blocks): {t_upd * 1e3:7.1f} ms")


if __name__ == "__main__":
    main()
    large()
