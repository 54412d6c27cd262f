"""The exploration rollouts compiled with numba: K control sequences propagated through
eq. 4.44 with the flow belief's mean as drift (bilinear, eq. 4.43), and the concentration
belief's predictive variance a^T Sigma a at every rollout point (eq. 4.38), in one call.

The state is (x, y, z, heading); the controls per step are the heading rate U and, in depth
layers (a three-axis lattice, issue 22), the vertical speed W (z positive down, held within
[0, depth]). ``start`` is that state, or (x, y, z, heading, speed, heading_tau_s, speed_tau_s)
for a vehicle with a first-order response (explore.vehicle_model.derive_limits): each step's
heading demand is the heading plus U dt and the speed demand the cruise speed, the vehicle's
heading and speed approach them with those time constants, and it moves along the mean of
its heading and speed over the step (the exact mean of a first-order response to a step);
time constants of 0 are the unicycle of eq. 4.44. A plane is a lattice of one layer (``Lattice.kernel_geometry``: dims z = 1), where
the cell has four corners and z stays 0, so one kernel serves both.

Why compiled: the thesis configuration asks for 3 vehicles x 10 updates x 15 rollouts x 15
steps per second of mission; in numpy the per-step overhead of the drift lookups alone was
60-90 ms per control step, compiled the whole step takes about a millisecond
(bench/bench_explore.py). ``GMRFBelief.variance_at`` and ``mean_at`` are the numpy reference
the tests hold these kernels to.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _cell(px, py, pz, origin, spacing, dims, idx, w) -> int:
    """The cell of (px, py, pz): its vertex numbers and bilinear (one layer) or trilinear
    weights into idx and w, in Lattice.cells' order; returns the number of corners."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    fx = (px - origin[0]) / spacing[0]
    fy = (py - origin[1]) / spacing[1]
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
    if nz == 1:
        return 4
    fz = (pz - origin[2]) / spacing[2]
    k = min(max(int(np.floor(fz)), 0), nz - 2)
    az = min(max(fz - k, 0.0), 1.0)
    layer = nx * ny
    for c in range(4):
        idx[c + 4] = idx[c] + (k + 1) * layer
        idx[c] += k * layer
        w[c + 4] = w[c] * az
        w[c] *= 1 - az
    return 8


@njit(cache=True)
def _response(dt, tau):
    """(end, mean): the share of a step demand a first-order response of time constant tau
    has reached after dt, and its mean share over the step."""
    if tau <= 0.0:
        return 1.0, 1.0
    e = np.exp(-dt / tau)
    return 1.0 - e, 1.0 - tau / dt * (1.0 - e)


@njit(cache=True)
def _advance(x, y, z, a, v, u, vz, speed, dt, lag, origin, spacing, dims, zmax, flow_x, flow_y, idx, w):
    """One step of eq. 4.44 with the flow belief's mean (bilinear) as drift, and the vertical
    speed within [0, zmax]; with ``lag`` (heading end, heading mean, speed end, speed mean,
    _response's shares) the vehicle's first-order response. Leaves idx, w at the new
    position's cell; returns the new state and its cell's corners."""
    nc = _cell(x, y, z, origin, spacing, dims, idx, w)
    dx = 0.0
    dy = 0.0
    for c in range(nc):
        dx += w[c] * flow_x[idx[c]]
        dy += w[c] * flow_y[idx[c]]
    if lag[0] == 1.0 and lag[2] == 1.0:         # the unicycle: the demand reached at once
        a += u * dt
        x += (speed * np.cos(a) + dx) * dt
        y += (speed * np.sin(a) + dy) * dt
    else:
        a_mean = a + u * dt * lag[1]
        v_mean = speed - (speed - v) * (1.0 - lag[3])
        a += u * dt * lag[0]
        v = speed - (speed - v) * (1.0 - lag[2])
        x += (v_mean * np.cos(a_mean) + dx) * dt
        y += (v_mean * np.sin(a_mean) + dy) * dt
    z = min(max(z + vz * dt, 0.0), zmax)
    nc = _cell(x, y, z, origin, spacing, dims, idx, w)
    return x, y, z, a, v, nc


@njit(cache=True)
def _lag(start, speed, dt):
    """The start's speed and the response shares of _advance (1: none)."""
    lag = np.ones(4)
    if start.shape[0] < 7:
        return speed, lag
    lag[0], lag[1] = _response(dt, start[5])
    lag[2], lag[3] = _response(dt, start[6])
    return start[4], lag


