"""Closed loops in process: a controller, the vehicle simulator and the position the
controller sees (ideal, white noise, or later hippoloc's own localization), stepped on a
virtual clock. ``follow`` runs path following (RHSC or ALOS), ``track`` trajectory tracking
(geometric); both return a time series and a summary (docs/control.md defines its keys)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import HippolocError
from ..vehicle.attitude import euler_zyx, quat_from_euler, quat_to_rot
from ..vehicle.dynamics import POS, QUAT, VEL, rest_state
from ..vehicle.params import VehicleParams
from ..vehicle.simulator import VehicleSimulator
from .auxiliary import SurgeRollLaws
from .paths import WaypointPath
from .position_filter import DeadReckoningFilter

LOCALIZATION_WARM_UP_S = 2.0   # localized at the start before setting off
CONVERGED_M = 0.1       # "after first convergence": from the first time the error is below this


@dataclass
class RunResult:
    t_s: np.ndarray
    states: np.ndarray                       # (n, 13) true states
    measured_m: np.ndarray                   # (n, 3) positions the controller saw
    inputs: np.ndarray                       # (n, 4) demanded u1..u4
    saturated: np.ndarray                    # (n,) thrusters cut the demand
    summary: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """What separates the thesis' ideal from its realistic case (2.4.3)."""

    name: str = "ideal"
    position_noise_m: float = 0.0
    position_filter: bool = True             # noisy fixes fused with the measured velocity
    model_mismatch: bool = False             # C_A dropped, damping 50 % off in the controller
    torque_limit_nm: float | None = None     # hard limits on u3, u4

    @staticmethod
    def named(name: str) -> "Scenario":
        if name == "ideal":
            return Scenario("ideal")
        if name == "realistic":
            return Scenario("realistic", 0.2, True, True, 0.5)
        raise HippolocError(f"--scenario {name!r}: expected ideal or realistic")


def start_state(path: WaypointPath) -> np.ndarray:
    """At rest at the path's start, facing the first waypoint (level)."""
    p0 = path.start
    d = path.waypoints_m[0] - p0
    if np.linalg.norm(d) < 1e-6:
        d = path.waypoints_m[1] - p0
    yaw = np.arctan2(d[1], d[0])
    pitch = np.arctan2(-d[2], np.hypot(d[0], d[1]))
    return rest_state(p0, quat_from_euler(0.0, pitch, yaw))


def path_summary(path: WaypointPath, res: RunResult, wall_s: float, solver_s=()) -> dict:
    p = res.states[:, POS]
    e = path.cross_track(p)
    below = np.nonzero(e < CONVERGED_M)[0]
    k0 = int(below[0]) if below.size else len(e)
    after = e[k0:]
    euler = euler_zyx(res.states[:, QUAT])
    sim_s = float(res.t_s[-1] - res.t_s[0]) if len(res.t_s) > 1 else 0.0
    solver_ms = np.asarray(solver_s, float) * 1e3
    return {
        "cross_track_rms_m": float(np.sqrt(np.mean(after ** 2))) if after.size else float("nan"),
        "cross_track_max_m": float(after.max()) if after.size else float("nan"),
        "converged_at_s": float(res.t_s[k0]) if below.size else float("nan"),
        # the depth part of the cross-track error: z against the path's nearest point
        "depth_rms_m": float(np.sqrt(np.mean((p[k0:, 2] - path.nearest_point(p[k0:])[:, 2]) ** 2))) if after.size else float("nan"),
        "roll_rms_deg": float(np.degrees(np.sqrt(np.mean(euler[:, 0] ** 2)))),
        "duration_s": sim_s,
        "realtime_factor": sim_s / wall_s if wall_s > 0 else float("inf"),
        "saturated_fraction": float(np.mean(res.saturated)),
        "solver_ms_p50": float(np.percentile(solver_ms, 50)) if solver_ms.size else float("nan"),
        "solver_ms_p99": float(np.percentile(solver_ms, 99)) if solver_ms.size else float("nan"),
    }


