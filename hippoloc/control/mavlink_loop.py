"""Path following with the outer loop in hippoloc and the vehicle on the other end of a
MAVLink link (``hippoloc follow PATH --mavlink URL``): a PX4 or ArduSub, or ``hippoloc
vehicle-sim``, which runs the autopilots' inner loops on the 6-DOF model.

Every Ts the loop reads the autopilot's LOCAL_POSITION_NED and ATTITUDE_QUATERNION, localizes
(``localization``: ``autopilot`` takes the autopilot's position; ``em``/``acoustic``/``fused``
runs hippoloc's own Localizer on measurements made from that position with the tank's beacons,
control/localization_loop.py, and sends its estimates back as VISION_POSITION_ESTIMATE), runs
the path follower on the estimate and sends what the autopilot takes (docs/control.md):

- PX4 (OFFBOARD): SET_ATTITUDE_TARGET: the attitude the follower's plan leads to four steps
  ahead (RHSC: its own prediction; ALOS: its desired pitch and course) and the surge law's
  thrust, normalised by the four thrusters' full thrust. Lost: the torques themselves (PX4's
  attitude loop makes its own), the roll law (PX4 holds roll 0 from the quaternion).
- ArduSub (GUIDED): SET_POSITION_TARGET_LOCAL_NED velocity: the velocity the plan leads to
  at the horizon's end (RHSC) or u_des along the desired pitch and course (ALOS). Lost: the attitude and thrust
  feed-forward; ArduSub's velocity controller decides how to turn.

Failsafes: no estimate for ``lost_after_s`` (default 0.5 s), an estimate sigma above
``max_sigma_m``, an estimate outside the domain box less its margin, or the autopilot gone:
the loop stops following and holds neutral (PX4: a zero-velocity setpoint; ArduSub: a zero
velocity in GUIDED, which otherwise keeps the last one for 3 s, and a centred MANUAL_CONTROL)
at every Ts until the position is back, and says why. The
link's signing, keep-alives and tank-box checks apply as for missions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import HippolocError
from ..vehicle.attitude import quat_to_rot
from ..vehicle.dynamics import STATE_SIZE
from .paths import WaypointPath

# How far along RHSC's plan the setpoint is taken (steps of Ts): the autopilot's own loops lag
# the plan, so a setpoint from further ahead anticipates. Measured on a tank path (90-degree
# corners, 0.3 m/s, vehicle-sim): PX4 attitude at 2 / 4 / 8 steps: cross-track RMS 0.19 / 0.08 /
# 0.08 m; ArduSub velocity at 2 / 4 / 8 steps: 0.30 / 0.09 / 0.04 m.
LEAD_STEPS_PX4 = 4
LEAD_STEPS_ARDUSUB = 8


@dataclass
class LinkRun:
    t_s: list = field(default_factory=list)          # loop time since the start
    true_m: list = field(default_factory=list)       # the autopilot's position
    seen_m: list = field(default_factory=list)       # what the follower used
    holds: list = field(default_factory=list)        # (t_s, reason) of each neutral hold begun
    summary: dict = field(default_factory=dict)


def _state(link) -> tuple[np.ndarray, float] | None:
    """The 13-state from the autopilot's reports and the age of its position (s)."""
    if link.position is None or link.attitude is None or link.velocity is None:
        return None
    t_pos, p = link.position
    _, v_world = link.velocity
    _, q, w = link.attitude
    x = np.zeros(STATE_SIZE)
    x[:3] = p
    x[3:7] = q / np.linalg.norm(q)
    x[7:10] = quat_to_rot(x[3:7]).T @ v_world
    x[10:] = w
    return x, time.monotonic() - t_pos