@njit(cache=True, inline="always")
def _dot(w, row, idx, nc) -> float:
    """sum_c w[c] row[idx[c]], written out for the four corners of a plane (numba does not
    unroll a loop of a run-time length, and this is the kernels' innermost product: 1.7x
    the control step without it); the same sum, in the same order, as the loop."""
    if nc == 4:
        return w[0] * row[idx[0]] + w[1] * row[idx[1]] + w[2] * row[idx[2]] + w[3] * row[idx[3]]
    acc = 0.0
    for c in range(nc):
        acc += w[c] * row[idx[c]]
    return acc


@njit(cache=True)
def _store(pos, k, m, x, y, z):
    pos[k, m, 0] = x
    pos[k, m, 1] = y
    if pos.shape[2] == 3:
        pos[k, m, 2] = z


@njit(cache=True)
def unicycle_variance_rollouts(start, U, W, speed, dt, origin, spacing, dims, zmax, flow_x, flow_y,
                               cov, pos, var, noise_var=0.0, inner=None):
    """pos (K, N, 2 or 3) and var (K, N) for heading rates U and vertical speeds W (K, N) from
    start = (x, y, z, heading). With ``inner`` (vertex numbers) var is instead the reduction
    of the total predictive variance over those vertices that one measurement there would
    bring: ||Sigma a||^2 / (sigma^2 + a^T Sigma a), the A-optimality of eq. 4.4 for it."""
    K, N = U.shape
    idx = np.empty(8, np.int64)
    w = np.empty(8)
    v0, lag = _lag(start, speed, dt)
    for k in range(K):
        x, y, z, a, v = start[0], start[1], start[2], start[3], v0
        for m in range(N):
            x, y, z, a, v, nc = _advance(x, y, z, a, v, U[k, m], W[k, m], speed, dt, lag, origin, spacing, dims,
                                         zmax, flow_x, flow_y, idx, w)
            _store(pos, k, m, x, y, z)
            point_var = 0.0
            for r in range(nc):
                for c in range(nc):
                    point_var += w[r] * cov[idx[r], idx[c]] * w[c]
            if inner is None:
                var[k, m] = point_var
            else:
                g = 0.0
                for t in inner:
                    sa = _dot(w, cov[t], idx, nc)
                    g += sa * sa
                var[k, m] = g / (noise_var + point_var)


@njit(cache=True)
def unicycle_block_rollouts(start, U, W, speed, dt, origin, spacing, dims, zmax, flow_x, flow_y,
                            blocks, pos, var):
    """As unicycle_variance_rollouts, reading the variance from the per-cell covariance
    blocks of SparseGMRFBelief (large lattices) instead of a dense covariance."""
    K, N = U.shape
    idx = np.empty(8, np.int64)
    w = np.empty(8)
    v0, lag = _lag(start, speed, dt)
    nx, ny = dims[0], dims[1]
    for k in range(K):
        x, y, z, a, v = start[0], start[1], start[2], start[3], v0
        for m in range(N):
            x, y, z, a, v, nc = _advance(x, y, z, a, v, U[k, m], W[k, m], speed, dt, lag, origin, spacing, dims,
                                         zmax, flow_x, flow_y, idx, w)
            _store(pos, k, m, x, y, z)
            first = idx[0]
            cell = ((first // (nx * ny)) * (ny - 1) + (first // nx) % ny) * (nx - 1) + first % nx
            point_var = 0.0
            for r in range(nc):
                for c in range(nc):
                    point_var += w[r] * blocks[cell, r, c] * w[c]
            var[k, m] = point_var


@njit(cache=True)
def unicycle_sequential_rollouts(start, U, W, speed, dt, origin, spacing, dims, zmax, flow_x, flow_y,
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
    idx = np.empty(8, np.int64)
    w = np.empty(8)
    v0, lag = _lag(start, speed, dt)
    d = np.empty(N)
    for k in range(K):
        x, y, z, a, v = start[0], start[1], start[2], start[3], v0
        for m in range(N):
            x, y, z, a, v, nc = _advance(x, y, z, a, v, U[k, m], W[k, m], speed, dt, lag, origin, spacing, dims,
                                         zmax, flow_x, flow_y, idx, w)
            _store(pos, k, m, x, y, z)
            s = work[m]
            for t in range(n):
                s[t] = _dot(w, cov[t], idx, nc)
            for j in range(m):
                sj = work[j]
                c = _dot(w, sj, idx, nc) / d[j]
                for t in range(n):
                    s[t] -= c * sj[t]
            d[m] = noise_var + _dot(w, s, idx, nc)
            g = 0.0
            for t in inner:
                g += s[t] * s[t]
            gain[k, m] = g / d[m]
