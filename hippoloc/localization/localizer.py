"""The localization pipeline after extraction: measurements in, estimates out.

Replay and live localization both feed a :class:`Localizer` with measurements in time order
(RSS readings, TDOAs, depth samples); only the source and the clock differ (DESIGN.md). Every
measurement comes with its measurement model (h, H, sigma), so the same EKF or particle filter
fuses EM, acoustic and depth data.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from ..estimation.crlb import information_inverse
from ..estimation.depth import DepthModel
from ..estimation.ekf import PositionEKF
from ..estimation.integrity import Integrity, IntegrityMonitor
from ..estimation.pf import ParticleFilter

METHODS = ("ekf", "pf")


@dataclass
class Estimate:
    t_s: float
    x: np.ndarray      # position (dims,)
    P: np.ndarray      # its covariance (dims, dims)
    v: np.ndarray | None = None     # velocity (constant-velocity process model only)
    Pv: np.ndarray | None = None    # its covariance
    integrity: Integrity | None = None   # protection level and state (estimation/integrity.py)
    # how much of the position's information the measurement that made this estimate added:
    # 1 - the smallest eigenvalue of P_prior^-1/2 P P_prior^-1/2 (the largest share of K H);
    # 1 for a restart (a start is judged against its start covariance)
    information_share: float = 1.0

    @property
    def hpl_m(self) -> float:
        return self.integrity.hpl_m if self.integrity is not None else float("inf")

    @property
    def state(self) -> str:
        return self.integrity.state if self.integrity is not None else "lost"


@dataclass
class Counters:
    readings: int = 0
    readings_used: int = 0         # readings that updated the filter
    beacon_readings: int = 0
    missing: int = 0               # below the SNR threshold / flagged by the extractor
    gated: int = 0                 # rejected by the innovation gate
    depth_updates: int = 0
    restarts: int = 0              # filter re-initialisations after losing track
    clamped: int = 0               # EKF positions put back into the tank box
    uninformative: int = 0         # fused measurements put out as no estimate of their own
    held_back: int = 0             # fused: EM readings judged but not fused while the acoustic held
    # fused: how often each sensor was excluded (its solution and the other's disagreed and its
    # own checks failed), and its measurements not fused while it was out
    sensor_exclusions: dict = field(default_factory=dict)
    held_out: int = 0
    # components the innovation gate excluded, by beacon ("B3") or TDOA pair ("A1-A2"): the
    # excluded set named (its total is ``gated``'s share of components)
    excluded: dict = field(default_factory=dict)

    def reading(self, components: int, missing: int) -> None:
        """One reading of ``components`` of which ``missing`` are missing (NaN, or refused
        before the filter saw them)."""
        self.readings += 1
        self.beacon_readings += components
        self.missing += missing


def information_share(P_prior, P_post) -> float:
    """The largest share of the position's information one update added: 1 - the smallest
    generalized eigenvalue of (P_post, P_prior) (for a scalar, P/(P + R)); 0 when the update
    changed nothing."""
    from scipy.linalg import eigh

    try:
        mu = eigh(np.asarray(P_post, float), np.asarray(P_prior, float), eigvals_only=True)
    except (np.linalg.LinAlgError, ValueError):
        return 1.0
    return float(np.clip(1.0 - mu.min(), 0.0, 1.0))


class Retrodicted:
    """A measurement older than the filter, seen from the filter's state (live: a source's
    measurements arrive after another's newer ones, and the filter is not predicted backwards):
    its model evaluated at the position retrodicted to the measurement's time, x - shift (shift
    = the velocity times the lag). Without it, the TDOAs of a live fused run, 66 ms late on
    median behind the EM readings at 20 Hz, were applied where the vehicle was 2 cm further on
    at 0.3 m/s. The variance the lag leaves unknown (H Q_lag H', and the lag squared times the
    velocity's covariance) is not added: at the control loop's process noise (1 m^2/s^3) it
    came to about a centimetre, which took the TDOAs' millimetres out of the fused estimate
    (localization 0.060-0.076 m with it, 0.028-0.053 without, 0.048-0.053 with no
    retrodiction at all: fused rehearsals on PX4, seeds 1-3, docs/control.md)."""

    def __init__(self, model, shift):
        self.model = model
        self.shift = np.asarray(shift, float)

    def __getattr__(self, name):             # sensor, component_ids, dims ... of the model
        return getattr(self.model, name)

    def linearize(self, x):
        return self.model.linearize(np.asarray(x, float) - self.shift)

    def h(self, x):
        return self.model.h(np.asarray(x, float) - self.shift)

    def sigma(self, x):
        return self.model.sigma(np.asarray(x, float) - self.shift)


def _takes_present(start_set) -> bool:
    """Whether a start set callable takes ``present`` (Localizer.update)."""
    import inspect

    try:
        return "present" in inspect.signature(start_set).parameters
    except (TypeError, ValueError):
        return False


def grid_initial_guess(pairs, low, high, step_m: float = 0.05, robust: float | None = None) -> np.ndarray:
    """The grid point of highest likelihood for a set of (model, z) measurements: a global
    start for the EKF, which would otherwise converge locally from wherever it starts. With
    ``robust`` (in sigmas), each measurement's squared residual is capped there, so that a
    minority of wrong measurements cannot pull the start (a consensus, as in RANSAC)."""
    axes = [np.arange(lo, hi + 1e-9, step_m) for lo, hi in zip(low, high)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    ll = np.zeros(len(grid))
    for model, z in pairs:
        z = np.asarray(z, float)
        valid = ~np.isnan(z)
        pred = model.h(grid)[:, valid]
        sig = model.sigma(grid)[:, valid]
        r2 = ((z[valid] - pred) / sig) ** 2
        if robust is not None:
            r2 = np.minimum(r2, robust**2)
        ll += -0.5 * r2.sum(1) - np.log(sig).sum(1)
    return grid[np.argmax(ll)]


@dataclass
class Localizer:
    """Random-walk EKF or particle filter over any mix of measurements; the EKF can take a
    constant-velocity process model instead (``process="constant_velocity"``, ``q_m2_per_s``
    is then the white acceleration's spectral density in m^2/s^3), which also estimates the
    velocity a controller needs."""

    dims: int
    low: np.ndarray
    high: np.ndarray
    method: str = "ekf"
    q_m2_per_s: float = 0.01
    n_particles: int = 2000
    seed: int = 0
    depth_model: DepthModel | None = None
    counters: Counters = field(default_factory=Counters)
    # After this many consecutive measurements rejected whole by the gate, the EKF is taken
    # to have lost track (or locked onto a wrong mode) and restarts from a grid search.
    restart_after_rejected: int = 5
    max_components: int = 16
    process: str = "random_walk"
    integrity: IntegrityMonitor = field(default_factory=IntegrityMonitor)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}")
        if self.process not in ("random_walk", "constant_velocity"):
            raise ValueError("process must be random_walk or constant_velocity")
        if self.process == "constant_velocity" and self.method != "ekf":
            raise ValueError("the constant-velocity process model is built for the EKF only")
        self.low = np.asarray(self.low, float)
        self.high = np.asarray(self.high, float)
        self._filter = None
        self._t = None
        self._rejected_in_row = 0
        self._recent: deque = deque(maxlen=32)  # (model, z, t) for a grid start from TDOAs
        self._recent_rss: deque = deque(maxlen=64)   # (model, z, t): the EM readings of the last second
        self._depth_before_start = None         # (t, depth) seen before the filter started
        self._last_separation_t = None          # the last solution-separation check
        self.last_used_t: dict = {}              # sensor -> when a measurement of it was last fused
        self.starts = 0                          # EKF starts: the first, restarts, the acoustic's takeover
        self.excluded: dict = {}                 # sensor -> since when it is not fused (exclude)
        self._last_readmission_t = None
        self._agreeing_fixes = 0                 # consecutive fixes of an excluded sensor that agreed
        if self.method == "pf":
            self._filter = ParticleFilter(self.n_particles, self.low, self.high, self.q_m2_per_s,
                                          np.random.default_rng(self.seed),
                                          n_components=self.max_components)

    @property
    def started(self) -> bool:
        return self._filter is not None

    def _advance(self, t_s: float) -> None:
        # Live, two sources arrive in arrival order, not strictly in time order: a measurement
        # older than the filter (by at most one source's latency) is applied at the filter's
        # time instead of predicting backwards.
        if self._t is not None:
            if t_s <= self._t:
                return
            self._filter.predict(t_s - self._t)
        self._t = t_s

    START_SIGMA_MAX_M = 0.3        # what a start is at worst taken to know
    START_GRID_STEP_M = 0.05       # grid_initial_guess's step

    def _start_ekf(self, t_s: float, pairs, robust=None) -> None:
        x0 = grid_initial_guess(pairs, self.low, self.high, step_m=self.START_GRID_STEP_M, robust=robust)
        self._filter = PositionEKF(x0, self._start_covariance(x0, pairs), self.q_m2_per_s, process=self.process)
        self._t = t_s
        self.starts += 1

    def _start_covariance(self, x0, pairs) -> np.ndarray:
        """What the start's own measurements know of it: the inverse of their Fisher information
        at the start, plus half a grid step squared, at most START_SIGMA_MAX_M. (A fixed 0.3 m
        let the first reflection after a centimetre-good acoustic start drag the filter 30 cm
        off, accepted as a 4-sigma innovation, for seconds: foreign walls-0.95 recordings. The
        price: a start that is itself wrong is corrected more slowly; on hippoloc's own
        thesis-burst reverberant simulation, which no chain handles, p95 went from 41-47 to
        74-78 cm, docs/acoustic.md.)"""
        d = self.dims
        F = np.zeros((d, d))
        for model, z in pairs:
            _, H, sig = model.linearize(np.asarray(x0, float))
            ok = ~np.isnan(np.asarray(z, float))
            H, sig = np.asarray(H)[ok][:, :d], np.broadcast_to(sig, ok.shape)[ok]
            F += (H / sig[:, None] ** 2).T @ H
        P = information_inverse(F)              # infinite where the start set cannot fix it
        if not np.all(np.isfinite(P)):
            return np.eye(d) * self.START_SIGMA_MAX_M ** 2
        w, V = np.linalg.eigh(P + np.eye(d) * (self.START_GRID_STEP_M / 2) ** 2)
        return (V * np.minimum(w, self.START_SIGMA_MAX_M ** 2)) @ V.T

    def update(self, t_s: float, model, z, start_set=None, robust_start=None) -> Estimate | None:
        """Fuse one measurement ``z`` (NaN = missing components) with ``model``.

        ``start_set()``: the (model, z) pairs an EKF would start or restart from, or None when
        they cannot fix a position yet (the EKF then waits); called only when a start, a
        restart or a solution-separation check is due, so that building it costs nothing on
        the usual update. Where it takes ``present`` (the separation check passes True), the
        measurements older than t_s may come Retrodicted by the filter's velocity, so that
        their fix is the present position's.
        """
        c = self.counters
        z = np.asarray(z, float)
        valid = ~np.isnan(z)
        c.reading(z.size, int((~valid).sum()))
        sensor = getattr(model, "sensor", type(model).__name__)
        if self._filter is None:
            pairs = start_set() if start_set is not None else None
            if pairs is None:
                return None
            self._start_ekf(t_s, pairs, robust_start)
        else:
            self._advance(t_s)
            if sensor in self.excluded:
                if not self._readmitted(sensor, t_s, start_set, robust_start):
                    c.held_out += 1
                    return None          # not fused while it is out
            elif self._acoustic_takes_over(sensor, t_s):
                pairs = start_set() if start_set is not None else None
                if pairs is None:
                    return None         # the TDOA waits in the start set; the EM readings lead
                self._start_ekf(t_s, pairs, robust_start)
        seen = self.retrodicted(model, t_s)     # a restart below starts at t_s: the model itself
        prior = self.estimate(self._t, assess=False)      # the prediction, before the update
        nu2, shift = self._against_prior(prior, seen, z, valid)
        restarts_before = c.restarts
        result = self._filter.update(seen, z)
        c.gated += result.gated
        c.restarts += int(result.restarted)
        if result.restarted:
            self.integrity.restarted(t_s)
        if nu2 is not None and result.used and self.method == "ekf" and not result.restarted:
            self.integrity.undetected_shift(t_s, shift)
        if nu2 is not None:
            # the gate drops the largest normalized innovations first (ekf.PositionEKF.update)
            used = np.ones(nu2.size, bool)
            if result.used < nu2.size:
                used[np.argsort(nu2)[result.used:]] = False
                names = getattr(model, "component_ids", ())
                for k in np.flatnonzero(valid)[~used]:
                    name = names[k] if k < len(names) else str(k)
                    c.excluded[name] = c.excluded.get(name, 0) + 1
            self.integrity.observe(t_s, sensor, nu2, used)
        if result.used:
            self.last_used_t[sensor] = t_s
            c.readings_used += 1
            self._rejected_in_row = 0
        elif result.gated:
            self._rejected_in_row += 1
            pairs = (start_set() if self.method == "ekf" and start_set is not None
                     and self._rejected_in_row >= self.restart_after_rejected else None)
            if pairs is not None:
                self._restart(t_s, pairs, model, z, robust_start)
                self._rejected_in_row = 0
        if self.method == "ekf":
            self._keep_in_box(t_s, model, z, start_set, robust_start)
        self._check_separation(t_s, start_set, robust_start)
        if (result.used and isinstance(self._filter, PositionEKF) and c.restarts == restarts_before
                and self._filter.dims >= 2):
            # the solution without this measurement is the prediction (integrity.last_update)
            moved = float(np.linalg.norm(self._filter.position[:2] - prior.x[:2]))
            self.integrity.last_update(t_s, moved, float(np.sqrt(np.linalg.eigvalsh(prior.P[:2, :2])[-1])))
        est = self.estimate(t_s)
        if c.restarts == restarts_before:
            est.information_share = information_share(prior.P, est.P)
        return est

    # The acoustic takes over from the EM readings by a start of its own: where it has not been
    # fused for longer than its start set spans (never, at a run's start), an EKF the EM
    # readings led is started afresh from the TDOAs' start set, as acoustic alone starts, and
    # the TDOAs wait for it. Updating the EM-led filter with them instead let its centimetres of
    # error and the velocity its readings' noise gave drag the first seconds (foreign
    # anechoic recording, seed 2, second 1: 1.14 cm fused against 0.07 cm acoustic alone,
    # with 4 TDOAs gated; tests/foreign/fused.py).
    TDOA_START_SPAN_S = 2.0        # the start set: the TDOAs of the last this many seconds

    def _acoustic_takes_over(self, sensor: str, t_s: float) -> bool:
        if sensor != "acoustic" or self.method != "ekf" or not self.last_used_t:
            return False
        last = self.last_used_t.get("acoustic")
        others = max((tt for s, tt in self.last_used_t.items() if s != "acoustic"), default=None)
        return others is not None and (last is None or (t_s - last > self.TDOA_START_SPAN_S and others > last))

    def exclude(self, sensor: str, t_s: float, other, why: str) -> None:
        """Stop fusing ``sensor`` and go on from ``other``, another sensor's own filter (fused:
        the EM readings' EKF, with its process model: a random walk of 0.01 m^2/s, EM alone's;
        a constant-velocity model of 0.1 m^2/s^3 driven by the EM readings made 19.2 cm where
        EM alone made 14.9): its measurements are held out until a fix from them agrees with
        the filter again (_readmitted). For a sensor whose solution and the other's disagree
        while its own data put it in doubt (em_referee.EmReferee._judge)."""
        import copy

        self._filter = copy.deepcopy(other._filter)
        self._t = other._t
        self.starts += 1
        self.excluded[sensor] = t_s
        self._last_readmission_t = None
        self._agreeing_fixes = 0
        self.counters.sensor_exclusions[sensor] = self.counters.sensor_exclusions.get(sensor, 0) + 1
        self.integrity.restarted(t_s)
        self.integrity.excluded(sensor, t_s, why)

    def _readmitted(self, sensor: str, t_s: float, start_set, robust_start) -> bool:
        """An excluded sensor comes back by a start of its own once a fix from its recent
        measurements alone (the start set, as at a start) has agreed with the filter within the
        chi-square(2) point of their joint covariance at the monitor's risk at every check
        (once per SEPARATION_EVERY_S) for the monitor's window: the span over which the
        disagreement that excluded it was judged. (Readmitted at the first agreeing fix, the
        acoustic of a walls-0.95 recording went back to a reflection within a second, 4 ->
        136 cm.)"""
        last = self._last_readmission_t
        if start_set is None or (last is not None and t_s - last < self.SEPARATION_EVERY_S):
            return False
        self._last_readmission_t = t_s
        pairs = start_set()
        if pairs is None:
            return False
        test, _, _ = self._fix_against_filter(t_s, pairs, robust_start, self.START_GRID_STEP_M, 0.0)
        if test > self.integrity.separation_gate:
            self._agreeing_fixes = 0
            return False
        self._agreeing_fixes += 1
        if self._agreeing_fixes * self.SEPARATION_EVERY_S < self.integrity.window_s:
            return False
        del self.excluded[sensor]
        self.integrity.excluded(sensor, t_s, None)
        self._start_ekf(t_s, pairs, robust_start)
        return True

    def retrodicted(self, model, t_s: float):
        """``model`` for a measurement at t_s seen from the filter's state (Retrodicted), when
        t_s is older than the filter and the filter has a velocity; the model itself
        otherwise (the random walk's best position then is the present one; the particle
        filter's likelihood takes the model's own)."""
        f = self._filter
        if self._t is None or t_s >= self._t or not isinstance(f, PositionEKF) or f.velocity is None:
            return model
        return Retrodicted(model, f.velocity * (self._t - t_s))

    # Solution separation (RAIM's idea, one independent solution): every SEPARATION_EVERY_S a
    # fix from the recent measurements alone (the start set: no filter memory, a robust cost)
    # is compared with the filter. A filter that has locked onto what the sensors no longer
    # show (a reflection's geometry, a mirror image) while the extractor feeds it only what
    # agrees with it passes its own innovation tests; the fix from the data does not follow it.
    # (Restarting the filter at the fix after three disagreements in a row, where the fix fits
    # the data better, was tried: on a pyroomacoustics walls-0.95 recording whose TDOAs were
    # wrong as a whole it made 85 cm RMSE 117 cm. The disagreement degrades the estimate and
    # widens its protection level instead; the filter is left alone.)
    SEPARATION_EVERY_S = 1.0

    def _check_separation(self, t_s, start_set, robust_start) -> None:
        if start_set is None or self._filter is None:
            return
        last = self._last_separation_t
        if last is not None and t_s - last < self.SEPARATION_EVERY_S:
            return
        self._last_separation_t = t_s
        # the fix is the present position's: each measurement seen from where the filter's
        # velocity puts the receiver at its time (a fix of the last 2 s of TDOAs as they are
        # lies where the vehicle was about a second ago: 14-16 cm behind at 0.1 m/s, six
        # false disagreements on an image-source walls-0.95 recording, 12 % degraded, exit 3)
        pairs = start_set(present=True) if _takes_present(start_set) else start_set()
        if pairs is None:
            return
        step = self.START_GRID_STEP_M if self.dims == 2 else 2 * self.START_GRID_STEP_M
        f, extra = self._filter, None
        lags = [float(np.linalg.norm(m.shift)) for m, _ in pairs if isinstance(m, Retrodicted)]
        if lags and float(np.linalg.norm(f.velocity)) > 0:
            # ... and the test takes what the velocity's own uncertainty makes of that over the
            # mean lag; the protection level does not (it is the fix's position, not the
            # comparison's): a velocity still unknown (a fused loop's first second) made the
            # fix's sigma half a metre, the level 2 m and the loop's failsafe end 3 of 4
            # ArduSub rehearsals at 1.2 s
            lag_s = float(np.mean(lags)) / float(np.linalg.norm(f.velocity))
            extra = f.P[f.dims:, f.dims:] * lag_s ** 2
        test, d, P_fix = self._fix_against_filter(t_s, pairs, robust_start, step, (step / 2) ** 2, extra)
        disagree = test > self.integrity.separation_gate
        self.integrity.separation(t_s, float(np.linalg.norm(d)) if disagree else 0.0,
                                  float(np.sqrt(np.linalg.eigvalsh(P_fix[:2, :2])[-1])))

    def _fix_against_filter(self, t_s, pairs, robust_start, step_m: float, grid_var: float, extra=None):
        """A fix from ``pairs`` alone (a grid search of ``step_m``, robust as at a start) against
        the filter at t_s: the chi-square(2) of their horizontal distance in their joint
        covariance (plus ``extra``, what the comparison itself adds), that distance (vector)
        and the fix's own covariance (its start covariance plus ``grid_var`` for the grid)."""
        x_fix = grid_initial_guess(pairs, self.low, self.high, step_m=step_m, robust=robust_start)
        P_fix = self._start_covariance(x_fix, pairs) + np.eye(self.dims) * grid_var
        e = self.estimate(t_s, assess=False)
        d = (e.x - x_fix)[:2]
        joint = e.P + P_fix if extra is None else e.P + P_fix + extra
        return float(d @ np.linalg.solve(joint[:2, :2], d)), d, P_fix

    def _restart(self, t_s, pairs, model, z, robust_start) -> None:
        """A new EKF from a grid search over ``pairs``, updated with the measurement at hand."""
        self._start_ekf(t_s, pairs, robust_start)
        self._filter.update(model, z)
        self.counters.restarts += 1
        self.integrity.restarted(t_s)

    def _against_prior(self, e: Estimate, model, z, valid):
        """The measurement against the filter's prediction ``e``, before the update and its
        gate, from one linearization: nu^2 / S of each valid component (what the integrity
        monitor judges the filter by), and the largest horizontal move one component wrong by
        what the gate lets through (its chi-square point of the whole S) would make,
        |K_j| sqrt(gate / (S^-1)_jj) (integrity.undetected_shift). (None, 0) without a valid
        component."""
        if not valid.any():
            return None, 0.0
        h, H, sig = model.linearize(e.x)
        H = np.asarray(H)[valid][:, : self.dims]
        r = np.broadcast_to(np.asarray(sig, float), valid.shape)[valid] ** 2
        S = H @ e.P @ H.T + np.diag(r)
        nu = z[valid] - np.asarray(h)[valid]
        nu2 = nu * nu / np.maximum(np.einsum("ki,ij,kj->k", H, e.P, H) + r, 1e-300)
        Si = np.linalg.inv(S)
        K = e.P @ H.T @ Si                            # (dims, m)
        gate = chi2.ppf(0.999, H.shape[0])
        d = min(2, self.dims)
        shift = max(np.linalg.norm(K[:d, j]) * np.sqrt(gate / Si[j, j]) for j in range(H.shape[0]))
        return nu2, float(shift)

    # beyond this outside the tank the EKF has diverged (a constant-velocity state running
    # away on a burst of bad TDOAs): it restarts; closer, its position is put back on the wall
    OUTSIDE_RESTART_M = 0.25

    def _keep_in_box(self, t_s, model, z, start_set, robust_start) -> None:
        """The vehicle is in the tank: an EKF position outside it is clamped to the wall (its
        velocity's outward part dropped), or far outside a restart from a grid search. The
        particle filter needs none (particles outside weigh zero)."""
        f = self._filter
        p = f.position
        low, high = self.low[: p.size], self.high[: p.size]
        out = np.maximum(low - p, 0) + np.maximum(p - high, 0)
        if not out.any():
            return
        self.counters.clamped += 1
        if out.max() > self.OUTSIDE_RESTART_M and start_set is not None:
            pairs = start_set()
            if pairs is not None:
                self._restart(t_s, pairs, model, z, robust_start)
                return
        v = f.velocity
        if v is not None:
            v[(p < low) & (v < 0)] = 0.0
            v[(p > high) & (v > 0)] = 0.0
        np.clip(p, low, high, out=p)

    def _with_depth(self, pairs, t_s: float):
        """A start set with the latest depth reading (within 1 s) added: beacons that lie in one
        plane leave a 3-D start mirrored about it, and the depth sensor tells the two apart."""
        d = self._depth_before_start
        if pairs is None or d is None or abs(t_s - d[0]) > 1.0 or self.dims != 3:
            return pairs
        return pairs + [(self.depth_model, np.array([d[1]]))]

    ROBUST_RSS_START = 3.0
    RSS_SEPARATION_SPAN_S = 1.0    # the EM readings of the separation check's fix

    def add_rss(self, t_s: float, model, rss_db) -> Estimate | None:
        rss_db = np.asarray(rss_db, float)
        # One beacon more than the state has dimensions leaves no mirror ambiguity.
        enough = (~np.isnan(rss_db)).sum() >= self.dims + 1
        # The start's cost is robust (each beacon's residual capped at ROBUST_RSS_START
        # sigmas): a least-squares start lets one beacon that is far off (a reflector, a wrong
        # calibration) place the filter where that beacon fits and another does not, and the
        # gate then excludes the right one for the rest of the run.
        self._recent_rss.append((model, rss_db, t_s))

        def start_set(present: bool = False):
            if not enough:
                return None
            if not present:
                return self._with_depth([(model, rss_db)], t_s)
            # the separation check's fix: the readings of the last second, each seen from the
            # filter's velocity at its time, with the start's robust cost. On one reading the
            # check was a test of that reading: a fading null put its fix 0.37-0.50 m from a
            # filter right to centimetres (4-5 of its sigma) in 2 of 5 live EM loops on
            # vehicle-sim, and degraded a second of estimates each time
            return self._with_depth(self._seen_now(self._recent_rss, t_s, self.RSS_SEPARATION_SPAN_S, True), t_s)

        return self.update(t_s, model, rss_db, start_set, robust_start=self.ROBUST_RSS_START)

    def _seen_now(self, recent, t_s: float, span_s: float, present: bool, prepare=None) -> list:
        """The (model, z) of the ``recent`` (model, z, t) within ``span_s`` before t_s, each model
        through ``prepare``, and with ``present`` seen from the filter's velocity at its time
        (Retrodicted), so that their fix is the present position's."""
        f = self._filter
        v = f.velocity if present and isinstance(f, PositionEKF) else None
        out = []
        for m, z, t in recent:
            if t_s - t < span_s:
                m = m if prepare is None else prepare(m)
                out.append((m if v is None else Retrodicted(m, v * (t_s - t)), z))
        return out

    def add_tdoa(self, t_s: float, pair_model, tau_s: float) -> Estimate | None:
        z = np.array([tau_s])
        self._recent.append((pair_model, z, t_s))

        def start_set(present: bool = False):
            # The TDOAs of the last two seconds with a robust cost: in a reverberant tank some
            # of them are reflections, and the start must follow the consensus of the rest.
            # ``present``: each seen from the filter's state at its time (Retrodicted), so
            # that the fix is where the receiver is now, not where it was on average.
            recent = self._seen_now(self._recent, t_s, self.TDOA_START_SPAN_S, present,
                                    lambda m: m.pair_with_sigma(max(m.sigma_s, 3e-5)))
            distinct = {(m.i, m.j) for m, _ in recent}
            enough = len(distinct) >= self.dims + 1 and len(recent) >= 3 * (self.dims + 1)
            return self._with_depth(recent, t_s) if enough else None

        return self.update(t_s, pair_model, z, start_set, robust_start=2.0)

    def add_depth(self, t_s: float, depth_m: float) -> None:
        if self.depth_model is None or self.dims != 3:
            return
        if self._filter is None:
            self._depth_before_start = (t_s, float(depth_m))
            return
        self._advance(t_s)
        r = self._filter.update(self.depth_model, np.array([depth_m]))
        self.counters.depth_updates += r.used

    def estimate(self, t_s: float, assess: bool = True) -> Estimate:
        """The filter's estimate at t_s, with its integrity (``assess=False``: without)."""
        if isinstance(self._filter, PositionEKF):
            f = self._filter
            if f.velocity is None:
                e = Estimate(t_s, f.x.copy(), f.P.copy())
            else:
                d = f.dims
                e = Estimate(t_s, f.position.copy(), f.position_covariance.copy(), f.velocity.copy(),
                             f.P[d:, d:].copy())
        else:
            x, P = self._filter.estimate()
            e = Estimate(t_s, x, P)
        if assess:
            e.integrity = self.integrity.assess(t_s, e.P)
        return e


class EMLocalizer(Localizer):
    """A :class:`Localizer` bound to one RSS model (the EM-only pipeline)."""

    def __init__(self, model, low, high, method="ekf", q_m2_per_s=0.01, n_particles=2000,
                 seed=0, depth_model=None, process="random_walk"):
        self.model = model
        super().__init__(model.dims, low, high, method, q_m2_per_s, n_particles, seed,
                         depth_model, max_components=max(model.n_beacons, 1), process=process)

    def add_rss(self, t_s: float, rss_db) -> Estimate | None:  # type: ignore[override]
        return super().add_rss(t_s, self.model, rss_db)