def run_outer_loop(link, domain_m, step, localization: str = "autopilot", tank=None, seed: int = 0,
                   max_time_s: float = 60.0, lost_after_s: float = 0.5, max_sigma_m: float = 0.5,
                   margin_m: float = 0.1, arm: bool = True, log=print, stop=None, warm=None) -> LinkRun:
    """The loop every outer controller over MAVLink shares: ``warm()`` (the controller's first
    solve), the state requested and received, the localization's first position, the setpoint
    mode, arming; then every Ts the state, the position (the autopilot's or hippoloc's
    localization), the failsafes, and ``step(t, x_seen, x_autopilot)`` to send one setpoint (it
    returns True when the task is done). ``stop()``: a test's or a signal's way to end early.
    However it ends, the vehicle is left neutral (and disarmed if the loop armed it)."""
    from ..config import outside_inner_box
    from ..drivers.mavlink_link import NeutralSetpoints

    px4 = link.autopilot == "px4"
    Ts = 0.1
    loc = None
    if localization != "autopilot":
        from .localization_loop import SimulatedLocalization

        if tank is None:
            raise HippolocError(f"--localization {localization}: needs a tank config (the path's "
                                "domain = a tank, or --tank)")
        loc = SimulatedLocalization(tank, localization, np.random.default_rng(seed))
    run = LinkRun()
    link.set_box(domain_m, margin_m)
    if not px4:
        link.keep_alive(True)
    armed_here = False
    hold_reason = None

    def hold(reason: str, t: float) -> None:
        nonlocal hold_reason
        if hold_reason != reason:
            log(f"neutral hold: {reason}")
            run.holds.append((t, reason))
        hold_reason = reason
        link.hold()

    try:
        # Everything that can fail or take time comes before arming: the controller's first
        # solve (numba compiles on the first call after install), the state the loop reads,
        # the localization's first position, the mode; PX4 gets a neutral setpoint stream all
        # the while, or it refuses OFFBOARD.
        if warm is not None:
            warm()
        with NeutralSetpoints([link] if px4 else []) as neutral:
            link.request_state()
            t_loc0 = time.monotonic()            # the localization's clock
            if loc is not None:
                # localized before it sets off: measurements from the first reports until the
                # Localizer has a position (a TDOA start needs a dozen slots)
                deadline = time.monotonic() + 10.0
                while True:
                    got = _state(link)
                    e = loc.step(time.monotonic() - t_loc0, got[0][:3]) if got is not None else None
                    if e is not None:
                        break
                    if time.monotonic() > deadline:
                        raise HippolocError("no position from hippoloc's localization within 10 s")
                    time.sleep(0.02)
            neutral.ready()
            # the mode before arming: ArduSub refuses GUIDED without a position (a vehicle armed
            # first would be armed for nothing), PX4 OFFBOARD without the stream
            link.set_mode("setpoints")
            if arm:
                link.arm_or_fail()
                armed_here = True
        t0 = next_tick = time.monotonic()
        while True:
            now = time.monotonic()
            t = now - t0
            if t > max_time_s or (stop is not None and stop()):
                break
            got = _state(link)
            est_x, est_sigma = None, None
            if got is not None:
                x, age = got
                if loc is not None and age <= lost_after_s:
                    t_loc = now - t_loc0
                    e = loc.step(t_loc, x[:3])
                    if e is not None and t_loc - e.t_s <= lost_after_s:
                        est_x = e.x + e.v * (t_loc - e.t_s)
                        est_sigma = float(np.sqrt(np.linalg.eigvalsh(e.P).max()))
                        link.send_position(int(time.time() * 1e6), e.x, e.P)
                elif loc is None and age <= lost_after_s:
                    est_x, est_sigma = x[:3], 0.0
            if not link.autopilot_alive:
                hold("the autopilot is silent", t)
            elif est_x is None:
                hold(f"no position for more than {lost_after_s:g} s", t)
            elif est_sigma > max_sigma_m:
                hold(f"position sigma {est_sigma:.2f} m above {max_sigma_m:g} m", t)
            elif outside_inner_box(est_x, domain_m, margin_m):
                hold("the vehicle is outside the domain box less its margin", t)
            else:
                if hold_reason is not None:
                    log("position back: going on")
                hold_reason = None
                xm = x.copy()
                xm[:3] = est_x
                run.t_s.append(t), run.true_m.append(x[:3].copy()), run.seen_m.append(est_x.copy())
                if step(t, xm, x):
                    break
            next_tick += Ts
            time.sleep(max(next_tick - time.monotonic(), 0.0))
    finally:
        try:
            link.hold()
            if armed_here:
                link.arm(False)
        except Exception:  # noqa: BLE001 - the link may be gone; nothing more to do
            pass
    return run


def follow_over_mavlink(path: WaypointPath, model, link, controller: str = "rhsc",
                        localization: str = "autopilot", tank=None, seed: int = 0,
                        max_time_s: float | None = None, log=print, stop=None, **kw) -> LinkRun:
    """Path following (RHSC or ALOS) on a connected ``link`` (its autopilot already known)."""
    from .alos import ALOS
    from .auxiliary import SurgeRollLaws
    from .rhsc import RHSC, RHSCSettings

    px4 = link.autopilot == "px4"
    ctrl = RHSC(model, path, RHSCSettings()) if controller == "rhsc" else ALOS(model, path)
    aux = SurgeRollLaws(model, path.speed_m_s)
    full_thrust = 4 * model.max_thrust_n
    if max_time_s is None:
        max_time_s = 2 * path.length_m / path.speed_m_s + 20.0

    def step(t, xm, x):
        if path.finished(x[:3], path.next_segment(xm[:3], ctrl.segment)):
            return True
        ctrl.control(xm)
        if controller == "rhsc":
            ahead = ctrl.predict(xm, ctrl.plan)[LEAD_STEPS_PX4 if px4 else LEAD_STEPS_ARDUSUB]
            q_cmd, v_cmd = ahead[3:7], quat_to_rot(ahead[3:7]) @ ahead[7:10]
        else:
            q_cmd = ctrl.q_des
            v_cmd = quat_to_rot(q_cmd)[:, 0] * path.speed_m_s
        if px4:
            u1 = float(aux.inputs(xm)[0])
            link.send_attitude_target(q_cmd / np.linalg.norm(q_cmd), float(np.clip(u1 / full_thrust, 0, 1)))
        else:
            link.send_velocity(v_cmd, heading_of(v_cmd, xm))
        return False

    def warm():
        from ..vehicle.dynamics import rest_state

        x = rest_state(np.asarray(path.waypoints_m[0], float))
        (RHSC(model, path, RHSCSettings()) if controller == "rhsc" else ALOS(model, path)).control(x)
        aux.inputs(x)

    run = run_outer_loop(link, path.domain_m, step, localization, tank, seed, max_time_s, log=log,
                         stop=stop, warm=warm, **kw)
    true_m, seen_m = np.array(run.true_m), np.array(run.seen_m)
    if len(true_m):
        e = path.cross_track(true_m)
        below = np.nonzero(e < 0.1)[0]
        after = e[below[0]:] if below.size else e
        run.summary = {"cross_track_rms_m": float(np.sqrt(np.mean(after ** 2))),
                       "cross_track_max_m": float(after.max()),
                       "localization_rms_m": float(np.sqrt(np.mean(np.sum((seen_m - true_m) ** 2, 1)))),
                       "reached_end": bool(path.finished(true_m[-1], path.next_segment(true_m[-1], ctrl.segment))),
                       "duration_s": float(run.t_s[-1]), "holds": len(run.holds),
                       "controller": controller, "autopilot": link.autopilot, "localization": localization}
    return run


