"""How far to trust each estimate: a horizontal protection level and an integrity state.

A filter's covariance says how good its position is *if* its models hold. Whether they hold
shows in its innovations: a measurement predicted from the filter's position and covariance has
innovation nu with predicted variance S = H P H' + R, so nu^2 / S is chi-square(1) while the
filter is consistent. The monitor keeps, per sensor, the normalized innovations of the last
``window_s`` seconds -- of every valid component, the ones the gate rejected included, taken
*before* the update (a gated measurement that is right and a filter that is wrong look the same
from inside the gate) -- and from them:

- the **consistency factor** lambda: the median of nu^2 / S over the window divided by the
  chi-square(1) median (0.455). The median lets a minority of outliers (reflections, fades)
  pass without moving it; a filter whose position is off by more than its covariance says
  moves it, whatever the sensor. lambda >= 1 scales the horizontal covariance in the
  protection level (covariance matching, Mehra 1972, made robust by the median);
- the **rejected share**: the components of the window the gate refused. The gate is set at
  the 99.9 % point, so a consistent filter rejects about 1 in 1000 plus the extractor's
  outliers; when half or more are refused (``REJECTED_MAX``), either the sensor has gone bad or
  the filter has locked onto something the sensor does not see (a reflection, a mirror image).

Protection level (docs/replay.md): HPL = k * sqrt(lambda * mu_max(P_h)), mu_max the largest
eigenvalue of the horizontal covariance and k = sqrt(chi2_2.ppf(1 - risk)) (3.72 at 1e-3):
the radius of the circle around the estimate that a 2-D Gaussian error with that covariance
leaves with probability below ``risk`` (the major axis' sigma in both directions, so the circle
holds the ellipse). It assumes the error is Gaussian with the inflated covariance; what the
window cannot see (a bias common to every sensor, a change faster than the window) it does not
bound -- the state says when the assumption is in doubt.

States, with their reason:
- ``lost``: no estimate yet, or no measurement used for ``lost_after_s``; the protection level
  is infinite.
- ``degraded``: a sensor's lambda beyond what its window's sampling allows
  (``lambda_bound``), half or more of a sensor's window rejected, half or more of a sensor's
  window scattered beyond one arrival (acoustic/resolution.py: TDOAs of a detector that takes
  now one path, now another), a fix from the recent
  measurements alone disagreeing with the filter (solution separation), fused, the EM readings'
  own solution disagreeing with the fused one (estimation/sensor_separation.py), the audio's and
  the I/Q's clocks found to disagree (estimation/clock_offset.py; the level grows by the offset
  times the speed), a filter restart in the last window, or a protection level above the alert
  limit.
- ``ok``: otherwise.

Beside the fault-free bound, the level of an estimate covers its own update's measurement
being wrong (``last_update``: the move the update made plus k times the prediction's sigma),
and where a sensor's components do go wrong, the largest move one could have made unseen in
the last updates (``undetected_shift``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2, norm

from .noise_scale import CHI2_1_MEDIAN

STATES = ("ok", "degraded", "lost")


def protection_factor(risk: float) -> float:
    """k with P(|e| > k sigma_major) <= risk for a 2-D Gaussian error (chi-square 2 dof)."""
    return float(np.sqrt(chi2.ppf(1.0 - risk, 2)))


def lambda_bound(n: int, alpha: float = 1e-3) -> float:
    """The largest median(nu^2) / 0.455 that n consistent chi-square(1) samples reach with
    probability 1 - alpha: the sample median's order statistic at the upper alpha point (its
    binomial normal approximation), mapped through the chi-square(1) quantile. At n = 20 it is
    3.3, at n = 60 2.0, at n = 200 1.5: a short window tells less."""
    if n < 1:
        return np.inf
    q = 0.5 + norm.ppf(1 - alpha) * 0.5 / np.sqrt(n)
    return float(chi2.ppf(min(q, 1 - 1e-9), 1) / CHI2_1_MEDIAN)


def inflated_covariance(P, integrity: "Integrity | None"):
    """P scaled so that its horizontal major axis gives the protection level at the risk
    (HPL / k): what an autopilot is told the position is worth. Never smaller than P; None
    for a lost estimate (no protection level to give: send nothing)."""
    P = np.asarray(P, float)
    if integrity is None:
        return P
    if not np.isfinite(integrity.hpl_m) or integrity.state == "lost":
        return None
    h = P[:2, :2] if P.shape[0] >= 2 else P
    mu = float(np.linalg.eigvalsh(h)[-1])
    sigma = integrity.hpl_m / protection_factor(integrity.risk)
    return P * max(1.0, sigma ** 2 / mu) if mu > 0 else P


@dataclass(frozen=True)
class Integrity:
    hpl_m: float          # horizontal protection level at the monitor's risk
    state: str            # ok / degraded / lost
    reason: str           # why not ok ("" when ok)
    consistency: float    # the worst sensor's lambda
    risk: float = 1e-3    # the probability the error lies beyond hpl_m (when the state is ok)


class IntegrityMonitor:
    """Per-sensor windows of normalized innovations and the integrity of each estimate.

    ``observe(t, sensor, nu2, used)`` after each update (nu2: nu^2 / S of each valid component
    before the update, used: which components the filter fused); ``restarted(t)`` when the
    filter re-initialises; ``assess(t, P)`` for the estimate at t with covariance P.
    """

    # half a window refused: the median's breakdown point, past which no consistency of the
    # majority can be asserted (reverberant rooms refuse 3-40 % of TDOAs and stay consistent)
    REJECTED_MAX = 0.5
    FAST = 6                   # the last components, for a change faster than the window
    # a sensor that refused this share of its window's components has components that go
    # wrong: the level then covers the one that may have passed the gate (undetected_shift)
    FAULTY_SHARE = 0.01
    MIN_SAMPLES = 12           # fewer components in a window tell nothing yet
    # half a window's components scattered beyond one arrival: the majority no longer follows
    # the direct path (the median's breakdown point again; acoustic/resolution.py)
    UNRESOLVED_MAX = 0.5

    def __init__(self, risk: float = 1e-3, window_s: float = 5.0, lost_after_s: float = 2.0,
                 alert_limit_m: float | None = None):
        if not 0 < risk < 0.5:
            raise ValueError("risk must lie in (0, 0.5)")
        self.risk = risk
        self.k = protection_factor(risk)
        self.window_s = window_s
        self.lost_after_s = lost_after_s
        self.alert_limit_m = alert_limit_m
        self._windows: dict[str, deque] = {}
        self._last_used_t: float | None = None
        self._last_restart_t: float | None = None
        self._separation: tuple | None = None
        self._clock: tuple | None = None          # (ClockOffset, speed) when significant
        self._sensors_apart = None                # the last Separation when the sensors disagree
        self._undetected: deque = deque(maxlen=self.FAST)   # (t, shift) of the last updates
        self._last_update: tuple | None = None    # (t, move, prediction sigma) of the last update
        self._excluded: dict = {}                 # sensor -> (since, why): not fused (Localizer.exclude)
        self._resolution: dict[str, deque] = {}   # sensor -> (t, resolved) of its components
        # a fix from the recent data alone disagrees with the filter beyond this chi-square(2)
        # point of their joint covariance (the risk's)
        self.separation_gate = float(chi2.ppf(1.0 - risk, 2))

    def observe(self, t_s: float, sensor: str, nu2, used) -> None:
        w = self._windows.setdefault(sensor, deque())
        nu2 = np.atleast_1d(np.asarray(nu2, float))
        used = np.atleast_1d(np.asarray(used, bool))
        for a, b in zip(nu2, used):
            w.append((t_s, a, b))
        if used.any():
            self._last_used_t = t_s
        self._trim(w, t_s)

    def _trim(self, w: deque, t_s: float) -> None:
        """Drop a window's rows older than ``window_s`` before t_s."""
        while w and w[0][0] < t_s - self.window_s:
            w.popleft()

    def observe_refused(self, t_s: float, sensor: str) -> None:
        """A component the extractor refused before the filter saw it (a TDOA flagged poor or
        outlier): rejected, with no innovation."""
        self.observe(t_s, sensor, [np.nan], [False])

    def observe_resolution(self, t_s: float, sensor: str, resolved: bool, limit_m: float) -> None:
        """Whether a component's stated scatter is that of one arrival (``limit_m`` the largest
        such scatter, for the reason's text): acoustic/resolution.py."""
        w = self._resolution.setdefault(sensor, deque())
        w.append((t_s, bool(resolved), float(limit_m)))
        self._trim(w, t_s)

    def _unresolved_reason(self, name: str, t_s: float) -> str | None:
        """Half or more of the sensor's window scattered beyond one arrival, or None."""
        rows = [(ok, lim) for tt, ok, lim in self._resolution.get(name, ()) if tt >= t_s - self.window_s]
        if len(rows) < self.MIN_SAMPLES:
            return None
        share = 1 - sum(ok for ok, _ in rows) / len(rows)
        if share < self.UNRESOLVED_MAX:
            return None
        return (f"{name}: {100 * share:.0f} % of the last {self.window_s:g} s scattered beyond one arrival "
                f"(more than {100 * min(lim for _, lim in rows):.1f} cm: reflections as strong as the direct path)")

    def restarted(self, t_s: float) -> None:
        self._last_restart_t = t_s
        self._separation = None

    def separation(self, t_s: float, distance_m: float, fix_sigma_m: float) -> None:
        """The last solution-separation check: how far a fix from the recent measurements
        alone lies from the filter (0 when the two agree), and that fix's own sigma."""
        self._separation = (t_s, distance_m, fix_sigma_m) if distance_m > 0 else None

    def clock_offset(self, t_s: float, offset, speed_m_s: float) -> None:
        """The latest clock check between the I/Q and the audio (estimation/clock_offset.py)
        and the speed now: a real offset puts the fused track |offset| * speed from where the
        EM readings place the vehicle."""
        self._clock = (offset, speed_m_s) if offset is not None and offset.significant else None

    def undetected_shift(self, t_s: float, shift_m: float) -> None:
        """How far the last update could have moved the horizontal estimate had one of its
        components been wrong by as much as the gate lets pass (RAIM's protection against the
        fault it cannot detect): the level covers the largest of the last FAST updates'."""
        self._undetected.append((t_s, float(shift_m)))

    def last_update(self, t_s: float, moved_m: float, prior_sigma_m: float) -> None:
        """The update that makes the estimate at t_s: how far it moved the horizontal position
        and the prediction's own sigma (major axis) before it. The level of that estimate
        covers the update's measurement being wrong (solution separation between the
        solutions with and without it, the prediction being the one without)."""
        self._last_update = (t_s, float(moved_m), float(prior_sigma_m))

    def sensor_separation(self, t_s: float, separation) -> None:
        """The latest fused-against-EM-alone check (estimation/sensor_separation.py)."""
        self._sensors_apart = separation if separation is not None and separation.disagree else None

    def sensor_figures(self, t_s: float) -> dict:
        """Per sensor: (components judged in the window, lambda, rejected share, lambda of the
        last FAST components)."""
        out = {}
        for name, w in self._windows.items():
            rows = [(a, b) for tt, a, b in w if tt >= t_s - self.window_s]
            if not rows:
                continue
            nu2 = np.array([a for a, _ in rows])
            used = np.array([b for _, b in rows])
            judged = nu2[~np.isnan(nu2)]
            lam = float(np.median(judged) / CHI2_1_MEDIAN) if judged.size else 1.0
            fast = float(np.median(judged[-self.FAST:]) / CHI2_1_MEDIAN) if judged.size else 1.0
            out[name] = (judged.size, lam, float(1 - used.mean()), fast)
        return out

    def _own_reasons(self, name: str, n: int, lam: float, rejected: float) -> list[str]:
        """What a sensor's own window says against the filter (its consistency, its rejected
        share)."""
        out = []
        if lam > lambda_bound(n):
            out.append(f"{name} innovations {np.sqrt(lam):.1f}x their predicted spread")
        if rejected >= self.REJECTED_MAX:
            out.append(f"{name}: {100 * rejected:.0f} % of the last {self.window_s:g} s rejected")
        return out

    def in_doubt(self, sensor: str, t_s: float) -> str | None:
        """Why the filter, led by ``sensor``, may be wrong by its own data now, or None: what
        tells which of two disagreeing sensors is wrong. Its window's consistency or rejected
        share failing, half its window scattered beyond one arrival, a fix from its recent
        measurements alone disagreeing, or its components going wrong at all (FAULTY_SHARE of
        its window refused: the reflections that let an acoustic filter lock onto a consistent
        wrong solution, which no check of its own then sees; an anechoic tank refuses none)."""
        fig = self.sensor_figures(t_s).get(sensor)
        enough = fig is not None and fig[0] >= self.MIN_SAMPLES
        reasons = self._own_reasons(sensor, *fig[:3]) if enough else []
        unresolved = self._unresolved_reason(sensor, t_s)
        if unresolved is not None:
            reasons.append(unresolved)
        if enough and not reasons and fig[2] >= self.FAULTY_SHARE:
            reasons.append(f"{100 * fig[2]:.0f} % of its last {self.window_s:g} s refused")
        sep = self._recent_separation(t_s)
        if sep is not None:
            reasons.append(f"a fix from its last measurements alone lies {sep[1]:.2f} m from the filter")
        return "; ".join(reasons) or None

    def _recent_separation(self, t_s: float):
        """The last solution-separation disagreement (t, distance, fix sigma), while it is
        recent (two windows), else None."""
        sep = self._separation
        return sep if sep is not None and t_s - sep[0] <= 2 * self.window_s else None

    def excluded(self, sensor: str, t_s: float, why: str | None) -> None:
        """``sensor`` is excluded from now (``why``), or readmitted (None): while it is out,
        every estimate is degraded with the reason."""
        if why is None:
            self._excluded.pop(sensor, None)
        else:
            self._excluded[sensor] = (t_s, why)

    def assess(self, t_s: float, P) -> Integrity:
        P = np.asarray(P, float)
        if self._last_used_t is None or t_s - self._last_used_t > self.lost_after_s:
            why = ("no measurement used yet" if self._last_used_t is None
                   else f"no measurement used for {t_s - self._last_used_t:.1f} s")
            return Integrity(np.inf, "lost", why, np.nan, self.risk)
        reasons = [f"{name} excluded {t_s - t0:.1f} s ago ({why})" for name, (t0, why) in sorted(self._excluded.items())]
        worst = 1.0
        faulty = 0.0
        for name, (n, lam, rejected, fast) in sorted(self.sensor_figures(t_s).items()):
            if n < self.MIN_SAMPLES or name in self._excluded:
                continue
            faulty = max(faulty, rejected)
            # the protection level takes the window's factor and the last components' (a
            # turn the motion model did not expect shows in a few innovations at once)
            worst = max(worst, lam, fast)
            reasons += self._own_reasons(name, n, lam, rejected)
        for name in sorted(self._resolution):
            unresolved = None if name in self._excluded else self._unresolved_reason(name, t_s)
            if unresolved is not None:
                reasons.append(unresolved)
        h = P[:2, :2] if P.shape[0] >= 2 else P
        if not np.all(np.isfinite(h)):
            return Integrity(np.inf, "lost", "covariance not finite", worst, self.risk)
        mu = float(np.linalg.eigvalsh(h)[-1])
        hpl = self.k * np.sqrt(max(mu, 0.0) * worst)
        recent = [sh for tt, sh in self._undetected if t_s - tt <= self.window_s]
        if recent and faulty >= self.FAULTY_SHARE:
            # where the sensor's components do go wrong (a share refused in the window), one
            # that went wrong by less than the gate may be in the estimate: the level covers
            # the largest move such a component could have made in the last updates
            hpl = max(hpl, max(recent) + self.k * np.sqrt(max(mu, 0.0)))
        lu = self._last_update
        if lu is not None and lu[0] == t_s:
            # the estimate's own update may have fused a wrong component that passed the gate
            # (a reflection inside a wide gate): the error is then at most the move it made
            # plus the prediction's error without it. Reverberant image-source rooms put
            # 0.15-0.9 % of ok estimates outside the level without this cover (0-0.13 % with
            # it, a risk of 0.1 %); the price, a level about twice as wide where the
            # constant-velocity prediction is loose (foreign anechoic, median 2.6 -> 5.7 cm)
            hpl = max(hpl, lu[1] + self.k * lu[2])
        sep = self._recent_separation(t_s)
        if sep is not None:
            # the error is at most the separation plus the fix's own error (solution separation)
            hpl = max(hpl, sep[1] + self.k * sep[2])
            reasons.append(f"a fix from the last measurements alone lies {sep[1]:.2f} m from the filter")
        if self._sensors_apart is not None:
            # which sensor is wrong the data cannot say: the level covers the EM solution's
            # being the right one (solution separation)
            sep = self._sensors_apart
            hpl = max(hpl, sep.distance_m + self.k * sep.em_sigma_m)
            reasons.append(f"the EM readings' own solution lies {sep.distance_m:.2f} m from the fused one "
                           f"(sigma {sep.em_sigma_m:.2f} m)")
        if self._clock is not None:
            # which clock is right the data cannot say: the level covers either
            # (the offset's own error at the risk's normal point included)
            off, speed = self._clock
            hpl += (abs(off.offset_s) + norm.ppf(1 - self.risk / 2) * off.sigma_s) * speed
            reasons.append(f"the audio's time stamps run {abs(off.offset_s):.2f} s (+-{off.sigma_s:.2f}) "
                           f"{'late' if off.offset_s > 0 else 'early'} against the I/Q's "
                           f"(the EM readings along the acoustic track)")
        if self._last_restart_t is not None and t_s - self._last_restart_t < self.window_s:
            reasons.append(f"filter restarted {t_s - self._last_restart_t:.1f} s ago")
        if self.alert_limit_m is not None and hpl > self.alert_limit_m:
            reasons.append(f"protection level {hpl:.3f} m above the alert limit {self.alert_limit_m:g} m")
        return Integrity(float(hpl), "degraded" if reasons else "ok", "; ".join(reasons), worst, self.risk)
