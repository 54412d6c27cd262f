"""Path following with the outer loop in hippoloc and the vehicle on the other end of a
MAVLink link (``hippoloc follow PATH --mavlink URL``): a PX4 or ArduSub, or ``hippoloc
vehicle-sim``, which runs the autopilots' inner loops on the 6-DOF model.

Every Ts the loop reads the autopilot's LOCAL_POSITION_NED and ATTITUDE_QUATERNION (requested:
neither autopilot streams them fast enough unasked), localizes (``localization``: ``autopilot``
takes the autopilot's position; ``em``/``acoustic``/``fused`` runs hippoloc's own Localizer on
measurements made from the simulator's true position, SIM_STATE, with the tank's beacons,
control/localization_loop.py, and sends its estimates to the autopilot as
VISION_POSITION_ESTIMATE; refused on a vehicle that is not simulated), runs the path follower on
the estimate and sends what the autopilot takes (docs/control.md):

- PX4 (OFFBOARD): SET_ATTITUDE_TARGET: the attitude the follower's plan leads to four steps
  ahead (RHSC: its own prediction; ALOS: its desired pitch and course) and the surge law's
  thrust, normalised by the four thrusters' full thrust. Lost: the torques themselves (PX4's
  attitude loop makes its own), the roll law (PX4 holds roll 0 from the quaternion).
- ArduSub (GUIDED): SET_POSITION_TARGET_LOCAL_NED velocity and yaw: the velocity the plan
  leads to at the horizon's end (RHSC) or u_des along the desired pitch and course (ALOS), and
  the heading along it (ArduSub holds its heading under a yaw-less velocity: a vectored frame
  strafes, a HippoCampus cannot). Lost: the attitude and thrust feed-forward.

Failsafes (run_outer_loop): the autopilot gone holds neutral until it is back; a position lost
for ``lost_after_s`` (default 0.5 s), a sigma above ``max_sigma_m`` or a position outside the
domain box less its margin ends the following, in a hold the autopilot keeps without a
position (ArduSub ALT_HOLD with neutral sticks). Errors in the summary are against the
simulator's truth when the autopilot is simulated (``errors_against`` says which). The link's
signing, keep-alives and tank-box checks apply as for missions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import HippolocError
from ..vehicle.attitude import euler_zyx, quat_to_rot
from ..vehicle.dynamics import STATE_SIZE
from .paths import WaypointPath

# How far along RHSC's plan the setpoint is taken (steps of Ts): the autopilot's own loops lag
# the plan, so a setpoint from further ahead anticipates. Measured on a tank path (90-degree
# corners, 0.3 m/s, vehicle-sim): PX4 attitude at 2 / 4 / 8 steps: cross-track RMS 0.19 / 0.08 /
# 0.08 m; ArduSub velocity at 2 / 4 / 8 steps: 0.30 / 0.09 / 0.04 m.
LEAD_STEPS_PX4 = 4
LEAD_STEPS_ARDUSUB = 8
COURSE_MIN_M_S = 0.05    # below this the course is noise: the vehicle's own attitude stands


def course_state(x: np.ndarray) -> np.ndarray:
    """The state RHSC plans from on an ArduSub: a vectored ArduSub strafes, RHSC's model (a
    HippoCampus) cannot, so a state with the vehicle's own yaw and a sideways body velocity
    is one the model never reaches, and its plan from there turned the wrong way at a corner
    (SITL, tank-loop's second corner: -y commanded for a +y leg, out of the box in 3 s). The
    vehicle is shown to RHSC as it moves: body x along its velocity (pitch from the vertical
    part, no roll), the whole speed as surge, no rotation."""
    from ..vehicle.attitude import quat_from_euler

    v = quat_to_rot(x[3:7]) @ x[7:10]
    speed = float(np.linalg.norm(v))
    if np.hypot(v[0], v[1]) < COURSE_MIN_M_S:
        return x
    xc = x.copy()
    # NED (z down): a positive pitch points the nose up, a climb is a negative vz
    xc[3:7] = quat_from_euler(0.0, float(np.arctan2(-v[2], np.hypot(v[0], v[1]))), float(np.arctan2(v[1], v[0])))
    xc[7:10] = (speed, 0.0, 0.0)
    xc[10:13] = 0.0
    return xc


@dataclass
class LinkRun:
    t_s: list = field(default_factory=list)          # loop time since the start
    true_m: list = field(default_factory=list)       # the truth (SIM_STATE) where there is one, else the autopilot's position
    seen_m: list = field(default_factory=list)       # what the follower used
    holds: list = field(default_factory=list)        # (t_s, reason) of each neutral hold begun
    summary: dict = field(default_factory=dict)
    against: str = "the autopilot's estimate (LOCAL_POSITION_NED)"   # what true_m is
    ended_by: str | None = None                      # the failsafe that ended the run, if one did
    approach_s: float | None = None                  # how long the way to the start took (Approach)
    integrity: dict = field(default_factory=dict)    # live localization: estimates by integrity state
    integrity_reasons: dict = field(default_factory=dict)   # ... and why those not ok were not, by kind


# After a position failsafe the loop holds this long before it ends and disarms. ArduSub first
# brakes for BRAKE_S in GUIDED, on its EKF's dead reckoning, which stays good for seconds after
# the positions stop (ArduSub SITL: the reported position within 5 cm for ~6 s, then drifting;
# drivers/mavlink_vehicle_sim.py), then goes to ALT_HOLD: coasting alone took 5.5 s from
# 0.27 m/s to below 0.05 m/s there, braking first is what meets 3 s.
FAILSAFE_HOLD_S = 5.0
# The brake lasts until the EKF's dead-reckoned horizontal speed is below BRAKE_DONE_M_S, at
# most BRAKE_S. SITL, the position source killed (below 0.05 m/s for good / the farthest
# horizontally): a fixed 1.5 s brake, acoustic 2.1 / 2.1 s, 0.52 / 0.50 m (seeds 2, 3: the
# brake ended at 0.06 m/s, which ALT_HOLD only coasts down); a fixed 3 s brake, acoustic 0.8 /
# 0.8 s, 0.43 / 0.47 m, but EM 3.1 s (0.03 m/s at 1 s, then braking on a worse dead-reckoned
# velocity took it back to 0.05). 3 s is half the ~6 s SITL's dead reckoning stays within 5 cm;
# tests/test_mavlink_loop.py's EKF, good for 3 s then drifting at 0.1 m/s^2, holds it too.
BRAKE_S = 3.0
BRAKE_DONE_M_S = 0.03
# The brake is active: ArduSub's GUIDED velocity loop, given zero, took the last 0.06 m/s off
# only as slowly as drag does (SITL: 0.062 -> 0.052 m/s in 1.2 s, its EKF's velocity tracking
# the truth within 0.02 m/s meanwhile), so the setpoint opposes the EKF's dead-reckoned velocity
# with this gain, at most BRAKE_MAX_M_S. SITL, below 0.05 m/s for good after the loss: gain 0
# 2.8-3.2 s; gain 1 0.9 / 1.8 / 2.5 s (EM seeds 0-2), 1.5 s (acoustic); gain 2 0.9 s on seed 2
# but 4.3 s on seed 4, where it overshot (0.05 m/s at 1 s, 0.11 m/s backwards at 1.5 s).
BRAKE_GAIN = 1.0
BRAKE_MAX_M_S = 0.15
TRUTH = "the simulator's truth (SIM_STATE)"
# A measurement is made from a truth no older than this (SIM_STATE comes at 20 Hz): a sensor
# that stops, stops measuring at once, not lost_after_s later (which doubled the failsafe's
# reaction on SITL: 1.0-1.1 s from the loss)
TRUTH_MAX_AGE_S = 0.2


def _fresh_velocity(link) -> np.ndarray | None:
    """The EKF's velocity as the link last read it, if under 0.5 s old."""
    v = link.velocity
    return np.asarray(v[1], float) if v is not None and time.monotonic() - v[0] < 0.5 else None


def brake_done(link, braked_s: float) -> bool:
    """The brake is over: BRAKE_S passed, or the EKF's fresh horizontal speed is below
    BRAKE_DONE_M_S (nothing left to take off: braking on longer only flies its drift)."""
    if braked_s >= BRAKE_S:
        return True
    v = _fresh_velocity(link)
    return v is not None and float(np.hypot(v[0], v[1])) < BRAKE_DONE_M_S


def brake(link) -> np.ndarray:
    """One brake setpoint for ArduSub in GUIDED: a horizontal velocity against the EKF's own
    (dead-reckoned) velocity, BRAKE_GAIN times it, at most BRAKE_MAX_M_S; zero without a
    fresh velocity. Returns what was sent."""
    v = np.zeros(3)
    seen = _fresh_velocity(link)
    if seen is not None:
        v[:2] = -BRAKE_GAIN * seen[:2]
        n = np.hypot(v[0], v[1])
        if n > BRAKE_MAX_M_S:
            v[:2] *= BRAKE_MAX_M_S / n
    link.send_velocity(v)
    link.send_neutral()
    return v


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


def _truth(link, origin, max_age_s: float):
    """The simulator's true position in the tank frame (SIM_STATE from the tank's geodetic
    origin), or None: no simulator, no origin, or older than ``max_age_s``."""
    if origin is None or link.sim_truth is None or time.monotonic() - link.sim_truth[0] > max_age_s:
        return None
    return origin.from_geodetic(*link.sim_truth[1:4])


def run_outer_loop(link, domain_m, step, localization: str = "autopilot", tank=None, seed: int = 0,
                   max_time_s: float = 60.0, lost_after_s: float = 0.5, max_sigma_m: float = 0.5,
                   margin_m: float = 0.1, arm: bool = True, log=print, stop=None, warm=None,
                   live=None, wait_armed: bool = False, approach=None) -> LinkRun:
    """The loop every outer controller over MAVLink shares (OuterLoop says what it does);
    ``step(t, x_seen, x_autopilot)`` sends one setpoint and returns True when the task is
    done. ``wait_armed``: the arming gate of an unattended start (a boot-time service): the
    loop localizes and sends positions, but arms nothing; it waits for the operator to arm
    the vehicle, then sets the mode and starts, and a disarm ends it. ``approach``: (the
    task's start, the speed to go there at): the vehicle is brought there first (Approach)."""
    return OuterLoop(link, domain_m, step, localization, tank, seed, max_time_s, lost_after_s, max_sigma_m,
                     margin_m, arm and not wait_armed, log, stop, warm, live, wait_armed, approach).run()


class Approach:
    """The way to the task's start from wherever the vehicle is in the tank (at the surface,
    in a corner, drifting), so that no second process is needed to bring it there (a hand-over
    between processes cannot keep an ArduSub armed: it disarms 3 s after the last pilot input,
    FS_PILOT_INPUT, and the process that held it is gone). A straight line from where the
    vehicle is (anywhere in the tank: the box is convex, so the line stays in it) to the
    start, at the task's speed and slower within SLOW_WITHIN_S of it; done within DONE_M.
    While it lasts, the box failsafe judges the tank itself rather than the tank less its
    margin (the vehicle may start outside that). A vehicle within DONE_M of the start at the
    first tick begins its task at once."""

    DONE_M = 0.1
    SLOW_WITHIN_S = 2.0           # v = distance / this, below the task's speed

    def __init__(self, start_m, speed_m_s: float):
        self.start = np.asarray(start_m, float)
        self.speed = float(speed_m_s)
        self.done = False
        self.moved = False             # a setpoint of the way sent (not at the start already)

    def velocity(self, p) -> np.ndarray:
        d = self.start - np.asarray(p, float)[:3]
        dist = float(np.linalg.norm(d))
        if dist < 1e-9:
            return np.zeros(3)
        return d / dist * min(self.speed, dist / self.SLOW_WITHIN_S)

    def arrived(self, p) -> bool:
        return float(np.linalg.norm(self.start - np.asarray(p, float)[:3])) < self.DONE_M


def _simulated_feed(link, localization: str, tank, seed: int):
    """hippoloc's localization at the simulator's true position (``--localization
    em|acoustic|fused``), each estimate sent to the autopilot as hippoloc sends positions;
    None for the autopilot's own position or the live localization."""
    if localization == "autopilot" or localization == "live":
        return None
    from .localization_loop import PositionFeed, SimulatedLocalization

    if tank is None:
        raise HippolocError(f"--localization {localization}: needs a tank config (the path's "
                            "domain = a tank, or --tank)")
    if tank.geodetic is None:
        raise HippolocError(f"--localization {localization} over MAVLink: the measurements are "
                            "made from the simulator's true position (SIM_STATE, latitude and "
                            "longitude), placed by the tank's [geodetic] origin, which this tank "
                            "config lacks", tank.path)
    return PositionFeed(link, SimulatedLocalization(tank, localization, np.random.default_rng(seed)))


class OuterLoop:
    """Before arming: ``warm()`` (the controller's first solve), the simulator's truth if the
    autopilot is simulated (SIM_STATE; simulated localization needs it and is refused without
    it), the first position of hippoloc's localization (sent to the autopilot; with
    ``localization="live"``, ``live(link, truth_of)`` builds it: live_localization.py, its
    inputs real or made from ``truth_of()``, the simulator's true position), the state the
    loop reads (requested, and received), the start inside the box, the setpoint mode (or,
    with ``wait_armed``, the operator's arming, then the mode).

    Then every Ts the state, the position (the autopilot's, or hippoloc's localization), the
    failsafes, and ``step``. ``stop()``: a test's or a signal's way to end early. The position
    source is judged where this process knows it: hippoloc's own estimates, or the positions
    this link has sent; only with neither, the age of the autopilot's report (which a
    dead-reckoning ArduSub keeps fresh). A lost, uncertain or out-of-box position ends the
    following for good: ArduSub brakes (brake(), until brake_done: against its EKF's still good
    dead-reckoned velocity, in GUIDED), then goes to ALT_HOLD with neutral sticks (no position
    needed: ModeAlthold::requires_GPS() is false; it holds depth and puts no horizontal thrust
    in, so the vehicle coasts to rest, where a zero velocity in GUIDED would be flown on the
    drifting dead-reckoned estimate), PX4 gets zero-velocity setpoints; after FAILSAFE_HOLD_S
    the loop ends. However it ends, the vehicle is left neutral (and disarmed if the loop armed
    it)."""

    Ts = 0.1

    def __init__(self, link, domain_m, step, localization, tank, seed, max_time_s, lost_after_s, max_sigma_m,
                 margin_m, arm, log, stop, warm, live, wait_armed, approach=None):
        if localization == "live" and live is None:
            raise HippolocError("localization 'live' needs its inputs (follow --live)")
        self.link, self.domain_m, self.step, self.localization = link, domain_m, step, localization
        self.max_time_s, self.lost_after_s, self.max_sigma_m, self.margin_m = max_time_s, lost_after_s, max_sigma_m, margin_m
        self.arm, self.log, self.stop, self.warm, self.live, self.wait_armed = arm, log, stop, warm, live, wait_armed
        self.px4 = link.autopilot == "px4"
        self.origin = tank.geodetic if tank is not None else None
        self.loc = _simulated_feed(link, localization, tank, seed)
        self.run_ = LinkRun()
        self.has_truth = False
        self.hold_reason = None
        self.failsafe_at, self.braked = None, False
        self.started = False                      # the setpoint mode set: following began
        self.armed_at = None                      # when this loop's arming was accepted
        self.arm_confirmed = False                # ... and its heartbeat since said armed
        self.t_loc0 = time.monotonic()            # the localization's clock
        self.approach = Approach(*approach) if approach is not None else None

    def truth(self, max_age_s: float = TRUTH_MAX_AGE_S):
        return _truth(self.link, self.origin, max_age_s)

    def hold(self, reason: str, t: float) -> None:
        if self.hold_reason != reason:
            self.log(f"neutral hold: {reason}")
            self.run_.holds.append((t, reason))
        self.hold_reason = reason
        self.link.hold()

    def run(self) -> LinkRun:
        from ..ops.priority import Urgent

        # the loop's thread ahead of other work on the machine where the OS allows (threads it
        # starts inherit it; the live view defers itself): ops/priority.py
        with Urgent():
            return self._run()

    def _run(self) -> LinkRun:
        from ..drivers.mavlink_link import NeutralSetpoints

        link = self.link
        link.set_box(self.domain_m, self.margin_m)
        if not self.px4:
            link.keep_alive(True)
        if self.origin is not None:
            # the EKF origin from the tank (ArduPilot fuses no vision position without one; PX4
            # takes it too): the positions, the autopilot's local frame and the truth share it
            # (on the autopilot's own position too: localize --live beside the loop sends the
            # same tank's origin)
            o = self.origin
            link.ekf_origin = (o.latitude_deg, o.longitude_deg, o.altitude_m)
            link.send_ekf_origin(*link.ekf_origin)
        armed_here = False
        try:
            # Everything that can fail or take time comes before arming; PX4 gets a neutral
            # setpoint stream all the while, or it refuses OFFBOARD.
            if self.warm is not None:
                self.warm()
            with NeutralSetpoints([link] if self.px4 else []) as neutral:
                self._localized()
                self._state_and_start()
                neutral.ready()
                if self.wait_armed and not self._operator_armed():
                    return self.run_
                # the mode before arming: ArduSub refuses GUIDED without a position (a vehicle
                # armed first would be armed for nothing), PX4 OFFBOARD without the stream
                link.set_mode("setpoints")
                self.started = True
                if self.arm:
                    # the acknowledgement's word now, the heartbeat's within ARM_CONFIRM_S
                    # (_armed_problem): waiting here for ArduSub's 1 Hz heartbeat left the
                    # autopilot without positions for up to a second as the task began
                    link.arm_or_fail(confirm=False)
                    armed_here = True
                    self.armed_at = time.monotonic()
            self._ticks()
        finally:
            try:
                link.hold() if self.px4 or self.run_.ended_by is None else link.send_neutral()
                if armed_here:
                    link.arm(False)
                elif self.started and not self.px4 and link.armed:
                    # the operator's vehicle stays armed, and this process's positions end with
                    # it: a hold that needs none (GUIDED would fly a drifting dead reckoning)
                    self.log(f"the operator's vehicle left armed in {link.safe_hold()} with neutral sticks")
            except Exception:  # noqa: BLE001 - the link may be gone; nothing more to do
                pass
            if self.live is not None and self.loc is not None:
                self.loc.stop()                  # the live inputs and their thread
                self.run_.integrity = dict(getattr(self.loc, "states", {}))
                self.run_.integrity_reasons = dict(getattr(self.loc, "reasons", {}))
        return self.run_

    def _localized(self) -> None:
        """The truth where the autopilot is simulated; hippoloc's localization built and as
        sure as the failsafe needs (its positions go to the autopilot, whose EKF has none
        before them), or the position source the failsafe will judge."""
        link = self.link
        self.has_truth = self.origin is not None and link.request_truth()
        if self.has_truth:
            self.run_.against = TRUTH
        if self.live is not None:
            self.loc = self.live(link, self.truth if self.has_truth else None).start()
        elif not self.has_truth and self.loc is not None:
            raise HippolocError(f"--localization {self.localization}: simulated measurements need a "
                                f"simulated vehicle (its true position, SIM_STATE), and the "
                                f"autopilot on {link.url} sends none; on a real vehicle run the "
                                "real localization (hippoloc localize --live --mavlink)")
        self.t_loc0 = time.monotonic()
        if self.loc is not None:
            # localized before it sets off (a TDOA start needs a dozen slots)
            deadline = time.monotonic() + 10.0
            while True:
                got_loc = self._loc_step()
                if got_loc is not None and got_loc[1] <= self.max_sigma_m:
                    return
                if time.monotonic() > deadline:
                    raise HippolocError("no position from hippoloc's localization within 10 s" if got_loc is None
                                        else f"hippoloc's localization still at sigma {got_loc[1]:.2f} m "
                                             f"after 10 s (the failsafe's limit: {self.max_sigma_m:g} m)")
                time.sleep(0.02)
        elif link.last_position_sent is None:
            # another client's positions, forwarded by the autopilot (MavlinkLink.position_source)
            source = link.wait_position_source(2.0, math.inf)
            if source is not None:
                self.log(f"the failsafe judges the position source the autopilot forwards "
                         f"({source[1]} from system {source[2]})")
            else:
                self.log("the failsafe judges the autopilot's own position: an autopilot that dead-reckons "
                         "keeps it fresh after its positions stop (run hippoloc's localization in this "
                         "process to judge the source itself)")

    def _loc_step(self):
        return self.loc.step(time.monotonic() - self.t_loc0, self.truth())

    def _state_and_start(self) -> None:
        """The state the loop reads (the localization kept going while it comes), and a
        start inside the box."""
        link = self.link
        deadline = time.monotonic() + 5.0
        while True:
            try:
                link.request_state(timeout_s=min(5.0, max(deadline - time.monotonic(), 0.5)))
                break
            except HippolocError:
                if self.loc is None or time.monotonic() > deadline:
                    raise
                self._loc_step()
        start = self.truth(1.0) if self.has_truth else link.position[1]
        from ..config import outside_inner_box

        ap = self.approach
        if ap is not None:
            # anywhere in the tank: the approach brings it to the start, and the task begins
            # there. Inside the box too: a vehicle found inside it here may not be by the first
            # tick (on ArduSub SITL, an ArduSub disarmed by its pilot-input failsafe after
            # `command` floated from 0.54 m up through the 0.3 m margin while follow armed it,
            # and the box failsafe ended the run before a setpoint went out); a vehicle at its
            # start is done at the first tick
            why = outside_inner_box(start, self.domain_m, 0.0)
            if why:
                raise HippolocError(f"not starting: the vehicle at {why.replace(' less its margin', '')}")
            if ap.arrived(start):
                return
            self.log(f"approaching the start {ap.start.round(2).tolist()} m from "
                     f"{np.asarray(start, float).round(2).tolist()} m at {ap.speed:g} m/s")
            # the task's time budget grows by twice the way's time and the slowing at its end
            self.max_time_s += 2 * float(np.linalg.norm(ap.start - np.asarray(start, float)[:3])) / ap.speed \
                + 2 * ap.SLOW_WITHIN_S + 10.0
            return
        why = outside_inner_box(start, self.domain_m, self.margin_m)
        if why:
            raise HippolocError(f"not starting: the vehicle at {why}; bring it inside "
                                "(dive it, or move it) first")

    def _operator_armed(self) -> bool:
        """The arming gate: positions keep going to the autopilot (and PX4's neutral stream
        with them) until the operator arms the vehicle. False when stopped first."""
        self.log("waiting for the operator to arm the vehicle (the loop arms nothing itself)")
        while not self.link.armed:
            if self.stop is not None and self.stop():
                self.log("stopped before the vehicle was armed")
                return False
            if self.loc is not None:
                self._loc_step()
            time.sleep(0.05)
        self.log("armed by the operator: starting")
        return True

    def _ticks(self) -> None:
        t0 = next_tick = time.monotonic()
        while True:
            t = time.monotonic() - t0
            if t > self.max_time_s or (self.stop is not None and self.stop()):
                return
            if self.failsafe_at is not None:
                if t - self.failsafe_at > FAILSAFE_HOLD_S:
                    return
                self._failsafe_tick(t)
            elif self._tick(t):
                return
            next_tick += self.Ts
            time.sleep(max(next_tick - time.monotonic(), 0.0))

    def _margin_now(self) -> float:
        """The box's margin the failsafe judges by: none on the way to the start."""
        return 0.0 if self.approach is not None and not self.approach.done else self.margin_m

    def _approach_step(self, t: float, p, x) -> None:
        """One setpoint on the way, or the way done (nothing sent)."""
        ap = self.approach
        if ap.arrived(p):
            if ap.moved:
                self.log(f"at the start after {t:.1f} s: the task begins")
            ap.done, self.run_.approach_s = True, (t if ap.moved else 0.0)
            return
        ap.moved = True
        v = ap.velocity(p)
        if self.px4:
            self.link.send_velocity(v)
        else:
            # a HippoCampus pushes along its nose: the heading of the way, the speed slowed
            # while it turns (turning_speed), a vertical way at the heading it has
            yaw = heading_of(v, x)
            self.link.send_velocity(turning_speed(v, yaw, x), yaw)

    def _failsafe_tick(self, t: float) -> None:
        link = self.link
        if self.px4:
            link.hold()
        elif not self.braked and not brake_done(link, t - self.failsafe_at):
            brake(link)                  # against the dead-reckoned velocity, in GUIDED
        else:
            if not self.braked:
                self.log(f"braked for {t - self.failsafe_at:.1f} s: holding in {link.safe_hold()} with neutral sticks")
                self.braked = True
            link.send_neutral()

    def _position(self, now: float, got, truth):
        """The position the follower acts on: (position, its largest sigma, its age), or Nones."""
        link = self.link
        if self.loc is not None:
            got_loc = self.loc.step(now - self.t_loc0, truth)
            return got_loc if got_loc is not None else (None, None, None)
        if got is None:
            return None, None, None
        est_x, est_sigma, age = got[0][:3], 0.0, got[1]
        if link.last_position_sent is not None:       # positions this process sends
            t_sent, P = link.last_position_sent
            age = now - t_sent
            est_sigma = float(np.sqrt(max(np.linalg.eigvalsh(P).max(), 0.0))) if np.all(np.isfinite(P)) else np.inf
        elif link.position_source is not None:        # another client's, forwarded
            age = max(age, now - link.position_source[0])
        return est_x, est_sigma, age

    def _armed_problem(self, now: float) -> str | None:
        """The vehicle this loop armed is not armed by its heartbeat: not within ARM_CONFIRM_S
        of the accepted arming (an acknowledgement is not the state, issue 32), or no longer
        (an autopilot's own failsafe disarmed it)."""
        from ..drivers.mavlink_link import ARM_CONFIRM_S

        if self.armed_at is None or not self.link.autopilot_alive:
            return None
        if self.link.armed:
            self.arm_confirmed = True
            return None
        if self.arm_confirmed:
            return "the vehicle disarmed (by its own failsafe or checks)"
        if now - self.armed_at > ARM_CONFIRM_S:
            return f"arming accepted, but the heartbeat did not say armed within {ARM_CONFIRM_S:g} s"
        return None

    def _tick(self, t: float) -> bool:
        """One tick of following: the failsafes, or one step. True when the task is done or
        the operator disarmed."""
        from ..config import outside_inner_box

        link, run = self.link, self.run_
        now = time.monotonic()
        got = _state(link)
        truth = self.truth() if self.has_truth else None
        est_x, est_sigma, age = self._position(now, got, truth)
        reason = None
        if self.wait_armed and not link.armed and link.autopilot_alive:
            self.log("disarmed by the operator: following ended")
            run.ended_by = "disarmed by the operator"
            return True
        problem = self._armed_problem(now)
        if problem is not None:
            self.log(f"{problem}: following ended")
            run.ended_by = problem
            return True
        if not link.autopilot_alive:
            self.hold("the autopilot is silent", t)
            reason = "silent"
        elif est_x is None or age > self.lost_after_s:
            reason = f"no position for more than {self.lost_after_s:g} s"
        elif est_sigma > self.max_sigma_m:
            reason = f"position sigma {est_sigma:.2f} m above {self.max_sigma_m:g} m"
        elif outside_inner_box(est_x, self.domain_m, margin := self._margin_now()):
            reason = ("the vehicle is outside the domain box less its margin" if margin
                      else "the vehicle left the tank on its way to the start")
        elif got is None:
            self.hold("no state from the autopilot", t)
            reason = "silent"
        if reason is None:
            if self.hold_reason is not None:
                self.log("autopilot back: going on")
            self.hold_reason = None
            x = got[0]
            xm = x.copy()
            xm[:3] = est_x
            if truth is not None or not self.has_truth:    # a sample is scored against one thing only
                run.t_s.append(t), run.seen_m.append(est_x.copy())
                run.true_m.append((truth if truth is not None else x[:3]).copy())
            if self.approach is not None and not self.approach.done:
                self._approach_step(t, est_x, x)
                if not self.approach.done:
                    return False         # arrived: the task's first step in this tick
            return bool(self.step(t, xm, x))
        if reason != "silent":
            # a position failsafe: no more following; a brake, then a hold the autopilot
            # keeps without a position
            self.log(f"failsafe: {reason}: following ended, braking")
            link.hold()
            run.holds.append((t, reason))
            run.ended_by = reason
            self.failsafe_at = t
        return False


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
        if path.finished(xm[:3], path.next_segment(xm[:3], ctrl.segment)):   # as the follower knows it
            return True
        if not px4:
            xm = course_state(xm)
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
            # the heading of the plan (RHSC: its predicted attitude there; ALOS: its desired
            # course): a HippoCampus points where it is going to push
            yaw_cmd = float(euler_zyx(q_cmd / np.linalg.norm(q_cmd))[2])
            link.send_velocity(turning_speed(v_cmd, yaw_cmd, x), yaw_cmd)
        return False

    def warm():
        from ..vehicle.dynamics import rest_state

        x = rest_state(np.asarray(path.waypoints_m[0], float))
        (RHSC(model, path, RHSCSettings()) if controller == "rhsc" else ALOS(model, path)).control(x)
        aux.inputs(x)

    run = run_outer_loop(link, path.domain_m, step, localization, tank, seed, max_time_s, log=log,
                         stop=stop, warm=warm, approach=(path.start, path.speed_m_s), **kw)
    true_m, seen_m = np.array(run.true_m), np.array(run.seen_m)
    if len(true_m):
        e = path.cross_track(true_m)
        below = np.nonzero(e < 0.1)[0]
        after = e[below[0]:] if below.size else e
        run.summary = {"cross_track_rms_m": float(np.sqrt(np.mean(after ** 2))),
                       "cross_track_max_m": float(after.max()),
                       # against the truth only: against the autopilot's own position it says nothing
                       "localization_rms_m": (float(np.sqrt(np.mean(np.sum((seen_m - true_m) ** 2, 1))))
                                              if run.against == TRUTH else None),
                       "reached_end": bool(path.finished(true_m[-1], path.next_segment(true_m[-1], ctrl.segment))),
                       # how far the truth was short of the end when the loop stopped (the
                       # follower ends on its estimate: short by up to the localization's error)
                       "end_shortfall_m": float(max(0.0, path.segment(path.segments - 1)[2]
                                                    - path.along(true_m[-1], path.segments - 1))),
                       "duration_s": float(run.t_s[-1]), "holds": len(run.holds),
                       "controller": controller, "autopilot": link.autopilot, "localization": localization,
                       "errors_against": run.against, "ended_by": run.ended_by or "done",
                       # the way from where the vehicle was to the path's start (0: it was there)
                       "approach_s": run.approach_s, **integrity_summary(run)}
    else:
        run.summary = _empty_summary(run, link, localization, controller=controller)
    return run


def integrity_summary(run) -> dict:
    """A live localization's estimates by integrity state and the share "ok" (empty for the
    autopilot's or a simulated position): how far the run's positions could be trusted, in the
    summary beside the errors (fused live on ArduSub SITL: 23-39 % ok while its error was
    1.5-1.8 cm, the separation check's static fix lagging a vehicle at 0.3 m/s; issue 30)."""
    from ..localization.replay import MAX_DEGRADED

    states = run.integrity
    total = sum(states.values())
    if not total:
        return {}
    ok = states.get("ok", 0) / total
    out = {"estimates_by_integrity": dict(states), "estimates_ok_share": ok,
           # as replay's verdict: held while at most MAX_DEGRADED of the estimates were not ok
           "integrity": "held" if 1 - ok <= MAX_DEGRADED else "not held"}
    reasons = run.integrity_reasons
    if reasons:
        out["integrity_reasons"] = dict(sorted(reasons.items(), key=lambda kv: -kv[1]))
    return out


def _empty_summary(run, link, localization, **more) -> dict:
    """The summary of a run that never scored a sample (a failsafe before the first one):
    how it ended, never ``{}``."""
    return {"samples": 0, "holds": len(run.holds), **more, "autopilot": link.autopilot,
            "localization": localization, "errors_against": run.against, "ended_by": run.ended_by or "done",
            **integrity_summary(run)}


# ArduSub turns its heading at 60 deg/s (AUTO_YAW_SLEW_RATE) and a HippoCampus pushes only
# along its nose: at a 90-degree corner it goes on along the old leg for the 1.5 s the turn
# takes. The velocity setpoint is slowed by the cosine of the heading still to turn, down to
# this fraction. vehicle-sim's ArduSub, tank-loop, RHSC, live localization, seeds 1-3
# (cross-track RMS): unslowed EM out of the box on all three, acoustic 0.106-0.122 m; floor 0.5
# EM 0.045 / 0.098 / 0.096, acoustic 0.075 / 0.076 m; floor 0.3 EM 0.085 / 0.054 / 0.054,
# acoustic 0.050 / 0.083 / 0.058 m.
TURN_SPEED_MIN = 0.3


def turning_speed(v_cmd, yaw_cmd: float, x) -> np.ndarray:
    """ArduSub's velocity setpoint with its horizontal part slowed while the vehicle's heading
    (its state ``x``) lags the heading ``yaw_cmd`` sent with it: times cos(the lag), at least
    TURN_SPEED_MIN. The vertical part is left as it is (the depth changes of a path are slow)."""
    err = (yaw_cmd - float(euler_zyx(x[3:7])[2]) + np.pi) % (2 * np.pi) - np.pi
    v = np.array(v_cmd, float)
    v[:2] *= max(np.cos(err), TURN_SPEED_MIN)
    return v


def heading_of(v_cmd, x) -> float:
    """The heading for a velocity setpoint to ArduSub: along the commanded horizontal velocity
    (ArduSub holds its heading under a yaw-less velocity, and a HippoCampus cannot strafe);
    below 2 cm/s, where that direction is noise, the vehicle's own heading."""
    from ..vehicle.attitude import euler_zyx

    if np.hypot(v_cmd[0], v_cmd[1]) < 0.02:
        return float(euler_zyx(x[3:7])[2])
    return float(np.arctan2(v_cmd[1], v_cmd[0]))


TRACK_START_S = 2.0      # the track summary counts from here: the vehicle starts at rest
# ArduSub turns to the reference's first course before the reference starts: a HippoCampus
# pushes only along its nose, and turning at 60 deg/s while the circle's reference left at
# 0.63 m/s put it 1.2 m behind (vehicle-sim, live acoustic: 0.54 m position RMS, caught up
# only after 9 s). Aligned within ALIGN_TOLERANCE_RAD, or the reference starts anyway after
# ALIGN_MAX_S.
ALIGN_TOLERANCE_RAD = np.radians(10.0)
ALIGN_MAX_S = 5.0


def align_heading(link, traj, x, t: float) -> bool:
    """One tick of turning on the spot to the reference's first course (ArduSub: the heading,
    and a velocity that holds the vehicle at the reference's start, K_POSITION times the
    offset, at most CORRECTION_MAX_M_S: a zero velocity alone let ArduSub SITL drift 0.26 m out
    of the circle while it turned). True once aligned (or ALIGN_MAX_S passed)."""
    r, _ = traj.derivatives(min(0.5, traj.duration_s))
    r0 = traj.position(0.0)
    d = r[0] - r0                          # where the reference goes first
    course = float(np.arctan2(d[1], d[0])) if np.hypot(d[0], d[1]) > 1e-6 else float(euler_zyx(x[3:7])[2])
    err = (course - float(euler_zyx(x[3:7])[2]) + np.pi) % (2 * np.pi) - np.pi
    if abs(err) < ALIGN_TOLERANCE_RAD or t > ALIGN_MAX_S:
        return True
    link.send_velocity(bounded_correction(x[:3], r0), course)
    return False


# ArduSub's velocity setpoint: r_dot_des(t + LEAD_S) - K_POSITION (p - r_des(t)). Its velocity
# loop lags a turning velocity; measured on the circle against vehicle-sim (position RMS):
# K 1, no lead 0.23 m; K 2 0.13 m; K 1, lead 0.4 s 0.07 m; K 2, lead 0.4 s 0.044 m.
K_POSITION = 3.0         # 1/s
LEAD_S = 0.4
# ... and the correction at most this: a vehicle behind its reference (ArduSub turning from its
# start heading at 60 deg/s while the circle's reference leaves at 0.63 m/s) was sent K times
# its lag, 3.5 m/s in 2 s, reached 1.2 m/s and left the tank (vehicle-sim, live EM and acoustic).
# The alignment now keeps that start from happening, and on ArduSub SITL (vectored) the
# velocity loop reaches about 0.67 of a turning setpoint: with a bound of 0.3 m/s the vehicle
# made 0.55 m/s of the circle's 0.63 and never caught up (horizontal RMS 0.194 m, acoustic);
# with 1.0 m/s, 0.62 m/s and 0.136 m (K 5/s: 0.116 m, one run each, not adopted: screened).
# The lag that was left is the integral's (PathFrameIntegral): 0.063-0.070 m on two revolutions.
CORRECTION_MAX_M_S = 1.0


def bounded_correction(p, r) -> np.ndarray:
    """ArduSub's position correction toward the reference ``r``: K_POSITION times the offset,
    at most CORRECTION_MAX_M_S."""
    c = -K_POSITION * (np.asarray(p, float)[:3] - np.asarray(r, float)[:3])
    n = np.linalg.norm(c)
    return c * (CORRECTION_MAX_M_S / n) if n > CORRECTION_MAX_M_S else c


class PathFrameIntegral:
    """ArduSub's integral action on the tracking error, in the reference's own frame (along its
    velocity, across it horizontally, and down). ArduSub SITL's velocity loop delivers about
    0.67 of a turning velocity setpoint, so the proportional correction alone leaves a steady
    lag: on `track circle` (0.63 m/s) 0.136-0.139 m horizontal RMS on two revolutions as on one,
    cross-track only 0.045, the rest along the track. A constant lag along a circle is a vector
    turning with the reference, whose integral in the tank frame averages to nothing: it is
    integrated along and across the path instead, and commanded along and across the path as
    it is now. Gain KI = K_POSITION^2 / 4, the critically damped PI of a velocity-controlled
    point (s^2 + K s + KI); each component's share at most CORRECTION_MAX_M_S. The sum starts
    once the proportional loop has settled, 4 / K_POSITION after the reference starts: the
    start from rest behind a reference at full speed is a transient, not the steady error the
    integral is for, and summed it carried vehicle-sim's ArduSub (whose velocity loop has no
    such deficit) past its reference (0.75 revolutions: 0.11-0.18 m against 0.095-0.097 m
    without the integral)."""

    def __init__(self):
        self.ki = K_POSITION ** 2 / 4.0
        self.after_s = 4.0 / K_POSITION
        self.sum = np.zeros(3)            # along, across, down (m s)
        self._t = None

    @staticmethod
    def _frame(v_ref) -> np.ndarray | None:
        h = np.asarray(v_ref, float)[:2]
        n = float(np.hypot(h[0], h[1]))
        if n < 1e-6:
            return None
        a = np.array([h[0] / n, h[1] / n, 0.0])
        return np.stack([a, np.array([-a[1], a[0], 0.0]), np.array([0.0, 0.0, 1.0])])

    def correction(self, t: float, p, r, v_ref) -> np.ndarray:
        """The integral's velocity at time t, for the position p, the reference r and its
        velocity v_ref; a reference at rest leaves the sum as it is and adds nothing."""
        dt = 0.0 if self._t is None or t < self.after_s else max(t - max(self._t, self.after_s), 0.0)
        self._t = t
        F = self._frame(v_ref)
        if F is None:
            return np.zeros(3)
        self.sum += F @ (np.asarray(p, float)[:3] - np.asarray(r, float)[:3]) * dt
        limit = CORRECTION_MAX_M_S / self.ki
        self.sum = np.clip(self.sum, -limit, limit)
        return -self.ki * (F.T @ self.sum)


def track_over_mavlink(traj, model, link, domain_m, localization: str = "autopilot", tank=None,
                       seed: int = 0, log=print, stop=None, **kw) -> LinkRun:
    """Geometric trajectory tracking over the link: PX4 gets the geometric law's attitude
    (body x along the force the trajectory needs, eq. 2.14 with the feedback) and its thrust
    (eq. 2.23) normalised; ArduSub gets the reference velocity plus a position correction. The
    reference time runs with the loop's clock from the start of the run; on ArduSub from when
    the vehicle has turned to the reference's first course (align_heading)."""
    from .geometric import GeometricController
    from .flatness import attitude_from_force

    px4 = link.autopilot == "px4"
    ctrl = GeometricController(model)
    full_thrust = 4 * model.max_thrust_n
    # the reference's time 0 on the loop's clock: the first step (after the way to the start,
    # if there was one), on ArduSub once aligned
    clock = {"t0": None}
    integral = PathFrameIntegral()

    def step(t_loop, xm, x):
        if clock["t0"] is None:
            if not px4 and not align_heading(link, traj, xm, t_loop):
                return False
            clock["t0"] = t_loop
        t = t_loop - clock["t0"]
        if t > traj.duration_s:
            return True
        r, phi = traj.derivatives(t)
        # the force the trajectory needs, with the feedback (eq. 2.14): PX4's attitude, and
        # ArduSub's heading (a HippoCampus turns to push; on a circle the push leads the velocity)
        vel = quat_to_rot(xm[3:7]) @ xm[7:10]
        e_r = xm[:3] - r[0]
        n = np.linalg.norm(e_r)
        if n > ctrl.gains.max_position_error_m:
            e_r *= ctrl.gains.max_position_error_m / n
        c = (ctrl.model.mass * (-ctrl.gains.k_r * e_r - ctrl.gains.k_v * (vel - r[1]))
             + ctrl.model.force(r[1], r[2]))
        if px4:
            R_des = attitude_from_force(c, np.asarray(phi[0]))
            u1 = float(c @ quat_to_rot(xm[3:7])[:, 0])
            from ..vehicle.attitude import rot_to_quat

            link.send_attitude_target(rot_to_quat(R_des), float(np.clip(u1 / full_thrust, 0, 1)))
        else:
            ra, _ = traj.derivatives(t + LEAD_S)
            v_cmd = ra[1] + bounded_correction(xm[:3], r[0]) + integral.correction(t, xm[:3], r[0], r[1])
            yaw_cmd = float(np.arctan2(c[1], c[0])) if np.hypot(c[0], c[1]) > 1e-6 else heading_of(v_cmd, xm)
            link.send_velocity(turning_speed(v_cmd, yaw_cmd, xm), yaw_cmd)
        return False

    # the way to the start (Approach) at the reference's mean speed, within 0.1-0.3 m/s
    ts = np.linspace(0.0, traj.duration_s, 200)
    curve = np.array([traj.position(t) for t in ts])
    speed = float(np.clip(np.sum(np.linalg.norm(np.diff(curve, axis=0), axis=1)) / max(traj.duration_s, 1e-9), 0.1, 0.3))
    run = run_outer_loop(link, domain_m, step, localization, tank, seed,
                         traj.duration_s + 1.0 + (0.0 if px4 else ALIGN_MAX_S), log=log, stop=stop,
                         approach=(traj.position(0.0), speed), **kw)
    # the errors of the recorded positions (the truth where the autopilot is simulated, run.against),
    # not of the autopilot's own report, which the step sees; on the reference's clock
    if clock["t0"] is None:
        clock["t0"] = math.inf            # never aligned: nothing to score
    t_s = np.array(run.t_s) - clock["t0"]
    counted = t_s >= TRACK_START_S
    if counted.any():
        ref = np.array([traj.derivatives(t)[0][0] for t in t_s[counted]])
        d = np.array(run.true_m)[counted] - ref
        err, horiz = np.linalg.norm(d, axis=1), np.hypot(d[:, 0], d[:, 1])
        # the distance to the reference's curve, wherever along it (the along-track lag left out)
        curve = np.array([traj.position(t) for t in np.arange(0.0, traj.duration_s, 0.02)])
        cross = np.array([np.min(np.linalg.norm(curve - p, axis=1)) for p in np.array(run.true_m)[counted]])
        run.summary = {"position_rms_m": float(np.sqrt(np.mean(err ** 2))), "position_max_m": float(err.max()),
                       "horizontal_rms_m": float(np.sqrt(np.mean(horiz ** 2))),
                       "cross_track_rms_m": float(np.sqrt(np.mean(cross ** 2))),
                       "counted_from_s": TRACK_START_S, "duration_s": float(t_s[-1]),
                       "aligned_after_s": float(clock["t0"] - (run.approach_s or 0.0)),
                       "approach_s": run.approach_s,
                       "holds": len(run.holds), "autopilot": link.autopilot, "localization": localization,
                       "errors_against": run.against, "ended_by": run.ended_by or "done", **integrity_summary(run)}
    else:
        run.summary = _empty_summary(run, link, localization)
    return run
