"""The speed of sound in water and air, and its estimate from TDOAs at known positions."""

from __future__ import annotations

import numpy as np


def water_sound_speed(temperature_c: float, salinity_psu: float = 0.0, depth_m: float = 0.5) -> float:
    """Coppens (1981), J. Acoust. Soc. Am. 69(3), 862-863; valid 0-35 degC, 0-45 PSU, 0-4 km.
    1482.4 m/s for fresh water at 20 degC."""
    t = temperature_c / 10.0
    d = depth_m / 1000.0
    s = salinity_psu - 35.0
    c0 = 1449.05 + 45.7 * t - 5.21 * t**2 + 0.23 * t**3 + (1.333 - 0.126 * t + 0.009 * t**2) * s
    return float(c0 + (16.23 + 0.253 * t) * d + (0.213 - 0.1 * t) * d**2 + (0.016 + 0.0002 * s) * s * t * d)


def air_sound_speed(temperature_c: float) -> float:
    """Dry air, ideal gas: 331.3 sqrt(1 + T / 273.15) m/s (343.2 m/s at 20 degC)."""
    return float(331.3 * np.sqrt(1.0 + temperature_c / 273.15))


def estimate_sound_speed(path_differences_m: np.ndarray, tdoas_s: np.ndarray) -> tuple[float, float]:
    """Least-squares speed of sound from TDOAs at known positions: tau = delta_d / c, fitted as
    1/c through the origin. Returns (c, its standard error), both m/s."""
    dd = np.asarray(path_differences_m, float)
    tau = np.asarray(tdoas_s, float)
    ok = np.isfinite(tau)
    dd, tau = dd[ok], tau[ok]
    if dd.size < 3 or np.ptp(dd) < 0.05:
        raise ValueError("too few TDOAs, or too small a spread of path differences, to fit c")
    slow = float(dd @ tau / (dd @ dd))           # seconds per metre
    res = tau - slow * dd
    se_slow = float(np.sqrt(res @ res / (dd.size - 1) / (dd @ dd)))
    return 1.0 / slow, se_slow / slow**2
