"""Exploring with vehicles over MAVLink (``hippoloc explore run SCENARIO --mavlink U1,U2,U3``):
one link per vehicle, hippoloc plans for all of them.

Each vehicle's position comes from its LOCAL_POSITION_NED, its heading from
ATTITUDE_QUATERNION, its field samples from NAMED_VALUE_FLOAT messages named ``conc``,
``flow_x`` and ``flow_y`` (a sample is placed at the vehicle's last reported position when it
arrives; ``hippoloc vehicle-sim --field SCENARIO`` sends them at 1 Hz). Every dt the beliefs
take the new samples and each vehicle's path-integral controller plans; the heading it plans
for the next step goes out as a velocity setpoint (speed along it, and a vertical velocity
holding the depth the vehicle started at), streamed at 5 Hz: PX4 takes it in OFFBOARD,
ArduSub in GUIDED. The links' keep-alives, signing and the autopilots' own failsafes apply.
The planner is pi-lookahead by default (the thesis' form with ``controller="pi"``); a plane
only (each vehicle holds its depth).

A vehicle whose autopilot falls silent is dropped from the plan (the others no longer steer
around its intended path, its samples stop) and the others go on; when it comes back it is
held neutral (a zero velocity) for ``readmit_after_s`` of steady heartbeats, then planned for
again. However the run ends, every vehicle is left neutral and disarmed.

The box (issue 31): the rollouts' wall cost is soft, so each velocity setpoint is also limited
so that it cannot carry its vehicle out of the domain less ``margin_m`` and a hold-off within
a second, from where the vehicle will be when it acts (``inside_box``, ``box_setpoint``), and a vehicle found outside the domain less half the margin ends the run
(``FleetRun.ended_by``; the command exits 4, as follow does on a failsafe). A vehicle whose
autopilot is alive but has reported no position for ``lost_after_s`` is held neutral and
dropped from the plan, as a silent one, until its positions have come back for
``readmit_after_s``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import HippolocError
from ..vehicle.attitude import euler_zyx
from .fleet import LOOKAHEAD, WALL_COST_PER_M, compiled_rollout, wall_distance
from .gmrf import GMRFBelief
from .pi_control import PIController

STREAM_HZ = 5.0


@dataclass
class FleetRun:
    t_s: list = field(default_factory=list)
    total_variance: list = field(default_factory=list)
    events: list = field(default_factory=list)          # (t_s, vehicle, what)
    samples: list = field(default_factory=list)         # per vehicle: samples fused
    paths: list = field(default_factory=list)           # (t_s, positions (n, 2) or NaN)
    placed: list = field(default_factory=list)          # a local sensor's: (vehicle, t on its clock, x, y, value)
    late: int = 0                                       # a local sensor's samples older than the history
    noise_var: float | None = None                      # a local sensor's, from its still recording
    margin_m: float = 0.0                               # the box's margin the setpoints kept
    ended_by: str = "done"                              # or the failsafe that ended the run


def domain_margin(speed_m_s: float, dt_s: float) -> float:
    """The default margin from the domain's walls: one planning step at the planned speed (the
    planner turns a vehicle at most once a step, its wall cost acts at that granularity), and
    at least follow's 0.1 m."""
    return max(0.1, float(speed_m_s) * float(dt_s))


def setpoint_box(scenario, margin_m: float | None = None):
    """(margin, lo, hi): the margin from the walls (domain_margin of the planned speed and step
    by default) and [lo, hi], the box the fleet's setpoints keep: the domain less the margin,
    less a hold-off of the planned speed times VELOCITY_LAG_S where that fits; one line when
    the domain is not larger than twice the margin."""
    size = np.asarray(scenario.lattice.size_m, float)[:2]
    s = scenario.pi
    margin = domain_margin(s.speed_m_s, s.dt_s) if margin_m is None else float(margin_m)
    lo, hi = np.full(2, margin), size - margin
    if not np.all(hi > lo):
        raise HippolocError(f"the domain {size.tolist()} m is not larger than twice the margin "
                            f"{margin:g} m from its walls (one planning step at the planned speed)")
    # the setpoints keep a vehicle off the box's sides by what it travels at the planned speed
    # while the autopilot's velocity loop responds: on ArduSub SITL (0.5 m/s, 120 s) a vehicle
    # limited to the box itself rode along its sides and was beyond them 68 % of the time, by up
    # to 0.12-0.15 m (its position reports 0.1 m off the truth besides); where the domain leaves
    # no room for it the box itself
    hold_off = s.speed_m_s * VELOCITY_LAG_S
    if np.all(hi - lo > 2 * hold_off):
        lo, hi = lo + hold_off, hi - hold_off
    return margin, lo, hi


