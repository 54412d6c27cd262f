"""Waypoint paths: line segments between waypoints (thesis 2.4.2), their cross-track error
(eq. 2.28) and the path file (TOML, docs/control.md).

The cross-track error vector of a point p to segment i is p minus its closest point on the
segment (clamped to the segment's ends); its norm is eq. 2.28 inside the segment. The path's
cross-track error is the smallest over all segments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..tomlcheck import ConfigValueError, TableReader, load_toml


@dataclass(frozen=True)
class WaypointPath:
    waypoints_m: np.ndarray                  # (n, 3), n >= 2
    speed_m_s: float = 0.5                   # the prescribed surge speed u_des
    start_m: tuple | None = None             # where a simulated vehicle starts, at rest
    domain_m: tuple = (20.0, 12.0, 10.0)     # the box [0, size] the path and vehicle stay in
    names: tuple = ()
    name: str = "path"
    source: str = field(default="", compare=False)
    tank_file: str | None = field(default=None, compare=False)   # the domain's tank config, if named
    margin_m: float = 0.0                    # kept free along every wall of the domain

    def __post_init__(self):
        w = np.asarray(self.waypoints_m, float)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
            raise ConfigValueError("waypoint", "a path needs at least 2 waypoints of 3 coordinates")
        if not np.all(np.isfinite(w)):
            raise ConfigValueError("waypoint", "a waypoint coordinate is not finite")
        lengths = np.linalg.norm(np.diff(w, axis=0), axis=1)
        if np.any(lengths < 1e-6):
            i = int(np.argmax(lengths < 1e-6)) + 1
            raise ConfigValueError(f"waypoint[{i}].position_m",
                                   "repeats the previous waypoint: a segment of zero length has no direction")
        from ..plausible import check

        check(self.speed_m_s, "vehicle_speed", "speed_m_s")

    @property
    def segments(self) -> int:
        return len(self.waypoints_m) - 1

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.start_m if self.start_m is not None else self.waypoints_m[0], float)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1).sum())

    def segment(self, i: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Start point, unit tangent (the Jacobian of eq. 2.27, normalised) and length."""
        a, b = self.waypoints_m[i], self.waypoints_m[i + 1]
        d = b - a
        L = float(np.linalg.norm(d))
        return a, d / L, L

    def error_to_segment(self, p: np.ndarray, i: int) -> np.ndarray:
        """p minus its closest point on segment i (clamped), for p (..., 3)."""
        a, t, L = self.segment(i)
        s = np.clip((p - a) @ t, 0.0, L)
        return p - (a + s[..., None] * t)

    def error_to_line(self, p: np.ndarray, i: int) -> np.ndarray:
        """p minus its projection on segment i's line (eq. 2.28 as a vector)."""
        a, t, _ = self.segment(i)
        d = p - a
        return d - (d @ t)[..., None] * t

    def along(self, p: np.ndarray, i: int) -> np.ndarray:
        """Distance along segment i's line from its start (unclamped)."""
        a, t, _ = self.segment(i)
        return (p - a) @ t

    def nearest_point(self, p: np.ndarray) -> np.ndarray:
        """The path's nearest point (..., 3) to each p (..., 3)."""
        errs = np.stack([self.error_to_segment(p, i) for i in range(self.segments)])   # (S, ..., 3)
        k = np.argmin(np.linalg.norm(errs, axis=-1), axis=0)
        e = np.take_along_axis(errs, k[None, ..., None], axis=0)[0]
        return np.asarray(p, float) - e

    def cross_track(self, p: np.ndarray) -> np.ndarray:
        """The smallest distance (..., ) from p (..., 3) to the path."""
        d = np.stack([np.linalg.norm(self.error_to_segment(p, i), axis=-1) for i in range(self.segments)])
        return d.min(axis=0)

    def finished(self, p: np.ndarray, segment: int) -> bool:
        """On the last segment (``segment`` is the follower's active one) and past its end."""
        last = self.segments - 1
        _, _, L = self.segment(last)
        return segment == last and bool(self.along(p, last) >= L)

    def next_segment(self, p: np.ndarray, i: int) -> int:
        """The active segment after i for a vehicle at p: segments are taken in order, the next
        one as soon as the vehicle is closer to it than to segment i or past segment i's end
        (approximating paths: corners are cut, never revisited)."""
        while i + 1 < self.segments:
            _, _, L = self.segment(i)
            closer = (np.linalg.norm(self.error_to_segment(p, i + 1))
                      < np.linalg.norm(self.error_to_segment(p, i)))
            if closer or self.along(p, i) >= L:
                i += 1
            else:
                break
        return i


THESIS_TABLE_2_1 = np.array([[1, 1, 0], [9, 9, 0], [10, 10, 4], [17, 10, 5], [18, 9, 8]], float)


def load_path(path: str | Path) -> WaypointPath:
    """A path file (TOML): waypoints in the tank frame, the surge speed, the domain (a box in
    the file, or a tank config's), an optional start. Problems are one line naming the key."""
    from ..config import load_tank_config, outside_inner_box

    path = Path(path)
    top = TableReader(load_toml(path, "path file"), path)
    try:
        top.check_version(1)
        name = top.get("name", "str", path.stem)
        speed = top.get("speed_m_s", "float", 0.5)
        start = top.get("start_m", "vec3", None)
        dom = top.table("domain")
        tank_file = None
        if dom.has("tank"):
            tank_file = dom.existing_path("tank")
            size = load_tank_config(tank_file).tank.size_m
        else:
            size = dom.get("size_m", "vec3")
            if any(s <= 0 for s in size):
                raise ConfigValueError("domain.size_m", "every side must be > 0")
        margin = dom.get("margin_m", "float", 0.0)
        if not 0 <= margin < min(size) / 2:
            raise ConfigValueError("domain.margin_m", f"{margin} m: expected >= 0 and below half the "
                                                      f"smallest side ({min(size) / 2:g} m)")
        dom.finish()
        wps, names = [], []
        for k, w in enumerate(top.tables("waypoint")):
            p = w.get("position_m", "vec3")
            why = outside_inner_box(p, size, margin)
            if why:
                raise ConfigValueError(f"waypoint[{k}].position_m", why)
            names.append(w.get("name", "str", str(k + 1)))
            w.finish()
            wps.append(p)
        if start is not None:
            why = outside_inner_box(start, size, margin)
            if why:
                raise ConfigValueError("start_m", why)
        top.finish()
        return WaypointPath(np.array(wps, float), speed, start, tuple(size), tuple(names), name, str(path),
                            None if tank_file is None else str(tank_file), margin)
    except ConfigValueError as exc:
        raise HippolocError(str(exc), path) from None
