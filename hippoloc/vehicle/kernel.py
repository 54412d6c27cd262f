"""The dynamics' right-hand side compiled with numba: the same equations as
``Dynamics.rhs_reference`` (tests compare them to 1e-12), one loop over the batch.

Why compiled: a rollout calls the right-hand side thousands of times a second on batches of
1-20 states, where numpy's per-call overhead (~100 small array operations, ~90 us) dominates;
compiled, one call on 17 states takes a few microseconds. ``rhs_one`` is the per-state body
that the path follower's compiled rollout (control/rhsc.py) calls, so the model stays one.
"""

from __future__ import annotations

import numpy as np

from numba import njit

# parameter vector layout: m, J(3), A_t(3), A_r(3), dl_t(3), dq_t(3), dl_r(3), dq_r(3),
# net weight, coriolis_a (0/1)
N_PARAMS = 25


def pack(dyn) -> np.ndarray:
    return np.r_[dyn.m, dyn.J, dyn.A_t, dyn.A_r, dyn.dl_t, dyn.dq_t, dyn.dl_r, dyn.dq_r,
                 dyn.net_weight_n, 1.0 if dyn.coriolis_a else 0.0].astype(float)


@njit(cache=True)
def rhs_one(x, tau, P, out):
    """xi_dot of one state x (13,) under the body wrench tau (6,) into out (13,)."""
    m = P[0]
    Jx, Jy, Jz = P[1], P[2], P[3]
    Au, Av, Aw = P[4], P[5], P[6]
    Ap, Aq, Ar = P[7], P[8], P[9]
    gw = P[22]
    e0, e1, e2, e3 = x[3], x[4], x[5], x[6]
    u, v, w = x[7], x[8], x[9]
    p, q, r = x[10], x[11], x[12]
    r00 = 1 - 2 * (e2 * e2 + e3 * e3)
    r01 = 2 * (e1 * e2 - e3 * e0)
    r02 = 2 * (e1 * e3 + e2 * e0)
    r10 = 2 * (e1 * e2 + e3 * e0)
    r11 = 1 - 2 * (e1 * e1 + e3 * e3)
    r12 = 2 * (e2 * e3 - e1 * e0)
    r20 = 2 * (e1 * e3 - e2 * e0)
    r21 = 2 * (e2 * e3 + e1 * e0)
    r22 = 1 - 2 * (e1 * e1 + e2 * e2)
    out[0] = r00 * u + r01 * v + r02 * w
    out[1] = r10 * u + r11 * v + r12 * w
    out[2] = r20 * u + r21 * v + r22 * w
    out[3] = 0.5 * (-e1 * p - e2 * q - e3 * r)
    out[4] = 0.5 * (e0 * p - e3 * q + e2 * r)
    out[5] = 0.5 * (e3 * p + e0 * q - e1 * r)
    out[6] = 0.5 * (-e2 * p + e1 * q + e0 * r)
    fx = tau[0] - m * (q * w - r * v) - (P[10] + P[13] * abs(u)) * u + gw * r20
    fy = tau[1] - m * (r * u - p * w) - (P[11] + P[14] * abs(v)) * v + gw * r21
    fz = tau[2] - m * (p * v - q * u) - (P[12] + P[15] * abs(w)) * w + gw * r22
    mx = tau[3] - (q * Jz * r - r * Jy * q) - (P[16] + P[19] * abs(p)) * p
    my = tau[4] - (r * Jx * p - p * Jz * r) - (P[17] + P[20] * abs(q)) * q
    mz = tau[5] - (p * Jy * q - q * Jx * p) - (P[18] + P[21] * abs(r)) * r
    if P[23] > 0.5:
        au, av, aw = Au * u, Av * v, Aw * w
        fx -= q * aw - r * av
        fy -= r * au - p * aw
        fz -= p * av - q * au
        mx -= (v * aw - w * av) + (q * Ar * r - r * Aq * q)
        my -= (w * au - u * aw) + (r * Ap * p - p * Ar * r)
        mz -= (u * av - v * au) + (p * Aq * q - q * Ap * p)
    out[7] = fx / (m + Au)
    out[8] = fy / (m + Av)
    out[9] = fz / (m + Aw)
    out[10] = mx / (Jx + Ap)
    out[11] = my / (Jy + Aq)
    out[12] = mz / (Jz + Ar)


@njit(cache=True)
def rhs_batch(x, tau, P, out):
    """rhs_one over a batch: x (K, 13), tau (K, 6), out (K, 13)."""
    for k in range(x.shape[0]):
        rhs_one(x[k], tau[k], P, out[k])
