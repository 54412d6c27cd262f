"""The localization pipeline after extraction: measurements in, estimates out.

Replay and live localization both feed an :class:`EMLocalizer` with RSS readings (and depth
samples) in time order; only the source and the clock differ (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .em.model import RssModel
from .estimation.depth import DepthModel
from .estimation.ekf import PositionEKF
from .estimation.pf import ParticleFilter

METHODS = ("ekf", "pf")


@dataclass
class Estimate:
    t_s: float
    x: np.ndarray      # state (dims,)
    P: np.ndarray      # covariance (dims, dims)


@dataclass
class Counters:
    readings: int = 0
    readings_used: int = 0         # readings that updated the filter
    beacon_readings: int = 0
    missing: int = 0               # below the SNR threshold
    gated: int = 0                 # rejected by the innovation gate
    depth_updates: int = 0
    restarts: int = 0              # filter re-initialisations after losing track


def grid_initial_guess(model: RssModel, z: np.ndarray, low, high, step_m: float = 0.05) -> np.ndarray:
    """The grid point of highest likelihood for one reading: a global start for the EKF, which
    would otherwise converge locally from wherever it starts."""
    axes = [np.arange(lo, hi + 1e-9, step_m) for lo, hi in zip(low, high)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    valid = ~np.isnan(z)
    pred = model.h(grid)[:, valid]
    sig = model.sigma(grid)[:, valid]
    ll = -0.5 * (((z[valid] - pred) / sig) ** 2).sum(1) - np.log(sig).sum(1)
    return grid[np.argmax(ll)]


@dataclass
class EMLocalizer:
    """Random-walk EKF or particle filter over RSS readings, with optional depth fusion."""

    model: RssModel
    low: np.ndarray
    high: np.ndarray
    method: str = "ekf"
    q_m2_per_s: float = 0.01
    n_particles: int = 2000
    seed: int = 0
    depth_model: DepthModel | None = None
    counters: Counters = field(default_factory=Counters)
    # After this many consecutive readings whose every component the gate rejected, the EKF is
    # taken to have lost track (or locked onto a wrong mode) and restarts from a grid search.
    restart_after_rejected: int = 5

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}")
        self.low = np.asarray(self.low, float)
        self.high = np.asarray(self.high, float)
        self._filter = None
        self._t = None
        self._rejected_in_row = 0
        if self.method == "pf":
            self._filter = ParticleFilter(self.n_particles, self.low, self.high, self.q_m2_per_s,
                                          np.random.default_rng(self.seed),
                                          n_components=max(self.model.n_beacons, 1))

    def _advance(self, t_s: float) -> None:
        if self._t is not None:
            self._filter.predict(t_s - self._t)
        self._t = t_s

    def add_rss(self, t_s: float, rss_db: np.ndarray) -> Estimate | None:
        """Fuse one reading; returns the estimate after it (None before the filter starts)."""
        c = self.counters
        c.readings += 1
        c.beacon_readings += rss_db.size
        valid = ~np.isnan(rss_db)
        c.missing += int((~valid).sum())
        if self._filter is None:
            # One beacon more than the state has dimensions leaves no mirror ambiguity.
            if valid.sum() < self.model.dims + 1:
                return None
            self._start_ekf(t_s, rss_db)
        else:
            self._advance(t_s)
        result = self._filter.update(self.model, rss_db)
        c.gated += result.gated
        c.restarts += int(result.restarted)
        if result.used:
            c.readings_used += 1
            self._rejected_in_row = 0
        elif result.gated:
            self._rejected_in_row += 1
            if (self.method == "ekf" and self._rejected_in_row >= self.restart_after_rejected
                    and valid.sum() >= self.model.dims + 1):
                self._start_ekf(t_s, rss_db)
                self._filter.update(self.model, rss_db)
                c.restarts += 1
                self._rejected_in_row = 0
        return self.estimate(t_s)

    def _start_ekf(self, t_s: float, rss_db: np.ndarray) -> None:
        x0 = grid_initial_guess(self.model, rss_db, self.low, self.high)
        self._filter = PositionEKF(x0, np.eye(self.model.dims) * 0.3**2, self.q_m2_per_s)
        self._t = t_s

    def add_depth(self, t_s: float, depth_m: float) -> None:
        if self.depth_model is None or self._filter is None or self.model.dims != 3:
            return
        self._advance(t_s)
        r = self._filter.update(self.depth_model, np.array([depth_m]))
        self.counters.depth_updates += r.used

    def estimate(self, t_s: float) -> Estimate:
        if isinstance(self._filter, PositionEKF):
            return Estimate(t_s, self._filter.x.copy(), self._filter.P.copy())
        x, P = self._filter.estimate()
        return Estimate(t_s, x, P)