def follow(path: WaypointPath, vehicle: VehicleParams, controller: str = "rhsc",
           scenario: Scenario = Scenario(), seed: int = 0, dt_s: float = 0.01,
           max_time_s: float | None = None, rhsc_settings=None, localization: str | None = None,
           tank=None) -> RunResult:
    """Path following on the in-process simulator until the end of the path (or max_time_s,
    by default twice the path's length at its speed, plus 20 s). ``localization`` (em,
    acoustic, fused): the follower's position comes from hippoloc's own Localizer on
    measurements made from the true position in ``tank``'s beacons (localization_loop.py)
    instead of the scenario's noisy fixes; the vehicle is localized at its start for 2 s first."""
    from .alos import ALOS
    from .rhsc import RHSC, RHSCSettings

    rng = np.random.default_rng(seed)
    model = vehicle.mismatched() if scenario.model_mismatch else vehicle
    Ts = 0.1
    if controller == "rhsc":
        s = rhsc_settings or RHSCSettings()
        from dataclasses import replace

        s = replace(s, torque_limit_nm=scenario.torque_limit_nm)
        ctrl = RHSC(model, path, s)
        Ts = s.Ts_s
    elif controller == "alos":
        ctrl = ALOS(model, path, torque_limit_nm=scenario.torque_limit_nm)
        Ts = ctrl.Ts_s
    else:
        raise HippolocError(f"--controller {controller!r}: expected rhsc or alos")
    aux = SurgeRollLaws(model, path.speed_m_s)
    sim = VehicleSimulator(vehicle, start_state(path))
    per = max(int(round(Ts / dt_s)), 1)
    if max_time_s is None:
        max_time_s = 2 * path.length_m / path.speed_m_s + 20.0
    n_max = int(max_time_s / dt_s)
    ts, xs, ms, us, sats = [], [], [], [], []
    torques = np.zeros(2)
    meas = sim.x[0, POS].copy()
    noisy = scenario.position_noise_m > 0
    filt = (DeadReckoningFilter(meas, scenario.position_noise_m)
            if noisy and scenario.position_filter and localization is None else None)
    loc = None
    if localization is not None:
        from .localization_loop import SimulatedLocalization

        if tank is None:
            raise HippolocError(f"--localization {localization}: needs the tank's beacons (the path's "
                                "[domain] tank, or --tank)")
        loc = SimulatedLocalization(tank, localization, rng, start_s=-LOCALIZATION_WARM_UP_S)
        p0 = sim.x[0, POS].copy()
        loc.warm_up(lambda t: p0, dt_s)
    wall0 = time.perf_counter()
    for k in range(n_max + 1):
        x = sim.x[0]
        ended = path.finished(x[POS], path.next_segment(x[POS], ctrl.segment))
        if ended or k == n_max:
            ts.append(sim.t), xs.append(x.copy()), ms.append(meas), us.append(us[-1] if us else np.zeros(4))
            sats.append(False)
            break
        est = loc.step(sim.t, x[POS]) if loc is not None else None
        if k % per == 0:
            if loc is not None:
                meas = est.x + est.v * (sim.t - est.t_s)
            else:
                fix = x[POS] + scenario.position_noise_m * rng.standard_normal(3)
                meas = fix if filt is None else filt.step(fix, Ts, quat_to_rot(x[QUAT]) @ x[VEL])
            xm = x.copy()
            xm[POS] = meas
            torques = ctrl.control(xm)
        u1, u2 = aux(x)
        u = np.array([float(u1), float(u2), *(torques + (aux.rate_damping(x) if controller == "rhsc" else 0.0))])
        ts.append(sim.t)
        xs.append(x.copy())
        ms.append(meas)
        us.append(u)
        sim.step(u, dt_s)
        sats.append(bool(sim.saturated[0]))
    wall = time.perf_counter() - wall0
    res = RunResult(np.array(ts), np.array(xs), np.array(ms), np.array(us), np.array(sats))
    res.summary = path_summary(path, res, wall, getattr(ctrl, "solve_times_s", ()))
    res.summary["reached_end"] = bool(ended)
    res.summary.update(controller=controller, scenario=scenario.name, seed=seed,
                       localization=localization or ("noise" if noisy else "ideal"))
    return res


@dataclass(frozen=True)
class Sensing:
    """Where the controller's position comes from: ``ideal`` (the true state),
    ``noise:SIGMA`` (white fixes of SIGMA m per axis at ``fix_rate_hz``, fused with the
    vehicle's measured velocity between fixes, position_filter.py), or hippoloc's own
    localization (``em``, ``acoustic``, ``fused``: measurements made online from the true
    position in the tank config's beacons, localization_loop.py), whose position and
    velocity (constant-velocity EKF) the controller then uses."""

    name: str = "ideal"
    sigma_m: float = 0.0
    fix_rate_hz: float = 10.0

    @property
    def localizer(self) -> bool:
        return self.name in ("em", "acoustic", "fused")

    @staticmethod
    def parse(text: str) -> "Sensing":
        if text in ("ideal", "em", "acoustic", "fused"):
            return Sensing(text)
        if text.startswith("noise:"):
            try:
                sigma = float(text.split(":", 1)[1])
            except ValueError:
                sigma = float("nan")
            if not np.isfinite(sigma) or sigma <= 0 or sigma > 10:
                # (1e6 m of noise in a 4 m tank was taken: the run's figures meant nothing)
                raise HippolocError(f"--localization {text!r}: noise:SIGMA needs a SIGMA in m, > 0 and <= 10 "
                                    "(a position fix's noise in a tank or basin)")
            return Sensing(text, sigma)
        raise HippolocError(f"--localization {text!r}: expected ideal, noise:SIGMA, em, acoustic or fused")


