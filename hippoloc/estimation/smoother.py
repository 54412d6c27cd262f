"""Offline smoothing of a replay (``hippoloc replay --smooth``): Rauch-Tung-Striebel on the
random-walk model of eq. 3.24 (x_{k+1} = x_k + w, w ~ N(0, q dt I)).

The filter's estimates (x_k|k, P_k|k) are run backwards:

    P_{k+1|k} = P_k|k + q dt I,   C_k = P_k|k P_{k+1|k}^-1
    x_k|N = x_k|k + C_k (x_{k+1|N} - x_k|k),   P_k|N = P_k|k + C_k (P_{k+1|N} - P_{k+1|k}) C_k^T

For the EKF this is the RTS smoother of its linearisation. For the particle filter it is the
same recursion on the cloud's mean and covariance (a Gaussian backward pass, not a
forward-filter backward-simulation, whose cost is quadratic in the particles). A filter restart
(a new start from a grid search) breaks the chain: each stretch between restarts is smoothed
on its own.
"""

from __future__ import annotations

import numpy as np


def rts_random_walk(t_s: np.ndarray, x: np.ndarray, P: np.ndarray, q_m2_per_s: float,
                    segment: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed positions (K, d) and covariances (K, d, d) from filtered ones; ``segment``
    (K,): a label per estimate (e.g. the restart count), the chain is cut where it changes."""
    t_s = np.asarray(t_s, float)
    xs = np.array(x, float, copy=True)
    Ps = np.array(P, float, copy=True)
    k_n, d = xs.shape
    eye = np.eye(d)
    seg = np.zeros(k_n, int) if segment is None else np.asarray(segment)
    for k in range(k_n - 2, -1, -1):
        if seg[k] != seg[k + 1]:
            continue
        dt = max(t_s[k + 1] - t_s[k], 0.0)
        Pp = P[k] + q_m2_per_s * dt * eye
        C = np.linalg.solve(Pp.T, P[k].T).T            # P_k|k Pp^-1 (Pp symmetric)
        xs[k] = x[k] + C @ (xs[k + 1] - x[k])
        Ps[k] = P[k] + C @ (Ps[k + 1] - Pp) @ C.T
        Ps[k] = 0.5 * (Ps[k] + Ps[k].T)
    return xs, Ps
