"""Scripted missions (``hippoloc command``): a TOML file of steps (docs/mission.md) run over the
MAVLink link: arm, go through waypoints, hold, surface, disarm.

The vehicle's progress is read from the autopilot's LOCAL_POSITION_NED, which comes from its
own estimator fed by ``hippoloc localize --mavlink`` (or, in rehearsal, from vehicle-sim).
ArduSub gets each waypoint once (it restarts its trajectory on every repeat) and a neutral
MANUAL_CONTROL at 2 Hz (its pilot-input failsafe); PX4 gets the current setpoint streamed at
5 Hz (OFFBOARD needs > 2 Hz, and 1 s of it before the mode is entered). While the autopilot's
heartbeat is lost the mission pauses, sends nothing but our heartbeat, and carries on when it
returns. Whatever ends the mission (the last step, a failed step, Ctrl-C or SIGTERM), the
vehicle is left with a neutral command, then disarmed if the mission says so.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..tomlcheck import TableReader, load_toml

FORMAT_VERSION = 1
ACTIONS = ("arm", "disarm", "mode", "goto", "hold", "surface")


@dataclass(frozen=True)
class Step:
    action: str
    position_m: tuple[float, float, float] | None = None   # goto
    tolerance_m: float = 0.1                                # goto, surface: arrived within this
    timeout_s: float = 60.0                                 # goto, surface: fail after this long
    duration_s: float = 0.0                                 # hold
    mode: str | None = None                                 # mode

    def describe(self) -> str:
        if self.action == "goto":
            return f"goto {list(self.position_m)} m (within {self.tolerance_m:g} m, {self.timeout_s:g} s)"
        if self.action == "hold":
            return f"hold {self.duration_s:g} s"
        if self.action == "mode":
            return f"mode {self.mode}"
        return self.action


@dataclass(frozen=True)
class Mission:
    path: Path
    tank_size_m: tuple[float, float, float]
    margin_m: float
    disarm_on_exit: bool
    lost_timeout_s: float
    steps: tuple[Step, ...]


MAX_STEP_S = 12 * 3600.0


def load_mission(path: str | Path) -> Mission:
    """Read and check a mission file; every waypoint must lie in the tank box less the margin."""
    from ..config import load_tank_config, outside_inner_box

    path = Path(path)
    top = TableReader(load_toml(path, "mission"), path)
    top.check_version(FORMAT_VERSION)
    size = load_tank_config(top.existing_path("tank")).tank.size_m
    margin = top.get("margin_m", "float", 0.1)
    if not 0 <= margin < min(size) / 2:
        raise top.error("margin_m", f"expected 0 to half the smallest tank side ({min(size) / 2:g} m)")
    # a tank mission: a waypoint is reached within metres, a step lasts minutes, a hold hours
    # at most; a day of anything is a typo (and would keep the vehicle armed for it)
    tol = top.number("tolerance_m", 0.0, max(size), 0.1, "m", lo_open=True)
    timeout = top.number("timeout_s", 0.0, MAX_STEP_S, 60.0, "s", lo_open=True)
    disarm = top.get("disarm_on_exit", "bool", True)
    lost = top.number("lost_timeout_s", 0.0, MAX_STEP_S, 30.0, "s", lo_open=True)
    steps = []
    for t in top.tables("step"):
        action = t.get("action", "str")
        if action not in ACTIONS:
            raise t.error("action", f"{action!r} is not one of {', '.join(ACTIONS)}")
        kw = {}
        if action == "goto":
            p = t.get("position_m", "vec3")
            why = outside_inner_box(p, size, margin)
            if why:
                raise t.error("position_m", why)
            kw["position_m"] = tuple(float(v) for v in p)
        if action in ("goto", "surface"):
            kw["tolerance_m"] = t.number("tolerance_m", 0.0, max(size), tol, "m", lo_open=True)
            kw["timeout_s"] = t.number("timeout_s", 0.0, MAX_STEP_S, timeout, "s", lo_open=True)
        if action == "hold":
            kw["duration_s"] = t.number("duration_s", 0.0, MAX_STEP_S, unit="s")
        if action == "mode":
            kw["mode"] = t.get("mode", "str")
            _check_mode_name(t, kw["mode"])
        t.finish()
        steps.append(Step(action, **kw))
    top.finish()
    if not steps:
        raise top.error("step", "the mission has no steps")
    return Mission(path, tuple(size), margin, disarm, lost, tuple(steps))


def _check_mode_name(t, name: str) -> None:
    """A mode step names a mode some autopilot has (generic or its own): checked at load, so
    that --dry-run catches a typo; against the connected autopilot's table before anything is
    sent (MissionRunner.run)."""
    from ..drivers.autopilot_modes import resolve

    errors = []
    for autopilot in ("ardupilot", "px4"):
        try:
            resolve(autopilot, name)
            return
        except HippolocError as exc:
            errors.append(str(exc))
    raise t.error("mode", f"{name!r} is no mode of ArduSub or PX4 ({'; '.join(errors)})")


# The position source (another client's positions, which an ArduPilot forwards to this link:
# MavlinkLink.position_source) counts as lost after this long without one: the positions come
# at 5-20 Hz. A mission then stops: an ArduSub without positions dead-reckons for ~15 s and
# flies its GUIDED target on that estimate (SITL: 24 m at up to 1.1 m/s in 60 s, with
# `localize --source` stopped at the arming; issue 18's rehearsal ran 123 m).
SOURCE_LOST_S = 1.0
SOURCE_SEEN_WAIT_S = 2.0     # how long the mission looks for a position source before it starts


class MissionRunner:
    """Runs a :class:`Mission` over a connected :class:`~hippoloc.drivers.mavlink_link.MavlinkLink`."""

    def __init__(self, link, mission: Mission, log=print, stream_hz: float = 5.0):
        self.link = link
        self.mission = mission
        self.log = log
        self.setpoint = None            # what PX4's stream sends
        self._stream_period = 1.0 / stream_hz
        self._stop = threading.Event()
        self._streamer = None
        self._entered: float | None = None   # when we last switched to the setpoint mode
        self._source_kind: str | None = None  # the position source seen at the start
        link.set_box(mission.tank_size_m, mission.margin_m)

    @property
    def px4(self) -> bool:
        return self.link.autopilot == "px4"

    # -- PX4's setpoint stream ------------------------------------------------------------
    def _stream(self) -> None:
        while True:
            if self.setpoint is not None and self.link.autopilot_alive:
                self.link.send_position_target(self.setpoint, repeat=True)
            if self._stop.wait(self._stream_period):
                return

    def _start_stream(self, target) -> None:
        self.setpoint = np.asarray(target, float)
        if self._streamer is None:
            self._streamer = threading.Thread(target=self._stream, name="px4-setpoints", daemon=True)
            self._streamer.start()

    # -- helpers ------------------------------------------------------------------------
    def _alive_or_wait(self) -> float:
        """Returns at once while the autopilot is there; else pauses until it is back (the
        time paused, for the step's timeout), or fails after the mission's lost_timeout_s."""
        if self.link.autopilot_alive:
            return 0.0
        self.log("autopilot heartbeat lost: mission paused")
        t0 = time.monotonic()
        while not self.link.autopilot_alive:
            if time.monotonic() - t0 > self.mission.lost_timeout_s:
                raise HippolocError(f"autopilot heartbeat lost for {self.mission.lost_timeout_s:g} s")
            time.sleep(0.1)
        self.log("autopilot back: mission resumed")
        return time.monotonic() - t0

    def _check_source(self, what: str) -> None:
        """The position failsafe: where another client's positions were seen on this link, their
        stopping ends the mission (ArduSub: a brake against its dead-reckoned velocity, then
        ALT_HOLD, which needs no position; PX4: zero velocity), in one line."""
        if not self._source_kind:
            return
        got = self.link.position_source
        age = time.monotonic() - got[0]
        if age <= SOURCE_LOST_S:
            return
        if self.px4:
            self.setpoint = None
            self.link.hold()
            held = "holding at zero velocity"
        else:
            from ..control.mavlink_loop import brake, brake_done

            t0 = time.monotonic()
            while not brake_done(self.link, time.monotonic() - t0) and self.link.autopilot_alive:
                brake(self.link)
                time.sleep(0.1)
            held = f"braked for {time.monotonic() - t0:.1f} s, holding in {self.link.safe_hold()}"
        raise HippolocError(f"{what}: the position source stopped (no {got[1]} for {age:.1f} s, the "
                            f"autopilot would go on on its dead reckoning): {held}")

    def _position(self):
        pos = self.link.position
        if pos is None or time.monotonic() - pos[0] > 2.0:
            return None
        return pos[1]

    def _wait_until(self, arrived, timeout_s: float, what: str, resend=None) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            paused = self._alive_or_wait()
            if paused:
                deadline += paused
                if resend is not None:
                    resend()             # the autopilot may have restarted: tell it again
            self._check_source(what)
            p = self._position()
            if p is not None and arrived(p):
                return
            if time.monotonic() > deadline:
                where = "no position from the autopilot" if p is None else f"at {np.round(p, 3).tolist()} m"
                raise HippolocError(f"{what}: not done within {timeout_s:g} s ({where})")
            time.sleep(0.05)

    def _setpoint_mode(self) -> None:
        want = "OFFBOARD" if self.px4 else "GUIDED"
        if self.link.mode == want:
            return
        if self._entered is not None and self.link.last_heartbeat < self._entered + 0.05:
            return                       # entered, and no heartbeat since to say otherwise
        if self.px4:
            time.sleep(1.5)              # the stream runs for > 1 s before OFFBOARD is asked for
        self.link.set_mode("setpoints")
        self._entered = time.monotonic()

    # -- steps ----------------------------------------------------------------------------
    def _goto(self, target, tolerance_m: float, timeout_s: float, what: str) -> None:
        target = self.link.check_in_box(target)
        if self.px4:
            self._start_stream(target)
        self._setpoint_mode()
        if not self.px4:
            self.link.send_position_target(target)

        def resend():
            if not self.px4:
                self.link.send_position_target(target, repeat=True)

        self._wait_until(lambda p: np.linalg.norm(p - target) <= tolerance_m, timeout_s, what, resend)

    def run_step(self, k: int, step: Step) -> None:
        self._alive_or_wait()
        self.log(f"step {k + 1}/{len(self.mission.steps)}: {step.describe()}")
        if step.action == "arm":
            self.link.arm_or_fail(f"step {k + 1}: ")
        elif step.action == "disarm":
            if not self.link.arm(False):
                raise HippolocError(f"step {k + 1}: the autopilot did not accept disarming")
        elif step.action == "mode":
            self.link.set_mode(step.mode)
            self._entered = None
        elif step.action == "goto":
            self._goto(step.position_m, step.tolerance_m, step.timeout_s, f"step {k + 1} (goto)")
        elif step.action == "hold":
            end = time.monotonic() + step.duration_s
            while time.monotonic() < end:
                end += self._alive_or_wait()
                self._check_source(f"step {k + 1} (hold)")
                time.sleep(0.05)
        elif step.action == "surface":
            if self.px4:                 # no surface mode: a setpoint just below the surface
                p = self._position()
                if p is None:
                    raise HippolocError(f"step {k + 1} (surface): no position from the autopilot")
                top = np.array([p[0], p[1], self.mission.margin_m])
                self._goto(top, step.tolerance_m, step.timeout_s, f"step {k + 1} (surface)")
            else:
                self.link.set_mode("surface")
                self._entered = None
                self._wait_until(lambda p: p[2] <= step.tolerance_m, step.timeout_s, f"step {k + 1} (surface)")

    def _find_source(self) -> str | None:
        """Which positions the autopilot gets from another client (seen forwarded on this
        link within SOURCE_SEEN_WAIT_S), said in one line either way."""
        got = self.link.wait_position_source(SOURCE_SEEN_WAIT_S, SOURCE_LOST_S)
        if got is None:
            self.log("no position source seen on this link (the autopilot forwards none, or has its own "
                     "position): the mission judges the autopilot's reports only")
            return None
        self.log(f"position source: {got[1]} from system {got[2]}; the mission stops if it stops for "
                 f"{SOURCE_LOST_S:g} s")
        return got[1]

    def run(self) -> None:
        """All steps; whatever ends them, the vehicle is left neutral (and disarmed if the
        mission says so). A failed step raises its one-line error after that."""
        from ..drivers.autopilot_modes import resolve

        for k, step in enumerate(self.mission.steps):    # before anything is sent
            if step.action == "mode":
                try:
                    resolve(self.link.autopilot or "ardupilot", step.mode)
                except HippolocError as exc:
                    raise HippolocError(f"step {k + 1}: {exc}; nothing was sent") from None
        if not self.px4:
            self.link.keep_alive(True)
        self._source_kind = self._find_source()
        try:
            for k, step in enumerate(self.mission.steps):
                self.run_step(k, step)
            self.log("mission complete")
        finally:
            self._stop.set()
            self.setpoint = None
            if self._streamer is not None:
                self._streamer.join(timeout=1)
            self.link.keep_alive(False)
            if self.link.autopilot_alive:
                self.link.hold()
                # not only when the heartbeat says armed: it comes at 1 Hz and may lag an arming
                if self.mission.disarm_on_exit:
                    self.log("disarmed" if self.link.arm(False) else "disarm was not acknowledged")
                elif not self.px4:
                    # ArduSub's failsafe_pilot_input_check (ArduSub/failsafe.cpp): FS_PILOT_INPUT
                    # disarms FS_PILOT_TIMEOUT (3 s) after the last MANUAL_CONTROL, and the process
                    # that sent them ends here; no hand-over to another process keeps it armed
                    self.log("left armed, but ArduSub disarms it within 3 s now that this process's "
                             "pilot input (MANUAL_CONTROL) stops (FS_PILOT_INPUT): `hippoloc follow` "
                             "and `track` bring the vehicle to their start themselves")