def track(traj, vehicle: VehicleParams, sensing: Sensing = Sensing(), seed: int = 0,
          dt_s: float = 0.01, gains=None, tank=None) -> RunResult:
    """Geometric trajectory tracking (trajectory mode) on the in-process simulator, starting
    on the trajectory (the flatness state at t = 0). ``tank``: the tank config whose beacons
    localize the vehicle when ``sensing`` is em/acoustic/fused (default: the example tank)."""
    from .geometric import GeometricController, GeometricGains

    rng = np.random.default_rng(seed)
    localization = None
    if sensing.localizer:
        from ..config import load_tank_config
        from ..config import example_tank_path
        from .localization_loop import SimulatedLocalization

        localization = SimulatedLocalization(tank or load_tank_config(example_tank_path()), sensing.name, rng,
                                             start_s=-LOCALIZATION_WARM_UP_S)
    ctrl = GeometricController(vehicle, gains or GeometricGains())
    sim = VehicleSimulator(vehicle, ctrl.flatness.state(traj, 0.0))
    if localization is not None:
        # periodic references (circle, figure eight) were being flown before t = 0; a sampled
        # one starts where it starts (its spline is held at t < 0)
        localization.warm_up(lambda t: traj.position(t), dt_s)
    n = int(round(traj.duration_s / dt_s))
    per_fix = max(int(round(1.0 / (sensing.fix_rate_hz * dt_s))), 1)
    filt = DeadReckoningFilter(sim.x[0, POS], sensing.sigma_m) if sensing.sigma_m > 0 else None
    ts, xs, ms, us, sats = [], [], [], [], []
    wall0 = time.perf_counter()
    # the reference and its feed-forward for the whole run in one vectorised call
    t_grid = np.arange(n + 1) * dt_s
    (r_ref, phi_ref), (w_ref, _) = traj.derivatives(t_grid), ctrl.flatness.body_rates(traj, t_grid)
    for k in range(n + 1):
        x = sim.x[0]
        vel = quat_to_rot(x[QUAT]) @ x[VEL]
        vel_seen = None
        if localization is not None:
            est = localization.step(sim.t, x[POS])
            if est is None:          # not localized yet: nothing to steer by, stay neutral
                meas, vel_seen = x[POS] * np.nan, None
            else:                    # the latest estimate, brought forward to now
                meas = est.x + est.v * (sim.t - est.t_s)
                vel_seen = est.v
        elif filt is None:
            meas = x[POS]
        elif k % per_fix == 0:
            meas = filt.update(x[POS] + sensing.sigma_m * rng.standard_normal(3))
        else:
            meas = filt.x.copy()
        xm = x.copy()
        xm[POS] = meas
        if np.all(np.isfinite(meas)):
            u = ctrl.command(xm, r_ref[0, k], r_ref[1, k], r_ref[2, k], phi_ref[0, k], w_ref[k], vel_seen)
        else:
            u = np.zeros(4)
        ts.append(sim.t), xs.append(x.copy()), ms.append(meas), us.append(u)
        if k == n:
            sats.append(False)
            break
        sim.step(u, dt_s)
        sats.append(bool(sim.saturated[0]))
        if filt is not None:
            filt.predict(dt_s, vel)
    wall = time.perf_counter() - wall0
    res = RunResult(np.array(ts), np.array(xs), np.array(ms), np.array(us), np.array(sats))
    ref = traj.position(res.t_s)
    err = np.linalg.norm(res.states[:, POS] - ref, axis=1)
    euler = euler_zyx(res.states[:, QUAT])
    sim_s = float(res.t_s[-1])
    res.summary = {
        "position_rms_m": float(np.sqrt(np.mean(err ** 2))),
        "position_max_m": float(err.max()),
        "depth_rms_m": float(np.sqrt(np.mean((res.states[:, 2] - ref[:, 2]) ** 2))),
        "roll_rms_deg": float(np.degrees(np.sqrt(np.mean(euler[:, 0] ** 2)))),
        "duration_s": sim_s,
        "realtime_factor": sim_s / wall if wall > 0 else float("inf"),
        "saturated_fraction": float(np.mean(res.saturated)),
        "localization": sensing.name, "seed": seed,
    }
    return res
