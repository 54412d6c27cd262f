"""Commanding the pure-Python vehicle over real UDP sockets: modes, setpoints and attitude
targets, the vehicle's motion, ArduSub's position-target restart, PX4's offboard rules."""

import socket
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink", reason="pymavlink is part of the test extras")

from hippoloc.drivers.autopilot_modes import mode_name, mode_number, resolve  # noqa: E402
from hippoloc.drivers.mavlink_link import MavlinkLink  # noqa: E402
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402


def _pair(autopilot, **kw):
    # these tests are about modes, setpoints and streams, not where the position comes from:
    # the vehicle has its own (nav "builtin"); tests/test_mavlink_loop.py covers "external"
    kw.setdefault("nav", "builtin")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", autopilot, **kw).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    link.wait_autopilot(5.0)
    return sim, link


def _wait(cond, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_mode_tables_round_trip():
    for ap in ("ardupilot", "px4"):
        for generic in ("setpoints", "hold", "manual"):
            own = resolve(ap, generic)
            assert mode_name(ap, mode_number(ap, own)[2]) == own
    assert resolve("ardupilot", "surface") == "SURFACE" and resolve("px4", "setpoints") == "OFFBOARD"
    assert mode_number("px4", "AUTO.LOITER")[2] == (4 << 16) | (3 << 24)
    with pytest.raises(HippolocError, match="px4 has no mode 'surface'"):
        resolve("px4", "surface")
    with pytest.raises(HippolocError, match="ardupilot has no mode 'OFFBOARD'"):
        resolve("ardupilot", "OFFBOARD")


@pytest.mark.parametrize("autopilot, position_hz, quaternion", [("ardusub", 3.0, False), ("px4", 1.0, True)])
def test_streams_are_the_autopilots_defaults_until_asked(autopilot, position_hz, quaternion):
    """ArduSub streams LOCAL_POSITION_NED at 3 Hz and no ATTITUDE_QUATERNION unasked, PX4's GCS
    link LOCAL_POSITION_NED at 1 Hz (sources cited at DEFAULT_STREAMS_S); what the control loops
    read comes at their rate only once requested with MAV_CMD_SET_MESSAGE_INTERVAL."""
    sim, link = _pair(autopilot)
    counts = {}
    try:
        def count(seconds):
            n0 = {k: link._arrivals.get(k, (0, 0))[0] for k in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")}
            time.sleep(seconds)
            return {k: link._arrivals.get(k, (0, 0))[0] - n0[k] for k in n0}

        link._arrivals.clear()
        counts["default"] = count(3.0)
        link.request_state(rate_hz=20.0)
        counts["asked"] = count(2.0)
        # -1 stops a stream (ArduPilot's set_message_interval); 0 goes back to the default
        link.request_message_interval("ATTITUDE_QUATERNION", 1.0)
        link._command(511, [31.0, -1.0], 2.0)
        counts["stopped"] = count(1.0)
        with pytest.raises(HippolocError, match="refused to stream"):
            link.request_message_interval("HIGHRES_IMU", 5.0)   # not one the test vehicle has
    finally:
        link.close()
        sim.stop()
    d = counts["default"]
    # 3 s: ArduSub 9 +- 1 positions, PX4 3 +- 1 (a margin of one for the window's edges)
    assert abs(d["LOCAL_POSITION_NED"] - 3 * position_hz) <= 1, counts
    assert (d["ATTITUDE_QUATERNION"] > 20) == quaternion and (d["ATTITUDE_QUATERNION"] == 0) != quaternion, counts
    # 2 s at 20 Hz: at least 30 of each even when the machine is loaded (the sender catches up)
    assert counts["asked"]["LOCAL_POSITION_NED"] >= 30 and counts["asked"]["ATTITUDE_QUATERNION"] >= 30, counts
    assert counts["stopped"]["ATTITUDE_QUATERNION"] <= 1 and counts["stopped"]["LOCAL_POSITION_NED"] >= 15, counts


def test_a_loop_does_not_arm_without_the_state_it_reads():
    """A vehicle that sends no position (an ArduSub whose EKF has none) is refused before
    arming, with a line naming what is missing."""
    sim, link = _pair("ardusub", report_position=False)
    try:
        with pytest.raises(HippolocError, match="no LOCAL_POSITION_NED arrived within 1 s.*positions"):
            link.request_state(timeout_s=1.0)
    finally:
        link.close()
        sim.stop()
    assert not sim.armed


def test_ardusub_modes_motion_and_the_position_target_restart():
    sim, link = _pair("ardusub", start_position_m=(1.0, 1.0, 0.5))
    try:
        link.keep_alive(True)
        assert link.arm(True) and _wait(lambda: link.armed, 2.0)
        link.send_position_target([1.5, 1.0, 0.5])
        time.sleep(0.3)
        assert sim.dropped_targets == 1            # outside GUIDED: dropped silently
        assert link.set_mode("setpoints") == "GUIDED" and _wait(lambda: link.mode == "GUIDED", 2.0)
        # the same target re-sent at 10 Hz restarts the trajectory each time: the vehicle stalls
        p0 = sim.p.copy()
        for _ in range(20):
            link.send_position_target([1.5, 1.0, 0.5], repeat=True)
            time.sleep(0.1)
        stalled = float(np.linalg.norm(sim.p - p0))
        # sent once, it goes there
        link.send_position_target([1.5, 1.2, 0.6])
        assert _wait(lambda: np.linalg.norm(sim.p - [1.5, 1.2, 0.6]) < 0.02, 6.0), sim.p
        assert stalled < 0.05, stalled               # 2 s at up to 0.3 m/s would be 0.6 m
        link.request_state()                         # unasked, ArduSub reports at 3 Hz only
        time.sleep(0.2)
        assert link.position is not None and np.linalg.norm(link.position[1] - sim.p) < 0.05
        # an attitude target goes through; a bad one is refused before it is sent
        link.send_attitude_target([1, 0, 0, 0], 0.5)
        with pytest.raises(HippolocError, match="unit quaternion"):
            link.send_attitude_target([1, 1, 0, 0], 0.5)
        with pytest.raises(HippolocError, match="thrust must be in"):
            link.send_attitude_target([1, 0, 0, 0], 1.5)
        assert _wait(lambda: len(sim.attitude_targets) == 1, 1.0)
        assert sim.attitude_targets[0][1:] == ((1.0, 0.0, 0.0, 0.0), 0.5)
        # surface
        assert link.set_mode("surface") == "SURFACE"
        # 0.6 m at 0.2 m/s is 3 s of the sim's time; its ticks are wall-clock paced and a loaded
        # machine slows them (a run took just over 5 s): up to 10 s, returning as soon as it is up
        assert _wait(lambda: sim.p[2] < 0.01, 10.0), sim.p
        assert link.arm(False) and _wait(lambda: not link.armed, 2.0)
    finally:
        link.close()
        sim.stop()


def test_px4_offboard_needs_a_setpoint_stream_and_falls_back_when_it_stops():
    sim, link = _pair("px4", start_position_m=(2.0, 1.0, 0.5))
    try:
        assert link.arm(True)
        with pytest.raises(HippolocError, match="OFFBOARD refused by the autopilot: denied.*> 2 Hz"):
            link.set_mode("setpoints")              # no setpoints yet
        for _ in range(7):                          # 1.4 s at 5 Hz
            link.send_position_target([2.5, 1.0, 0.5], repeat=True)
            time.sleep(0.2)
        assert link.set_mode("setpoints") == "OFFBOARD"
        for _ in range(15):
            time.sleep(0.2)
            link.send_position_target([2.5, 1.0, 0.5], repeat=True)   # PX4 is fine with repeats
        t_stop = time.monotonic()
        assert np.linalg.norm(sim.p - [2.5, 1.0, 0.5]) < 0.1, sim.p
        # the stream stops: after ~1 s PX4 leaves OFFBOARD for a hold
        assert _wait(lambda: sim.mode == "AUTO.LOITER", 3.0)
        t_fs, reason = sim.failsafes[-1]
        assert reason == "offboard loss" and 0.9 <= t_fs - t_stop <= 1.5
        assert _wait(lambda: link.mode == "AUTO.LOITER", 2.0)
    finally:
        link.close()
        sim.stop()


def test_commands_over_an_unsigned_network_link_are_refused():
    # the rule is checked without opening anything beyond loopback
    link = MavlinkLink.__new__(MavlinkLink)
    link.url, link.may_command = "udpout:10.0.0.2:14550", False
    with pytest.raises(HippolocError, match="without MAVLink signing"):
        link.set_mode("hold")
    with pytest.raises(HippolocError, match="without MAVLink signing"):
        link.send_attitude_target([1, 0, 0, 0], 0.5)


def test_the_link_over_tcp():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = VehicleSim(f"tcpin:127.0.0.1:{port}", "px4").start()
    time.sleep(0.2)
    link = MavlinkLink(f"tcp:127.0.0.1:{port}")
    try:
        assert link.wait_autopilot(5.0) == "px4"
        assert link.arm(True)
        assert link.send_position(123, [1.0, 2.0, 0.5], np.eye(3) * 0.01)
        assert _wait(lambda: len(sim.positions) == 1, 2.0)
        assert sim.positions[0].usec == 123 and sim.armed
    finally:
        link.close()
        sim.stop()


def test_ardusub_arms_while_hippolocs_positions_flow_and_refuses_after_a_nan_covariance():
    """ArduSub takes the cube root of the attitude variances unless element 0 is NaN; a NaN
    there is internal error 0x400 and arming is refused (the defect of issue 11). The link's
    covariance must arm; the old all-NaN attitude block must be caught by the test vehicle."""
    from hippoloc.drivers.mavlink_link import covariance_21

    P = np.diag([0.01, 0.02, 0.0004])
    cov = covariance_21(P)
    assert np.all(np.isfinite(cov)) and cov[0] == 0.01 and cov[6] == 0.02 and cov[11] == 0.0004
    assert np.isnan(covariance_21(np.full((3, 3), np.nan))[0])     # unknown, the MAVLink way
    sim, link = _pair("ardusub")
    try:
        for k in range(5):
            assert link.send_position(k * 100_000, (1.0, 1.0, 0.5), P, force=True)
        assert _wait(lambda: len(sim.positions) == 5, 3.0)
        assert sim.internal_errors == 0 and link.arm(True) and _wait(lambda: sim.armed, 2.0)
        assert link.arm(False)
        # what hippoloc sent before the fix: position block, NaN attitude
        old = list(cov)
        for i in (15, 16, 17, 18, 19, 20):
            old[i] = float("nan")
        link.conn.mav.vision_position_estimate_send(600_000, 1.0, 1.0, 0.5, 0, 0, 0, old)
        assert _wait(lambda: sim.internal_errors & 0x400, 3.0)
        assert not link.arm(True) and not sim.armed
        assert _wait(lambda: "Arm: Internal errors" in link.statustexts, 2.0)
        assert "Internal errors 0x400 l:34 cnstring_nan" in link.statustexts
    finally:
        link.close()
        sim.stop()


def test_hold_stops_an_ardusub_in_guided_which_ignores_pilot_input():
    sim, link = _pair("ardusub", start_position_m=(1.0, 1.0, 0.5))
    try:
        link.keep_alive(True)
        assert link.arm(True) and link.set_mode("setpoints") == "GUIDED"
        link.send_velocity((0.2, 0.0, 0.0))
        assert _wait(lambda: sim._velocity is not None and abs(sim._velocity[1][0] - 0.2) < 1e-6, 2.0)
        link.hold()
        # a zero velocity replaces the running one (MANUAL_CONTROL alone would leave it 3 s)
        assert _wait(lambda: sim._velocity is not None and np.allclose(sim._velocity[1], 0.0), 2.0)
        assert _wait(lambda: sim.manual_controls and sim.manual_controls[-1][1:4] == (0, 0, 500), 2.0)
    finally:
        link.close()
        sim.stop()


def test_vehicle_sim_survives_what_a_real_autopilot_survives():
    """Issue 12's vehicle-sim findings: a DO_SET_MODE with NaN/inf parameters killed its receive
    thread, a NaN setpoint made its state NaN for good, MANUAL_CONTROL beyond full scale drove it
    at 6 m/s, received positions piled up without bound."""
    import socket

    from hippoloc.drivers.mavlink_link import MavlinkLink
    from hippoloc.drivers.mavlink_vehicle_sim import LOG_MAX, MAX_SPEED_M_S, VehicleSim

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", dynamics="kinematic", nav="builtin").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        m = link.conn.mav
        for bad in (float("nan"), float("inf"), -1.0, 1e12):
            m.command_long_send(1, 1, 176, 0, 1, bad, 0, 0, 0, 0, 0)     # MAV_CMD_DO_SET_MODE
        assert link.arm(True)                                          # still answering
        assert link.set_mode("GUIDED") == "GUIDED"
        m.set_position_target_local_ned_send(0, 1, 1, 1, 0b110111111000, float("nan"), 1.0, 0.5,
                                             0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.5)
        assert np.all(np.isfinite(sim.p)) and sim.dropped_targets >= 1
        assert link.set_mode("MANUAL") == "MANUAL"
        for _ in range(20):
            m.manual_control_send(1, 30000, 0, 500, 0, 0)              # 30x full scale
            time.sleep(0.02)
        assert np.all(np.abs(sim._manual) <= MAX_SPEED_M_S + 1e-9)
        assert sim.positions.maxlen == LOG_MAX
        assert link.arm(False) or not sim.armed
    finally:
        link.close()
        sim.stop()


def test_ardusub_holds_its_heading_under_a_yawless_velocity_and_turns_to_a_given_yaw():
    """ArduSub's GUIDED velocity control (mode_guided.cpp): a setpoint that ignores yaw leaves
    the heading where it was, one with a yaw turns the vehicle there at 60 deg/s. The
    HippoCampus cannot strafe, so a yaw-less velocity across its axis barely moves it."""
    from hippoloc.vehicle.attitude import euler_zyx

    sim, link = _pair("ardusub", start_position_m=(1.0, 1.0, 0.5))
    try:
        link.keep_alive(True)
        assert link.set_mode("setpoints") == "GUIDED" and link.arm(True)
        p0 = sim.p.copy()
        for _ in range(30):                              # 3 s of +y, yaw ignored
            link.send_velocity([0.0, 0.2, 0.0])
            time.sleep(0.1)
        yaw_held, moved_y = float(euler_zyx(sim.q)[2]), float(sim.p[1] - p0[1])
        p1 = sim.p.copy()
        for _ in range(40):                              # 4 s of +y with the yaw along it
            link.send_velocity([0.0, 0.2, 0.0], yaw_rad=np.pi / 2)
            time.sleep(0.1)
        yaw_turned, moved_y2 = float(euler_zyx(sim.q)[2]), float(sim.p[1] - p1[1])
    finally:
        link.close()
        sim.stop()
    assert abs(yaw_held) < np.radians(10), np.degrees(yaw_held)
    assert moved_y < 0.1, moved_y                        # 0.6 m had it turned (or strafed)
    assert abs(yaw_turned - np.pi / 2) < np.radians(15), np.degrees(yaw_turned)
    assert moved_y2 > 0.3, moved_y2