# a velocity setpoint may not carry its vehicle past the box within this long (GUIDED/OFFBOARD
# velocity control settles in about a second; the setpoint is streamed at STREAM_HZ)
BOX_LOOKAHEAD_S = 1.0


# ... from where the vehicle will be when the setpoint acts: its reported position carried on
# at its reported velocity for the report's age and this lag of the autopilot's velocity loop
# (ArduSub SITL, vectored: 0 -> 0.47 m/s within 0.5 s of a 0.8 m/s setpoint). Without it the
# vehicle overshot the box by up to 0.15 m at 0.5 m/s on ArduSub SITL (120 s, one vehicle).
VELOCITY_LAG_S = 0.3


def inside_box(p_xy, v, lo, hi, lookahead_s: float = BOX_LOOKAHEAD_S, v_now=None, ahead_s: float = 0.0) -> np.ndarray:
    """``v`` (vx, vy, vz) with each horizontal component limited so that p + v * lookahead
    stays in [lo, hi] (a vehicle already beyond a side is sent back in); vz is left alone.
    ``v_now``: the vehicle's velocity, carrying p on for ``ahead_s`` first (where it will be
    when the setpoint takes effect)."""
    v = np.array(v, float)
    p = np.asarray(p_xy, float)[:2]
    if v_now is not None:
        p = p + np.asarray(v_now, float)[:2] * ahead_s
    v[:2] = np.clip(v[:2], (lo - p) / lookahead_s, (hi - p) / lookahead_s)
    return v


def box_setpoint(link, v_cmd, lo, hi, now: float) -> np.ndarray:
    """``inside_box`` for one vehicle from its link's reports: the position, carried on at the
    reported velocity for the position's age and VELOCITY_LAG_S."""
    t_pos, p = link.position
    v_now = link.velocity[1] if link.velocity is not None and now - link.velocity[0] < 1.0 else None
    return inside_box(p, v_cmd, lo, hi, v_now=v_now, ahead_s=max(now - t_pos, 0.0) + VELOCITY_LAG_S)


MAVLINK_CONTROLLERS = ("pi-lookahead", "pi")


