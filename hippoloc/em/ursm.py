"""Underwater range sensor model (URSM), thesis eq. 3.18, its inverse, and the plane-wave
attenuation prior.

    RSS(R) = -20 log10 R - 20 R alpha log10 e + Gamma        [dB]

R in metres, alpha in Np/m, Gamma in dB. RSS here is in dB relative to the receiver's full
scale at its configured (fixed) gain, so Gamma is in the same unit (docs/calibration-format.md).
"""

from __future__ import annotations

import numpy as np
from scipy.constants import epsilon_0, mu_0
from scipy.special import wrightomega

LOG10_E = np.log10(np.e)
DB_PER_NP = 20.0 * LOG10_E  # 8.686 dB per neper
MIN_RANGE_M = 0.05  # the model is singular at R = 0; closer than this is clamped


def rss_db(range_m, alpha_np_per_m, gamma_db):
    """URSM prediction, eq. 3.18."""
    r = np.maximum(range_m, MIN_RANGE_M)
    return -20.0 * np.log10(r) - DB_PER_NP * alpha_np_per_m * r + gamma_db


def drss_drange(range_m, alpha_np_per_m):
    """d RSS / d R = -(20 / ln 10) (1 / R + alpha), the scalar part of eq. 3.22."""
    r = np.maximum(range_m, MIN_RANGE_M)
    return -(20.0 / np.log(10.0)) * (1.0 / r + alpha_np_per_m)


def range_from_rss(rss, alpha_np_per_m, gamma_db):
    """Closed-form inverse of eq. 3.18 with the Lambert W function.

    With c = (Gamma - RSS) / 20, eq. 3.18 reads ln R + alpha R = c ln 10, so
    alpha R exp(alpha R) = alpha 10^c and R = W(alpha 10^c) / alpha. W(exp(x)) is evaluated as
    the Wright omega function, which does not overflow for weak signals. For alpha = 0 the
    model is free-space spreading and R = 10^c.
    """
    rss = np.asarray(rss, float)
    alpha = np.broadcast_to(np.asarray(alpha_np_per_m, float), rss.shape)
    c_ln10 = (np.asarray(gamma_db, float) - rss) / 20.0 * np.log(10.0)
    out = np.empty(np.broadcast(rss, alpha, c_ln10).shape)
    lossy = alpha > 0
    c_ln10 = np.broadcast_to(c_ln10, out.shape)
    out[lossy] = np.real(wrightomega(np.log(alpha[lossy]) + c_ln10[lossy])) / alpha[lossy]
    out[~lossy] = np.exp(c_ln10[~lossy])
    return out if out.ndim else float(out)


def plane_wave_alpha(conductivity_s_per_m, frequency_hz, relative_permittivity=80.0):
    """Attenuation constant (Np/m) of a plane wave in a lossy dielectric.

    alpha = omega sqrt(mu eps / 2) sqrt( sqrt(1 + (sigma / (omega eps))^2) - 1 )
    """
    omega = 2.0 * np.pi * np.asarray(frequency_hz, float)
    eps = relative_permittivity * epsilon_0
    loss_tangent = np.asarray(conductivity_s_per_m, float) / (omega * eps)
    return omega * np.sqrt(mu_0 * eps / 2.0) * np.sqrt(np.sqrt(1.0 + loss_tangent**2) - 1.0)
