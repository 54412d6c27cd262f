"""Reference trajectories in the space of flat outputs (position r(t), roll phi(t)) with their
time derivatives, for the flatness map and the geometric controller.

``derivatives(t)`` returns r and its first four derivatives (5, ..., 3) and roll with its
first two (3, ...): what eqs. 2.14-2.19 need (the fourth derivative enters through the
angular acceleration).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HippolocError


class Trajectory:
    duration_s: float

    def derivatives(self, t) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def position(self, t) -> np.ndarray:
        return self.derivatives(t)[0][0]


@dataclass(frozen=True)
class Circle(Trajectory):
    """Eq. 2.25: a horizontal circle of radius ``radius_m`` around ``center_m`` at depth
    ``center_m[2]``, one revolution every ``period_s``, roll zero."""

    center_m: tuple = (2.0, 1.2, 0.75)
    radius_m: float = 0.8
    period_s: float = 8.0
    revolutions: float = 2.0

    @property
    def duration_s(self) -> float:
        return self.revolutions * self.period_s

    def derivatives(self, t):
        t = np.asarray(t, float)
        w = 2 * np.pi / self.period_s
        a = self.radius_m
        c, s = np.cos(w * t), np.sin(w * t)
        z = np.zeros_like(t)
        # d^k/dt^k of (a cos wt, a sin wt): rotate by k * 90 deg and scale by w^k
        cs = [(c, s), (-s, c), (-c, -s), (s, -c), (c, s)]
        r = np.stack([np.stack([a * w ** k * cs[k][0], a * w ** k * cs[k][1], z], -1) for k in range(5)])
        r[0] += np.asarray(self.center_m)
        phi = np.stack([z, z, z])
        return r, phi


@dataclass(frozen=True)
class FigureEight(Trajectory):
    """A horizontal figure eight (Gerono lemniscate): x = cx + a sin(w t),
    y = cy + b sin(2 w t) / 2, at depth cz; one loop every ``period_s``."""

    center_m: tuple = (2.0, 1.2, 0.75)
    half_width_m: float = 1.2
    half_height_m: float = 0.6
    period_s: float = 16.0
    loops: float = 1.0

    @property
    def duration_s(self) -> float:
        return self.loops * self.period_s

    def derivatives(self, t):
        t = np.asarray(t, float)
        w = 2 * np.pi / self.period_s
        z = np.zeros_like(t)
        out = []
        for k in range(5):
            x = self.half_width_m * w ** k * np.sin(w * t + k * np.pi / 2)
            y = self.half_height_m / 2 * (2 * w) ** k * np.sin(2 * w * t + k * np.pi / 2)
            out.append(np.stack([x, y, z], -1))
        r = np.stack(out)
        r[0] += np.asarray(self.center_m)
        return r, np.stack([z, z, z])


class SampledTrajectory(Trajectory):
    """A trajectory from samples t, x, y, z[, roll]: a quintic spline (scipy), so that four
    derivatives exist and are continuous enough for the flatness map."""

    def __init__(self, t_s, points_m, roll_rad=None, source: str = "trajectory"):
        from scipy.interpolate import make_interp_spline

        t = np.asarray(t_s, float)
        self.t0 = float(t[0])
        self.duration_s = float(t[-1] - t[0])
        self._r = make_interp_spline(t - self.t0, np.asarray(points_m, float), k=5)
        roll = np.zeros(t.size) if roll_rad is None else np.asarray(roll_rad, float)
        self._phi = make_interp_spline(t - self.t0, roll, k=5)
        self.source = source

    def derivatives(self, t):
        t = np.clip(np.asarray(t, float), 0.0, self.duration_s)
        r = np.stack([self._r(t, nu=k) for k in range(5)])
        phi = np.stack([self._phi(t, nu=k) for k in range(3)])
        return r, phi


def load_trajectory_csv(path: str | Path, box_m=None, margin_m: float = 0.0) -> SampledTrajectory:
    """A CSV with header t,x,y,z[,roll] (s, m, rad): times strictly increasing, at least 6
    rows (a quintic spline), every value finite, every point inside the box when given."""
    from ..config import outside_inner_box

    from ..csvio import read_csv_rows

    path = Path(path)
    rows = read_csv_rows(path, "trajectory")
    if not rows:
        raise HippolocError("empty trajectory file (expected a header t,x,y,z[,roll])", path)
    header = [h.strip() for h in rows[0]]
    if header[:4] != ["t", "x", "y", "z"] or header[4:] not in ([], ["roll"]):
        raise HippolocError(f"header is {','.join(header)!r}: expected t,x,y,z or t,x,y,z,roll", path)
    data = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise HippolocError(f"line {n}: {len(row)} values, expected {len(header)}", path)
        try:
            if any("_" in v for v in row):
                raise ValueError       # float() reads 1_000 as 1000; no CSV writer means that
            vals = [float(v) for v in row]
        except ValueError:
            raise HippolocError(f"line {n}: not a number in {row!r}", path) from None
        if not np.all(np.isfinite(vals)):
            raise HippolocError(f"line {n}: a value is not finite", path)
        # a tank or a harbour basin is metres to kilometres across, a run hours long
        if abs(vals[0]) > 1e6 or max(abs(v) for v in vals[1:4]) > 1e4:
            raise HippolocError(f"line {n}: {row!r} is beyond 10 km or 1e6 s (a unit slip?)", path)
        if vals[3] < 0:
            # z is depth (down): a point above the water is one no vehicle of ours reaches (a
            # trajectory there ran and reported 5 mm RMS, exit 0)
            raise HippolocError(f"line {n}: z = {vals[3]:g} m is above the water (z is depth, down)", path)
        if box_m is not None:
            why = outside_inner_box(vals[1:4], box_m, margin_m)
            if why:
                raise HippolocError(f"line {n}: {why}", path)
        data.append(vals)
    a = np.array(data)
    if len(a) < 6:
        raise HippolocError(f"{len(a)} points: a trajectory needs at least 6", path)
    if np.any(np.diff(a[:, 0]) <= 0):
        n = int(np.argmax(np.diff(a[:, 0]) <= 0)) + 3
        raise HippolocError(f"line {n}: times must increase strictly", path)
    return SampledTrajectory(a[:, 0], a[:, 1:4], a[:, 4] if a.shape[1] == 5 else None, source=str(path))