def explore_over_mavlink(scenario, links, duration_s: float | None = None, readmit_after_s: float = 3.0,
                         log=print, stop=None, sensors=None, still_s: float = 0.0,
                         controller: str = "pi-lookahead", margin_m: float | None = None,
                         lost_after_s: float = 0.5) -> FleetRun:
    """``controller``: pi-lookahead (hippoloc's planner, fleet.LOOKAHEAD, its compiled rollouts
    through the same beliefs) or pi (the scenario's [pi] settings, the field cost minus the
    variance, eq. 4.7). ``sensors``: {vehicle index: a field sensor on that vehicle (drivers/field_sensor.py)}:
    its samples replace the vehicle's NAMED_VALUE_FLOAT "conc", each placed where the vehicle
    was when it was taken (its position reports kept as a history); with ``still_s`` the
    sensor's noise variance is measured first, for that long with the vehicles disarmed and
    still, and the concentration belief takes it instead of the scenario's."""
    from ..drivers.field_sensor import PositionHistory, still_noise_variance
    from ..drivers.mavlink_link import NeutralSetpoints

    if controller not in MAVLINK_CONTROLLERS:
        raise HippolocError(f"controller {controller!r}: over MAVLink one of {', '.join(MAVLINK_CONTROLLERS)}")
    n = len(links)
    sensors = dict(sensors or {})
    lat = scenario.lattice
    size = np.asarray(lat.size_m, float)
    conc_var = scenario.concentration_var
    run_noise = None
    if sensors and still_s > 0:
        time.sleep(still_s)                  # disarmed and still: what the sensor reads is its noise
        still = [smp for sensor in sensors.values() for smp in sensor.take()]
        run_noise = conc_var = still_noise_variance(still)
        log(f"field sensor: noise variance {conc_var:.4g} from {len(still)} samples over {still_s:g} s still")
    conc = GMRFBelief(lat, conc_var)
    flow = [GMRFBelief(lat, scenario.flow_var), GMRFBelief(lat, scenario.flow_var)]
    s = scenario.pi
    if controller == "pi-lookahead":
        import dataclasses

        s = dataclasses.replace(s, **LOOKAHEAD)
    ctrls = [PIController(s, np.random.default_rng(i)) for i in range(n)]
    margin, lo, hi = setpoint_box(scenario, margin_m)
    run = FleetRun(samples=[0] * n, noise_var=run_noise, margin_m=margin)
    history = {i: PositionHistory() for i in sensors}
    pending = {i: [] for i in sensors}
    said_lost = set()
    duration_s = scenario.duration_s if duration_s is None else duration_s
    active = [True] * n
    out = [None] * n                           # why a vehicle is out of the plan: silent / unlocated
    back_since = [None] * n
    intended = [None] * n
    v_cmd = [np.zeros(3) for _ in range(n)]
    yaw_cmd = [None] * n
    used = [dict() for _ in range(n)]          # name -> time of the sample last fused
    z0 = [None] * n
    t0 = time.monotonic()

    def event(i, what):
        run.events.append((time.monotonic() - t0, i, what))
        log(f"vehicle {i + 1}: {what}")

    def neutral(link):
        try:
            link.hold()
        except Exception:  # noqa: BLE001 - a gone vehicle: nothing to do
            pass

    try:
        for link in links:
            if link.autopilot != "px4":
                link.keep_alive(True)
        # as run_outer_loop: state requested and received, the mode, then arming, with a
        # neutral setpoint stream to the PX4s all the while (OFFBOARD needs it)
        with NeutralSetpoints([link for link in links if link.autopilot == "px4"]) as stream:
            for i, link in enumerate(links):
                try:
                    link.request_state(rate_hz=2 * STREAM_HZ)    # it commands at STREAM_HZ, plans at 1 Hz
                except HippolocError as exc:
                    raise HippolocError(f"vehicle {i + 1}: {exc}") from None
            stream.ready()
            for i, link in enumerate(links):
                link.set_mode("setpoints")
                link.arm_or_fail(f"vehicle {i + 1}: ")
        t0 = next_plan = time.monotonic()
        while True:
            now = time.monotonic()
            t = now - t0
            if t > duration_s or (stop is not None and stop()):
                break
            for i in sensors:                 # where each sensing vehicle was, as reported
                if links[i].position is not None:
                    history[i].add(links[i].position[0], links[i].position[1])
            for i, link in enumerate(links):
                alive = link.autopilot_alive
                located = link.position is not None and now - link.position[0] <= lost_after_s
                if active[i] and not (alive and located):
                    active[i], intended[i] = False, None
                    out[i] = "silent" if not alive else "unlocated"
                    event(i, "silent: dropped from the plan" if not alive else
                          f"no position for more than {lost_after_s:g} s: held neutral, dropped from the plan")
                    if alive:
                        neutral(link)
                elif not active[i] and alive and located:
                    if back_since[i] is None:
                        back_since[i] = now
                        event(i, "back: held neutral until re-admitted")
                    neutral(link)
                    if now - back_since[i] >= readmit_after_s:
                        active[i], back_since[i], out[i] = True, None, None
                        event(i, "re-admitted")
                elif not active[i]:
                    back_since[i] = None
                    if alive:
                        neutral(link)            # alive, not located: held where it is
                    elif out[i] == "unlocated":
                        out[i] = "silent"
                        event(i, "silent")
            if now >= next_plan:
                next_plan += s.dt_s
                states = [None] * n
                for i, link in enumerate(links):
                    if not active[i] or link.position is None or link.attitude is None:
                        continue
                    p = link.position[1]
                    if z0[i] is None:
                        z0[i] = float(p[2])
                    states[i] = np.array([p[0], p[1], euler_zyx(link.attitude[1])[2]])
                    for name, belief in (("conc", conc), ("flow_x", flow[0]), ("flow_y", flow[1])):
                        if name == "conc" and i in sensors:
                            continue                 # its own sensor's samples, placed below
                        got = link.named_values.get(name)
                        if got is not None and got[2] is not None and got[0] > used[i].get(name, -1.0):
                            used[i][name] = got[0]
                            belief.update(got[2][None, :2], [got[1]])
                            run.samples[i] += name == "conc"

                for i, sensor in sensors.items():
                    keep = []
                    for smp in pending[i] + sensor.take():
                        where = history[i].at(smp.t_s)
                        if where is not None:
                            conc.update(where[None], [smp.value])
                            run.samples[i] += 1
                            run.placed.append((i, smp.t_s, float(where[0]), float(where[1]), smp.value))
                        elif history[i].t and smp.t_s > history[i].t[-1]:
                            keep.append(smp)         # newer than the last position: next time
                        else:
                            run.late += 1
                    pending[i] = keep
                    if sensor.lost and i not in said_lost:
                        said_lost.add(i)
                        event(i, f"field sensor lost ({sensor.lost}): exploring on without it")

                def drift(pts):
                    return np.column_stack([flow[0].mean_at(pts), flow[1].mean_at(pts)])

                def field_cost(pos):
                    return -conc.variance_at(pos) + WALL_COST_PER_M * wall_distance(pos, size)

                for i in range(n):
                    if states[i] is None:
                        continue
                    others = [intended[j] for j in range(n) if j != i and intended[j] is not None]
                    if controller == "pi-lookahead":
                        rate, intended[i] = ctrls[i].plan(states[i], None, None, others,
                                                          rollout=compiled_rollout(states[i], conc, flow, s,
                                                                                   others=others))
                    else:
                        rate, intended[i] = ctrls[i].plan(states[i], field_cost, drift, others)
                    a = states[i][2] + rate * s.dt_s
                    vz = 1.0 * (z0[i] - links[i].position[1][2])
                    v_cmd[i] = np.array([s.speed_m_s * np.cos(a), s.speed_m_s * np.sin(a), vz])
                    yaw_cmd[i] = a         # ArduSub holds its heading unless told (send_velocity)
                run.t_s.append(t)
                run.total_variance.append(conc.total_variance())
                run.paths.append(np.array([st[:2] if st is not None else (np.nan, np.nan) for st in states]))
            why = _box_failsafe(links, active, size, margin)
            if why is not None:
                run.ended_by = why
                log(f"failsafe: {why}: exploration ended, every vehicle left neutral and disarmed")
                break
            for i, link in enumerate(links):
                if active[i] and link.autopilot_alive and link.position is not None:
                    link.send_velocity(box_setpoint(link, v_cmd[i], lo, hi, time.monotonic()), yaw_cmd[i])
            time.sleep(max(1.0 / STREAM_HZ - (time.monotonic() - now), 0.0))
    finally:
        for link in links:
            neutral(link)
            try:
                link.arm(False, timeout_s=1.0)
            except Exception:  # noqa: BLE001
                pass
    return run


def _box_failsafe(links, active, size, margin: float) -> str | None:
    """Why the run must end now, or None: a planned vehicle outside the domain less half the
    margin (the setpoints keep the whole margin; half is what a vehicle may overshoot by)."""
    for i, link in enumerate(links):
        if not active[i] or not link.autopilot_alive or link.position is None:
            continue
        p = np.asarray(link.position[1], float)[:2]
        lo, hi = np.full(2, margin / 2), np.asarray(size, float)[:2] - margin / 2
        if np.any(p < lo) or np.any(p > hi):
            return (f"vehicle {i + 1}: at {p.round(2).tolist()} m, outside the domain less half its margin "
                    f"[{lo.round(2).tolist()} .. {hi.round(2).tolist()}] m")
    return None