def heading_of(v_cmd, x) -> float:
    """The heading for a velocity setpoint to ArduSub: along the commanded horizontal velocity
    (ArduSub holds its heading under a yaw-less velocity, and a HippoCampus cannot strafe);
    below 2 cm/s, where that direction is noise, the vehicle's own heading."""
    from ..vehicle.attitude import euler_zyx

    if np.hypot(v_cmd[0], v_cmd[1]) < 0.02:
        return float(euler_zyx(x[3:7])[2])
    return float(np.arctan2(v_cmd[1], v_cmd[0]))


TRACK_START_S = 2.0      # the track summary counts from here: the vehicle starts at rest
# ArduSub's velocity setpoint: r_dot_des(t + LEAD_S) - K_POSITION (p - r_des(t)). Its velocity
# loop lags a turning velocity; measured on the circle against vehicle-sim (position RMS):
# K 1, no lead 0.23 m; K 2 0.13 m; K 1, lead 0.4 s 0.07 m; K 2, lead 0.4 s 0.044 m.
K_POSITION = 2.0         # 1/s
LEAD_S = 0.4


def track_over_mavlink(traj, model, link, domain_m, localization: str = "autopilot", tank=None,
                       seed: int = 0, log=print, stop=None, **kw) -> LinkRun:
    """Geometric trajectory tracking over the link: PX4 gets the geometric law's attitude
    (body x along the force the trajectory needs, eq. 2.14 with the feedback) and its thrust
    (eq. 2.23) normalised; ArduSub gets the reference velocity plus a position correction. The
    reference time runs with the loop's clock from the start of the run."""
    from .geometric import GeometricController
    from .flatness import attitude_from_force

    px4 = link.autopilot == "px4"
    ctrl = GeometricController(model)
    full_thrust = 4 * model.max_thrust_n
    errors = []

    def step(t, xm, x):
        if t > traj.duration_s:
            return True
        r, phi = traj.derivatives(t)
        if t >= TRACK_START_S:
            errors.append(np.linalg.norm(x[:3] - r[0]))
        if px4:
            vel = quat_to_rot(xm[3:7]) @ xm[7:10]
            e_r = xm[:3] - r[0]
            n = np.linalg.norm(e_r)
            if n > ctrl.gains.max_position_error_m:
                e_r *= ctrl.gains.max_position_error_m / n
            c = (ctrl.model.mass * (-ctrl.gains.k_r * e_r - ctrl.gains.k_v * (vel - r[1]))
                 + ctrl.model.force(r[1], r[2]))
            R_des = attitude_from_force(c, np.asarray(phi[0]))
            u1 = float(c @ quat_to_rot(xm[3:7])[:, 0])
            from ..vehicle.attitude import rot_to_quat

            link.send_attitude_target(rot_to_quat(R_des), float(np.clip(u1 / full_thrust, 0, 1)))
        else:
            ra, _ = traj.derivatives(t + LEAD_S)
            v_cmd = ra[1] - K_POSITION * (xm[:3] - r[0])
            link.send_velocity(v_cmd, heading_of(v_cmd, xm))
        return False

    run = run_outer_loop(link, domain_m, step, localization, tank, seed, traj.duration_s + 1.0,
                         log=log, stop=stop, **kw)
    if errors:
        err = np.array(errors)
        run.summary = {"position_rms_m": float(np.sqrt(np.mean(err ** 2))), "position_max_m": float(err.max()),
                       "counted_from_s": TRACK_START_S, "duration_s": float(run.t_s[-1]) if run.t_s else 0.0,
                       "holds": len(run.holds), "autopilot": link.autopilot, "localization": localization}
    return run
