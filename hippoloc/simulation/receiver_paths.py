"""Receiver paths for the simulators: piecewise-linear moves between waypoints at a constant
speed, with an optional dwell at each waypoint (a gantry), and a bounded random walk."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Path:
    """Positions known at ``times_s`` (K,) as ``points_m`` (K, 3), linear in between."""

    times_s: np.ndarray
    points_m: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def position(self, t_s) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, float))
        return np.column_stack([np.interp(t, self.times_s, self.points_m[:, k]) for k in range(3)])


def waypoint_path(points_m, speed_m_per_s: float, dwell_s: float = 0.0, start_dwell_s: float = 0.0) -> Path:
    """Visit ``points_m`` in order at ``speed_m_per_s``, holding ``dwell_s`` at each one."""
    pts = np.asarray(points_m, float)
    times, out = [0.0], [pts[0]]
    t = start_dwell_s + dwell_s
    if t > 0:
        times.append(t)
        out.append(pts[0])
    for a, b in zip(pts[:-1], pts[1:]):
        t += np.linalg.norm(b - a) / speed_m_per_s
        times.append(t)
        out.append(b)
        if dwell_s > 0:
            t += dwell_s
            times.append(t)
            out.append(b)
    return Path(np.array(times), np.array(out))


def rectangle(x0, y0, x1, y1, z, laps: float = 1.0):
    """Corners of a counter-clockwise rectangle starting at (x0, y0), as in Figs. 3.13/3.14."""
    corners = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    n = int(np.ceil(laps * 4))
    return np.array([corners[k % 4] for k in range(n + 1)])


def random_walk_path(low, high, duration_s: float, dt_s: float, q_m2_per_s: float,
                     rng: np.random.Generator, z_m: float | None = None) -> Path:
    """A random walk with increments N(0, q dt I), reflected at the box [low, high]: the
    process model of the filters, for consistency (NEES) studies. With 2-D bounds the walk
    stays on the plane at depth ``z_m``."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    n = int(round(duration_s / dt_s)) + 1
    steps = rng.standard_normal((n - 1, low.size)) * np.sqrt(q_m2_per_s * dt_s)
    x = np.empty((n, low.size))
    x[0] = rng.uniform(low + 0.25 * (high - low), high - 0.25 * (high - low))
    for k in range(1, n):
        p = x[k - 1] + steps[k - 1]
        p = np.where(p < low, 2 * low - p, p)
        x[k] = np.where(p > high, 2 * high - p, p)
    if low.size == 2:
        x = np.column_stack([x, np.full(n, z_m)])
    return Path(np.arange(n) * dt_s, x)
