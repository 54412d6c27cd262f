"""The run's clock drift from when each burst left its beacon.

A slot's burst arrives at t_k = e_b + T' k + R_b(t_k) / c in the receiver's clock: slot k, the
beacon's constant emission offset e_b, the slot period T' the receiver's clock sees, and the
range at that time. With the estimated positions the range is taken out, and the emission
times of a run lie on one line per beacon with a common slope: T'. A robust fit of that line
(Tukey's biweight, iteratively reweighted, one intercept per beacon) uses every slot's arrival
where the cycle closures (TdoaExtractor.drift_estimate) use only runs of four good TDOAs in a
row, and cancel the arrivals they share, so that what is left is the motion correction's error:
on image-source walls-0.95 recordings the closures scattered by 50-80 ppm and their mean ended
at 21-27 ppm for a true 20, the emission times at 19.99-20.01 (docs/acoustic.md). A reflection
taken for a direct path is a late emission, which the biweight gives no weight.

The known-burst mode only: the cross-correlation mode has no arrival times of its own.
"""

from __future__ import annotations

from array import array

import numpy as np

# too little to fit a line on: fewer arrivals, two beacons, or a shorter span of slots
MIN_ARRIVALS = 50
MIN_SPAN_S = 5.0
TUKEY_C = 4.685          # the biweight's tuning constant (95 % efficiency at the normal)
ITERATIONS = 30


class EmissionLog:
    """Each usable arrival (slot, arrival time on the recording's clock, beacon in schedule
    order), appended by the extractor; compact (arrays of floats), a minute is 800 slots."""

    def __init__(self):
        self.slot = array("d")
        self.t_s = array("d")
        self.beacon = array("d")

    def append(self, slot: int, t_s: float, beacon: int) -> None:
        self.slot.append(slot)
        self.t_s.append(t_s)
        self.beacon.append(beacon)

    def __len__(self) -> int:
        return len(self.slot)


class PositionLog:
    """The receiver's estimated positions (t, x, y, z), for the ranges at the arrival times."""

    def __init__(self):
        self.t_s = array("d")
        self.xyz = array("d")

    def append(self, t_s: float, position) -> None:
        p = np.asarray(position, float)
        self.t_s.append(t_s)
        self.xyz.extend((float(p[0]), float(p[1]), float(p[2])))

    def __len__(self) -> int:
        return len(self.t_s)

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Positions at ``t_s`` (linear between estimates); NaN outside the estimates' span."""
        t = np.frombuffer(self.t_s, float)
        xyz = np.frombuffer(self.xyz, float).reshape(-1, 3)
        return np.stack([np.interp(t_s, t, xyz[:, a], left=np.nan, right=np.nan) for a in range(3)], axis=1)


def emission_drift(emissions: EmissionLog, positions: PositionLog, beacons_m: np.ndarray, c: float,
                   slot_s: float):
    """(drift ppm, its standard error ppm, share of arrivals the fit kept) from the emission
    times, or None where there is too little to fit. ``beacons_m``: the beacons in schedule
    order; ``positions`` 3-D (a 2-D estimate's on its plane: AcousticSource.positions).

    The standard error is the weighted fit's, grown by what the residuals' correlation from
    slot to slot costs (an AR(1) factor: a position error lasts seconds)."""
    if len(emissions) < MIN_ARRIVALS or len(positions) < 2:
        return None
    k = np.frombuffer(emissions.slot, float)
    t = np.frombuffer(emissions.t_s, float)
    b = np.frombuffer(emissions.beacon, float).astype(int)
    p = positions.at(t)
    ok = np.all(np.isfinite(p), axis=1)
    k, t, b, p = k[ok], t[ok], b[ok], p[ok]
    if k.size < MIN_ARRIVALS or (k.max() - k.min()) * slot_s < MIN_SPAN_S or np.unique(b).size < 2:
        return None
    e = t - np.linalg.norm(p - beacons_m[b], axis=1) / c
    used = np.unique(b)
    # the slope on slots from the run's middle, so that it is not correlated with the offsets
    k0 = k - k.mean()
    X = np.column_stack([k0] + [(b == j).astype(float) for j in used])
    w = np.ones(k.size)
    for _ in range(ITERATIONS):
        sw = np.sqrt(w)
        beta, *_ = np.linalg.lstsq(X * sw[:, None], e * sw, rcond=None)
        res = e - X @ beta
        # the scale from every residual (from the kept ones alone it shrinks with each
        # iteration until it keeps only the noise's core)
        scale = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        if scale <= 0:
            break
        u = np.abs(res) / (TUKEY_C * scale)
        w_new = np.where(u < 1, (1 - u ** 2) ** 2, 0.0)
        if np.allclose(w_new, w):
            break
        w = w_new
    kept = w > 0
    if kept.sum() < MIN_ARRIVALS:
        return None
    A = (X[kept] * w[kept, None]).T @ X[kept]
    sigma_slope = scale * float(np.sqrt(np.linalg.pinv(A)[0, 0]))
    r = res[kept]
    rho = float(np.clip(np.sum(r[1:] * r[:-1]) / max(float(np.sum(r * r)), 1e-300), 0.0, 0.95))
    sigma_slope *= np.sqrt((1 + rho) / (1 - rho))
    return (beta[0] / slot_s - 1) * 1e6, sigma_slope / slot_s * 1e6, float(kept.mean())
