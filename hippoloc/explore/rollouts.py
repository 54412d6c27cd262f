"""The exploration rollouts compiled with numba: K heading-rate sequences propagated through
eq. 4.44 with the flow belief's mean as drift (bilinear, eq. 4.43), and the concentration
belief's predictive variance a^T Sigma a at every rollout point (eq. 4.38), in one call.

Why compiled: the thesis configuration asks for 3 vehicles x 10 updates x 15 rollouts x 15
steps per second of mission; in numpy the per-step overhead of the drift lookups alone was
60-90 ms per control step, compiled the whole step takes about a millisecond
(bench/bench_explore.py). ``GMRFBelief.variance_at`` and ``mean_at`` are the numpy reference
the tests hold this kernel to.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _cell(px, py, ox, oy, hx, hy, nx, ny, idx, w):
    fx = (px - ox) / hx
    fy = (py - oy) / hy
    i = min(max(int(np.floor(fx)), 0), nx - 2)
    j = min(max(int(np.floor(fy)), 0), ny - 2)
    ax = min(max(fx - i, 0.0), 1.0)
    ay = min(max(fy - j, 0.0), 1.0)
    idx[0] = j * nx + i
    idx[1] = j * nx + i + 1
    idx[2] = (j + 1) * nx + i + 1
    idx[3] = (j + 1) * nx + i
    w[0] = (1 - ax) * (1 - ay)
    w[1] = ax * (1 - ay)
    w[2] = ax * ay
    w[3] = (1 - ax) * ay


@njit(cache=True)
def _advance(x, y, a, u, speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y, idx, w):
    """One step of eq. 4.44 with the flow belief's mean (bilinear) as drift; leaves idx, w
    at the new position's cell."""
    a += u * dt
    _cell(x, y, ox, oy, hx, hy, nx, ny, idx, w)
    dx = 0.0
    dy = 0.0
    for c in range(4):
        dx += w[c] * flow_x[idx[c]]
        dy += w[c] * flow_y[idx[c]]
    x += (speed * np.cos(a) + dx) * dt
    y += (speed * np.sin(a) + dy) * dt
    _cell(x, y, ox, oy, hx, hy, nx, ny, idx, w)
    return x, y, a


@njit(cache=True)
def unicycle_variance_rollouts(x0, y0, a0, U, speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y,
                               cov, pos, var, noise_var=0.0, inner=None):
    """pos (K, N, 2) and var (K, N) for heading rates U (K, N) from (x0, y0, a0). With
    ``inner`` (vertex numbers) var is instead the reduction of the total predictive variance
    over those vertices that one measurement there would bring: ||Sigma a||^2 / (sigma^2 +
    a^T Sigma a), the A-optimality of eq. 4.4 for that measurement."""
    K, N = U.shape
    idx = np.empty(4, np.int64)
    w = np.empty(4)
    for k in range(K):
        x, y, a = x0, y0, a0
        for m in range(N):
            x, y, a = _advance(x, y, a, U[k, m], speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y, idx, w)
            pos[k, m, 0] = x
            pos[k, m, 1] = y
            v = 0.0
            for r in range(4):
                for c in range(4):
                    v += w[r] * cov[idx[r], idx[c]] * w[c]
            if inner is None:
                var[k, m] = v
            else:
                g = 0.0
                for t in inner:
                    sa = w[0] * cov[t, idx[0]] + w[1] * cov[t, idx[1]] + w[2] * cov[t, idx[2]] + w[3] * cov[t, idx[3]]
                    g += sa * sa
                var[k, m] = g / (noise_var + v)


@njit(cache=True)
def unicycle_block_rollouts(x0, y0, a0, U, speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y,
                            blocks, pos, var):
    """As unicycle_variance_rollouts, reading the variance from the per-cell 4 x 4 covariance
    blocks of SparseGMRFBelief (large lattices) instead of a dense covariance."""
    K, N = U.shape
    idx = np.empty(4, np.int64)
    w = np.empty(4)
    for k in range(K):
        x, y, a = x0, y0, a0
        for m in range(N):
            x, y, a = _advance(x, y, a, U[k, m], speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y, idx, w)
            pos[k, m, 0] = x
            pos[k, m, 1] = y
            cell = (idx[0] // nx) * (nx - 1) + idx[0] % nx
            v = 0.0
            for r in range(4):
                for c in range(4):
                    v += w[r] * blocks[cell, r, c] * w[c]
            var[k, m] = v


@njit(cache=True)
def unicycle_sequential_rollouts(x0, y0, a0, U, speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y,
                                 cov, pos, gain, noise_var, inner, work):
    """As unicycle_variance_rollouts with ``inner``, but each step of a rollout is scored by
    the reduction of the total predictive variance its measurement brings *given the rollout's
    earlier measurements*: with Sigma_0 = cov and s_m = Sigma_{m-1} a_m,

        s_m = Sigma a_m - sum_{j<m} s_j (s_j^T a_m) / d_j,   d_m = sigma^2 + a_m^T s_m,
        gain[k, m] = ||s_m[inner]||^2 / d_m,

    so the gains of a rollout sum to the exact reduction of the whole path's measurements
    (sequential rank-one conditioning, eqs. 4.37-4.38), and a cell the rollout already measured
    is not counted again. ``work`` (N, n) holds the rollout's s_j, n the lattice's vertices."""
    K, N = U.shape
    n = cov.shape[0]
    idx = np.empty(4, np.int64)
    w = np.empty(4)
    d = np.empty(N)
    for k in range(K):
        x, y, a = x0, y0, a0
        for m in range(N):
            x, y, a = _advance(x, y, a, U[k, m], speed, dt, ox, oy, hx, hy, nx, ny, flow_x, flow_y, idx, w)
            pos[k, m, 0] = x
            pos[k, m, 1] = y
            s = work[m]
            for t in range(n):
                s[t] = w[0] * cov[t, idx[0]] + w[1] * cov[t, idx[1]] + w[2] * cov[t, idx[2]] + w[3] * cov[t, idx[3]]
            for j in range(m):
                sj = work[j]
                c = (w[0] * sj[idx[0]] + w[1] * sj[idx[1]] + w[2] * sj[idx[2]] + w[3] * sj[idx[3]]) / d[j]
                for t in range(n):
                    s[t] -= c * sj[t]
            v = w[0] * s[idx[0]] + w[1] * s[idx[1]] + w[2] * s[idx[2]] + w[3] * s[idx[3]]
            d[m] = noise_var + v
            g = 0.0
            for t in inner:
                g += s[t] * s[t]
            gain[k, m] = g / d[m]
