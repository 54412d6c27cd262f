"""Fitting the EM range model of a tank from RSS readings at known positions (thesis 3.3.1,
3.3.6, Fig. 3.11).

Per beacon, with R the true range and y the RSS reading:

    y + 20 log10 R = Gamma - (20 log10 e) alpha R + e,     e ~ N(0, sigma(R)^2)

is linear in (alpha, Gamma). The fit runs in five steps:

1. **Noise model** sigma(R) = s0 + s1 R from the scatter of readings taken at the same
   stationary position about their own mean. A reflection biases every reading at a position
   alike, so this scatter is the fading noise alone, whatever the reflections do.
2. **Pilot fit**: non-linear least squares (scipy.optimize.least_squares) with a robust
   soft-L1 loss on residuals normalized by sigma(R).
3. **Range limit**: readings below the SNR threshold are missing, so near the limit of
   hearing the surviving readings are biased high. Only ranges where the pilot model puts the
   beacon at least 3 sigma(R) + 3 dB above the threshold are kept; this selects on the known
   range, not on the noisy reading, and so adds no bias.
4. **Reflection rejection**: a position whose mean residual is more than 4 standard errors
   from zero is flagged (a wall reflection, Fig. 3.12) and left out.
5. **Final fit**: weighted linear least squares on what is left, weights 1 / sigma(R)^2. The
   covariance is (X^T W X)^-1, scaled up by the reduced chi-square when that exceeds one
   (model mismatch beyond the noise model).

``method="plain"`` is ordinary unweighted least squares on every reading, the baseline the
robust fit is compared with.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..em import ursm
from ..errors import HippolocError

MIN_POSITIONS = 4
MIN_RANGE_SPREAD_M = 0.3
OUTLIER_Z = 4.0
SNR_MARGIN_DB = 3.0


@dataclass
class BeaconFit:
    id: str
    alpha_np_per_m: float
    gamma_db: float
    alpha_se: float
    gamma_se: float
    correlation: float
    noise_sigma0_db: float
    noise_slope_db_per_m: float
    residual_rms_db: float
    n_readings: int
    n_positions: int
    range_min_m: float
    range_max_m: float
    range_limit_m: float
    flagged_positions: list[int] = field(default_factory=list)
    cluster_ids: np.ndarray | None = None
    cv_range_error_m: float = float("nan")
    # diagnostics for plots: per reading (used ones) range, rss, residual; per position bias
    ranges_m: np.ndarray | None = None
    rss_db: np.ndarray | None = None
    residual_db: np.ndarray | None = None
    position_bias_db: np.ndarray | None = None   # mean residual per position of position_ids
    position_ids: np.ndarray | None = None       # cluster ids the beacon was heard at
    position_counts: np.ndarray | None = None    # readings per such position


def cluster_positions(positions: np.ndarray, grid_m: float = 0.001) -> np.ndarray:
    """Cluster ids (K,): readings at the same position (to ``grid_m``) share a cluster. A
    stationary receiver (a gantry point, a static position) gives one cluster of many readings;
    a moving one never returns to the same millimetre, so its readings stand alone."""
    keys = np.round(np.asarray(positions) / grid_m).astype(np.int64)
    return np.unique(keys, axis=0, return_inverse=True)[1].ravel()


def _wls(R, y, w):
    """Weighted least squares of y + 20 log10 R = Gamma - DB_PER_NP alpha R; returns
    (alpha, Gamma), covariance (unscaled), residuals."""
    X = np.column_stack([-ursm.DB_PER_NP * R, np.ones_like(R)])
    t = y + 20 * np.log10(R)
    XtW = X.T * w
    A = XtW @ X
    cov = np.linalg.inv(A)
    beta = cov @ (XtW @ t)
    return beta, cov, t - X @ beta


def _fit_noise(R, dev, dof_scale):
    """sigma(R) = s0 + s1 R from absolute deviations |dev| (E|e| = sqrt(2/pi) sigma)."""
    a = np.abs(dev) * dof_scale
    k = np.sqrt(2 / np.pi)

    def res(p):
        return a - k * (p[0] + p[1] * R)

    s0 = max(float(np.median(a)) / k, 0.1)
    fit = least_squares(res, [s0, 0.0], bounds=([0.05, 0.0], [np.inf, np.inf]), loss="soft_l1",
                        f_scale=max(s0, 0.1))
    return float(fit.x[0]), float(fit.x[1])


def fit_beacon(bid: str, R: np.ndarray, y: np.ndarray, clusters: np.ndarray, noise_db: float | None,
               snr_threshold_db: float, method: str = "robust", where: str = "") -> BeaconFit:
    """Fit one beacon from readings at ranges R with RSS y (NaN = missing)."""
    heard = ~np.isnan(y)
    if not heard.any():
        raise HippolocError(f"{where}beacon {bid} was never heard (no reading above the SNR threshold)")
    R, y, cl = np.maximum(R[heard], ursm.MIN_RANGE_M), y[heard], clusters[heard]
    n_pos = np.unique(cl).size
    if n_pos < MIN_POSITIONS:
        raise HippolocError(f"{where}beacon {bid}: heard at {n_pos} position(s); at least "
                            f"{MIN_POSITIONS} are needed to fit alpha and Gamma")
    if R.max() - R.min() < MIN_RANGE_SPREAD_M:
        raise HippolocError(f"{where}beacon {bid}: ranges span only {R.max() - R.min():.2f} m "
                            f"({R.min():.2f}-{R.max():.2f} m); at least {MIN_RANGE_SPREAD_M} m "
                            f"are needed to separate alpha from Gamma")
    if method == "plain":
        beta, cov, res = _wls(R, y, np.ones_like(R))
        s2 = float(res @ res) / max(R.size - 2, 1)
        cov = cov * s2
        s0, s1 = _fit_noise(R, res, np.sqrt(R.size / max(R.size - 2, 1)))
        return _result(bid, beta, cov, s0, s1, res, R, y, cl, np.inf, [])

    # 1. noise model from within-position scatter
    uniq, inv, counts = np.unique(cl, return_inverse=True, return_counts=True)
    means = np.bincount(inv, y) / counts
    multi = counts[inv] >= 2
    if multi.sum() >= 10:
        s0, s1 = _fit_noise(R[multi], (y - means[inv])[multi],
                            np.sqrt(counts[inv][multi] / (counts[inv][multi] - 1)))
        noise_from_scatter = True
    else:
        s0, s1, noise_from_scatter = 1.0, 0.0, False

    # 2. robust pilot fit
    def residuals(p, R=R, y=y, s0=s0, s1=s1):
        return (y - ursm.rss_db(R, p[0], p[1])) / (s0 + s1 * R)

    beta0, _, _ = _wls(R, y, np.ones_like(R))
    pilot = least_squares(residuals, [max(beta0[0], 0.0), beta0[1]], loss="soft_l1", f_scale=2.0,
                          bounds=([0.0, -np.inf], [np.inf, np.inf]))
    alpha_p, gamma_p = pilot.x
    if not noise_from_scatter:
        r = y - ursm.rss_db(R, alpha_p, gamma_p)
        s0, s1 = _fit_noise(R, r, 1.0)

    # 3. range limit against censoring at the SNR threshold
    r_limit = np.inf
    if noise_db is not None:
        grid = np.linspace(R.min(), R.max(), 400)
        ok = ursm.rss_db(grid, alpha_p, gamma_p) - noise_db >= snr_threshold_db + 3 * (s0 + s1 * grid) + SNR_MARGIN_DB
        r_limit = float(grid[ok].max()) if ok.any() else float(R.min())
    keep = R <= r_limit

    # 4. reflection rejection at the position level
    res_p = y - ursm.rss_db(R, alpha_p, gamma_p)
    sig = s0 + s1 * R
    sums = np.bincount(inv, res_p * keep, minlength=uniq.size)
    n_keep = np.bincount(inv, keep.astype(float), minlength=uniq.size)
    mean_res = np.divide(sums, n_keep, out=np.zeros_like(sums), where=n_keep > 0)
    se = np.bincount(inv, sig * keep, minlength=uniq.size) / np.maximum(n_keep, 1) / np.sqrt(np.maximum(n_keep, 1))
    flagged = np.flatnonzero((n_keep > 0) & (np.abs(mean_res) > OUTLIER_Z * se))
    keep &= ~np.isin(inv, flagged)
    if np.unique(cl[keep]).size < MIN_POSITIONS or R[keep].max() - R[keep].min() < MIN_RANGE_SPREAD_M:
        raise HippolocError(f"{where}beacon {bid}: too few positions left after rejecting "
                            f"reflections and ranges near the limit of hearing ({r_limit:.2f} m)")

    # 5. final weighted fit
    beta, cov, res = _wls(R[keep], y[keep], 1.0 / sig[keep] ** 2)
    chi2_red = float(np.sum(res**2 / sig[keep] ** 2)) / max(keep.sum() - 2, 1)
    cov = cov * max(1.0, chi2_red)
    fit = _result(bid, beta, cov, s0, s1, res, R[keep], y[keep], cl[keep], r_limit,
                  [int(uniq[f]) for f in flagged])
    fit.position_bias_db, fit.position_ids, fit.position_counts = mean_res, uniq, counts
    return fit


def _result(bid, beta, cov, s0, s1, res, R, y, cl, r_limit, flagged) -> BeaconFit:
    se = np.sqrt(np.diag(cov))
    return BeaconFit(
        id=bid, alpha_np_per_m=float(beta[0]), gamma_db=float(beta[1]), alpha_se=float(se[0]),
        gamma_se=float(se[1]), correlation=float(cov[0, 1] / (se[0] * se[1])),
        noise_sigma0_db=s0, noise_slope_db_per_m=s1, residual_rms_db=float(np.sqrt(np.mean(res**2))),
        n_readings=int(R.size), n_positions=int(np.unique(cl).size), range_min_m=float(R.min()),
        range_max_m=float(R.max()), range_limit_m=float(r_limit), flagged_positions=flagged,
        ranges_m=R, rss_db=y, residual_db=res, cluster_ids=cl)


def cross_validated_range_error(fit: BeaconFit) -> float:
    """RMS range error (m) when each position in turn is left out of the final weighted fit and
    its range is predicted from its mean RSS with the inverse URSM."""
    R, y, clusters = fit.ranges_m, fit.rss_db, fit.cluster_ids
    sig = fit.noise_sigma0_db + fit.noise_slope_db_per_m * R
    w = 1.0 / sig**2
    errs = []
    for c in np.unique(clusters):
        out = clusters == c
        if (~out).sum() < 3:
            continue
        beta, _, _ = _wls(R[~out], y[~out], w[~out])
        r_hat = ursm.range_from_rss(np.mean(y[out]), max(beta[0], 0.0), beta[1])
        errs.append(r_hat - np.mean(R[out]))
    return float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")
