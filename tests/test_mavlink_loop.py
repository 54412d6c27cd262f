"""Path following closed over MAVLink: hippoloc's outer loop (RHSC on hippoloc's own acoustic
localization) against the test vehicle on the 6-DOF model, as PX4 and as ArduSub, over real
loopback UDP; the position stream dropped mid-path must end in a neutral hold within 1 s."""

import socket
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink", reason="pymavlink is part of the test extras")

from hippoloc.config import load_tank_config  # noqa: E402
from hippoloc.control.mavlink_loop import (BRAKE_GAIN, BRAKE_MAX_M_S, BRAKE_S, brake, course_state,  # noqa: E402
                                           follow_over_mavlink)
from hippoloc.control.paths import WaypointPath  # noqa: E402
from hippoloc.drivers.mavlink_link import MavlinkLink  # noqa: E402
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402
from hippoloc.vehicle import default_vehicle  # noqa: E402

from conftest import REPO, feed_true_positions  # noqa: E402

DROP_AT_S = 6.5


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("autopilot", ["px4", "ardusub"])
def test_follow_over_mavlink_with_hippolocs_localization_and_a_lost_position_source(autopilot):
    """hippoloc's acoustic localization made from the simulator's truth (SIM_STATE), its
    positions the only ones the (strict) ArduSub has; at DROP_AT_S the position source dies
    (no more measurements): the loop must end the following and leave the vehicle in a hold
    that needs no position. On ArduSub the old hold (zero velocity in GUIDED) is flown on a
    dead-reckoned estimate whose velocity error grows at 0.1 m/s^2: the vehicle runs off."""
    path = WaypointPath(np.array([[0.8, 0.8, 0.5], [2.6, 0.8, 0.5], [2.6, 1.6, 0.6]]), 0.3,
                        (0.8, 0.6, 0.5), (4.0, 2.4, 1.2))
    tank = load_tank_config(REPO / "hippoloc" / "examples" / "tank.toml")
    port = _port()
    # an EKF that dead-reckons worse than SITL's (good for 3 s instead of ~6 s, then drifting at
    # 0.1 m/s^2, what issue 18's 1.5 m/s in 15 s implies; along the first leg, where the
    # HippoCampus, which cannot strafe, flies it): the loop's brake (BRAKE_S, 3 s) must not run
    # the vehicle off on it
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", autopilot, start_position_m=(0.8, 0.6, 0.5),
                     dead_reckoning_hold_s=3.0, dead_reckoning_bias_m_s2=(-0.1, 0.0, 0.0)).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    dropped, speeds = {}, []

    def stop():
        # the loop's own clock (from its first tick, after warm-up, localization, mode and
        # arming): the position source dies at DROP_AT_S, the test ends 6.5 s later (the loop's
        # brake and hold are over by then: it has ended and disarmed)
        t0 = dropped.setdefault("t0", time.monotonic())
        t = time.monotonic() - t0
        if t > DROP_AT_S and "t_wall" not in dropped:
            sim.report_truth = False
            dropped["t_wall"] = time.monotonic()
        if "t_wall" in dropped:
            speeds.append((time.monotonic() - dropped["t_wall"], float(np.linalg.norm(sim.v)), sim.p.copy()))
        return t > DROP_AT_S + 6.5

    logs = []
    try:
        link.wait_autopilot(5.0)
        run = follow_over_mavlink(path, default_vehicle(), link, "rhsc", "acoustic", tank=tank,
                                  log=logs.append, stop=stop)
    finally:
        link.close()
        sim.stop()
    s = run.summary
    assert s["errors_against"] == "the simulator's truth (SIM_STATE)", s
    assert s["localization_rms_m"] < 0.05, s
    assert s["cross_track_rms_m"] <= 0.15, s
    assert s["ended_by"].startswith("no position"), s
    drop = dropped["t_wall"]
    assert any(m.startswith("failsafe: no position") for m in logs), logs
    assert autopilot == "px4" or any(m.startswith("braked for ") and m.endswith("s: holding in ALT_HOLD with neutral sticks") for m in logs), logs
    # after the failsafe, which comes within lost_after_s (0.5 s) + the last estimate's age at
    # the drop (up to a schedule cycle) + a tick: PX4 nothing but zero velocity; ArduSub only
    # its brake (horizontal, at most BRAKE_MAX_M_S) until ALT_HOLD, nothing moving after
    late = [t for t in sim.targets if t[0] > drop + 1.5]
    assert not [a for a in sim.attitude_targets if a[0] > drop + 1.5]
    if autopilot == "px4":
        assert all(np.allclose(t[5:8], 0.0) for t in late), late[:3]
    else:
        assert all(np.hypot(t[5], t[6]) <= BRAKE_MAX_M_S + 1e-6 and t[7] == 0.0 for t in late), late[:3]
    if autopilot == "ardusub":
        changes = [(t, m) for t, m, ok in sim.mode_changes if ok and t > drop]
        # the brake (BRAKE_S) after the failsafe, which comes within 1.5 s of the drop
        assert changes and changes[0][1] == "ALT_HOLD" and changes[0][0] - drop <= 1.7 + BRAKE_S, sim.mode_changes
    # no runaway: from the failsafe on the speed only falls (the HippoCampus model has only
    # quadratic drag, so coasting from 0.3 m/s takes ~5 s to 0.05 m/s), below 0.15 m/s 3 s after
    # the drop, and the vehicle stays within 1 m of where it was (~0.3 m on until the failsafe,
    # ~0.4 m coasting; the old hold ran off at up to 1.5 m/s on the real ArduSub)
    v = np.array([sp for dt, sp, _ in speeds])
    after = v[[dt >= 1.5 for dt, _, _ in speeds]]
    assert after.size and np.all(np.diff(after) <= 0.01), after
    assert max(sp for dt, sp, _ in speeds if dt >= 3.0) < 0.15, speeds[-5:]
    assert max(np.linalg.norm(p - speeds[0][2]) for _, _, p in speeds) < 1.0
    assert not sim.armed                               # disarmed at the end


def test_follow_over_mavlink_refuses_bad_combinations_before_opening_the_link(capsys):
    from hippoloc.cli import main

    table = str(REPO / "hippoloc" / "examples" / "paths" / "thesis-table-2.1.toml")
    for argv, message in [
            (["follow", table, "--mavlink", "udpout:10.1.2.3:14550"], "refusing to command over 'udpout:10.1.2.3:14550' without MAVLink signing"),
            (["follow", table, "--mavlink", "udpout:127.0.0.1:9", "--localization", "em"], "--localization em needs the tank's beacons"),
            (["follow", table, "--mavlink", "udpout:127.0.0.1:9", "--scenario", "realistic"], "--mavlink: --scenario, --out and --plot are for the in-process"),
            (["follow", table, "--localization", "acoustic"], "--localization acoustic needs the tank's beacons"),
            (["follow", table, "--localization", "autopilot"], "--localization autopilot is for --mavlink runs")]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err


@pytest.mark.parametrize("autopilot", ["px4", "ardusub"])
def test_track_the_circle_over_mavlink_on_hippolocs_acoustic_localization(autopilot):
    from hippoloc.control.mavlink_loop import track_over_mavlink
    from hippoloc.control.trajectories import Circle

    traj = Circle(revolutions=0.75)
    tank = load_tank_config(REPO / "hippoloc" / "examples" / "tank.toml")
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", autopilot, start_position_m=tuple(traj.position(0.0))).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        run = track_over_mavlink(traj, default_vehicle(), link, tank.tank.size_m, "acoustic", tank, log=lambda m: None)
    finally:
        link.close()
        sim.stop()
    # ArduSub: a velocity loop from rest behind a reference leaving at 0.63 m/s, scored over
    # 0.75 revolutions: its along-track lag counts (measured 0.101 m; cross-track 0.058 m)
    assert run.summary["position_rms_m"] <= (0.1 if autopilot == "px4" else 0.15), run.summary
    assert run.summary["holds"] == 0 and run.summary["cross_track_rms_m"] <= 0.1, run.summary
    assert run.summary["cross_track_rms_m"] <= run.summary["position_rms_m"]
    if autopilot == "px4":
        assert len(sim.attitude_targets) > 40                     # 6 s at 10 Hz
        assert run.summary["aligned_after_s"] < 0.1             # no alignment: the first tick (Ts)
    else:
        assert sum(1 for t in sim.targets if t[1] == 0b0000_1011_1100_0111) > 40   # velocities with a heading
        # it turned to the circle's first course (+y, from heading 0 at 60 deg/s) first
        assert 1.0 < run.summary["aligned_after_s"] < 3.0, run.summary


def test_track_live_on_the_command_line_with_a_synthesized_dongle(tmp_path, capsys):
    """`hippoloc track circle --mavlink URL --live --synthesize`: the tracker on hippoloc's live
    EM localization in the same process, its summary against the simulator's truth."""
    import json

    from hippoloc.cli import main
    from hippoloc.control.trajectories import Circle

    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4", start_position_m=tuple(Circle().position(0.0))).start()
    try:
        rc = main(["track", "circle", "--revolutions", "0.5", "--mavlink", f"udpout:127.0.0.1:{port}", "--live",
                   "--synthesize", "--em", "--seed", "2", "--summary-json", str(tmp_path / "s.json")])
    finally:
        sim.stop()
    assert rc == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["localization"] == "live" and s["ended_by"] == "done" and s["errors_against"].startswith("the simulator"), s
    assert s["position_rms_m"] < 0.15, s


def test_a_fleet_explores_over_mavlink_and_goes_on_when_one_vehicle_dies():
    """Three vehicle-sims sampling the scenario's field (NAMED_VALUE_FLOAT), planned for by
    hippoloc over three links; vehicle 2 is killed at 8 s."""
    from hippoloc.explore.fleet import explore
    from hippoloc.explore.mavlink_fleet import explore_over_mavlink
    from hippoloc.explore.scenario import load_scenario

    sc = load_scenario(REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml")
    ports = [_port() for _ in range(3)]
    # each vehicle has its own position source here (nav "builtin": a positioning system wired
    # to its autopilot); the fleet plans on the autopilots' positions. The point-mass vehicles:
    # three 6-DOF simulators in Python starve the planner of CPU on a loaded 2-core machine
    # (variance ratio 0.82-0.90 against 0.65-0.76 unloaded); point masses give 0.67-0.68 either
    # way, and this test is about planning and losing a vehicle, not the 6-DOF model
    sims = [VehicleSim(f"udpin:127.0.0.1:{p}", ap, start_position_m=(x, 9.5, 0.5), sample_field=sc.truth,
                       field_seed=i, nav="builtin", dynamics="kinematic").start()
            for i, (p, ap, x) in enumerate(zip(ports, ("px4", "ardusub", "px4"), (3.0, 5.0, 7.0)))]
    links = [MavlinkLink(f"udpout:127.0.0.1:{p}") for p in ports]
    killed = []
    clock = {}

    def stop():
        # the loop's own clock: from its first tick, after the state, mode and arming
        t0 = clock.setdefault("t0", time.monotonic())
        if time.monotonic() - t0 > 8.0 and not killed:
            sims[1].stop()
            killed.append(True)
        return False

    try:
        for link in links:
            link.wait_autopilot(5.0)
        run = explore_over_mavlink(sc, links, duration_s=14.0, log=lambda m: None, stop=stop)
    finally:
        for link in links:
            link.close()
        for s in (sims[0], sims[2]):
            s.stop()
    # its positions stop first (held, dropped), its heartbeat 3 s later
    assert [e[1:] for e in run.events] == [(1, "no position for more than 0.5 s: held neutral, dropped from the plan"),
                                          (1, "silent")], run.events
    assert run.samples[0] >= 10 and run.samples[2] >= 10 and run.samples[1] < run.samples[0]
    # the MAVLink fleet plans with pi-lookahead (its default), so does the in-process reference
    in_process = np.median([explore(3, 14.0, "pi-lookahead", s, sc.pi, sc.lattice, sc.truth).total_variance[-1]
                            for s in range(3)])
    assert run.total_variance[-1] < 0.8 * run.total_variance[0]
    assert run.total_variance[-1] < 1.3 * in_process, (run.total_variance[-1], in_process)
    assert not sims[0].armed and not sims[2].armed


def _tank_scenario(tmp_path, count=1, start_y=2.5, duration=20.0):
    """The thesis scenario in a 4 x 3 m tank: a vehicle at 0.5 m/s reaches a wall in seconds."""
    from hippoloc.explore.scenario import load_scenario

    text = (REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml").read_text()
    for old, new in (("size_m = [10.0, 10.0]", "size_m = [4.0, 3.0]"), ("count = 3", f"count = {count}"),
                     ("start_y_m = 9.5", f"start_y_m = {start_y}"),
                     ("start_x_range_m = [2.0, 8.0]", "start_x_range_m = [1.5, 2.5]"),
                     ("duration_s = 120.0", f"duration_s = {duration}")):
        assert old in text
        text = text.replace(old, new)
    f = tmp_path / "tank-scenario.toml"
    f.write_text(text)
    return f, load_scenario(f)


def test_the_inside_box_limit_keeps_a_setpoint_from_carrying_its_vehicle_out():
    from hippoloc.explore.mavlink_fleet import inside_box

    lo, hi = np.array([0.5, 0.5]), np.array([3.5, 2.5])
    v = np.array([0.5, -0.5, 0.1])
    assert np.allclose(inside_box([2.0, 1.5], v, lo, hi), v)                  # far from the walls: as planned
    assert np.allclose(inside_box([3.3, 0.7], v, lo, hi), [0.2, -0.2, 0.1])   # 0.2 m left within the second
    assert np.allclose(inside_box([3.6, 1.5], v, lo, hi)[:2], [-0.1, -0.5])   # beyond a side: back in
    # where it will be when the setpoint acts: 0.5 m/s toward the wall for 0.4 s leaves 0.0 m
    # of the 0.2, so no more toward it; away from the wall it changes nothing
    assert np.allclose(inside_box([3.3, 1.5], v, lo, hi, v_now=[0.5, 0.0], ahead_s=0.4)[:2], [0.0, -0.5])
    assert np.allclose(inside_box([3.3, 1.5], v, lo, hi, v_now=[-0.5, 0.0], ahead_s=0.4)[:2], [0.4, -0.5])


def test_a_domain_the_setpoints_box_does_not_fit_is_one_line_before_any_link_opens(tmp_path, capsys):
    """The margin is one planning step at the planned speed (0.5 m here): a 0.9 m domain leaves
    no box for the setpoints and is refused in one line, before the link to a vehicle that is
    not there is tried; 1.1 m leaves 0.1 m and passes the check (then fails on the missing
    vehicle: another line)."""
    from hippoloc.cli import main

    f, _ = _tank_scenario(tmp_path)
    text = f.read_text()
    for size, refused in (("[0.9, 3.0]", True), ("[1.1, 3.0]", False)):
        g = tmp_path / f"s{size[1:4]}.toml"
        g.write_text(text.replace("size_m = [4.0, 3.0]", f"size_m = {size}")
                     .replace("start_x_range_m = [1.5, 2.5]", "start_x_range_m = [0.5, 0.6]"))
        code = main(["explore", "run", str(g), "--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--wait", "0.5"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert ("not larger than twice the margin 0.5 m" in err[0]) == refused, err


@pytest.mark.parametrize("start_y,ended", [(1.5, "done"), (2.95, "outside")])
def test_exploration_over_mavlink_keeps_the_domain_less_its_margin(start_y, ended, tmp_path, capsys):
    """One vehicle-sim exploring a 4 x 3 m tank at 0.5 m/s for 10 s (the rollouts' wall cost alone
    took a vehicle out of a 4 m tank): the setpoints keep it inside the domain less its margin
    (0.5 m: a planning step at that speed), and a vehicle found outside the domain less half the
    margin (a start 5 cm from the wall) ends the run with the failsafe's exit status and
    ``ended_by`` in the summary."""
    from hippoloc.cli import main

    f, sc = _tank_scenario(tmp_path, start_y=start_y, duration=10.0)
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", start_position_m=(2.0, start_y, 0.5),
                     sample_field=sc.truth, nav="builtin", dynamics="kinematic").start()
    truth = []
    stop_sampling = []

    def sample():
        while not stop_sampling:
            truth.append(sim.p[:2].copy())
            time.sleep(0.05)

    import threading

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out = tmp_path / "summary.json"
    try:
        code = main(["explore", "run", str(f), "--mavlink", f"udpout:127.0.0.1:{port}", "--allow-unsigned",
                     "--summary-json", str(out), "--wait", "5"])
    finally:
        stop_sampling.append(True)
        th.join()
        sim.stop()
    import json

    s = json.loads(out.read_text())
    assert s["margin_m"] == pytest.approx(0.5)
    err = capsys.readouterr().err
    if ended == "done":
        assert code == 0 and s["ended_by"] == "done", (s, err)
        p = np.array(truth)
        assert len(p) > 100 and np.ptp(p[:, 0]) > 1.0                    # it explored
        # inside the domain less its margin all along (the setpoints keep a hold-off inside it)
        assert p.min() >= 0.5 and np.all(p.max(axis=0) <= np.array([3.5, 2.5])), (p.min(axis=0), p.max(axis=0))
    else:
        assert code == 4 and s["ended_by"].startswith("vehicle 1: at") and "outside the domain" in s["ended_by"], s
        assert "ended by a failsafe" in err and not sim.armed


@pytest.mark.parametrize("autopilot", ["px4", "ardusub"])
def test_follow_brings_the_vehicle_from_the_surface_corner_to_the_start(autopilot):
    """Issue 31's user sequence without a second process: the vehicle at the tank's corner at
    the surface, outside the box less its margin (the failsafe's box). follow brings it to the
    path's start in a straight line (the failsafe judging the tank meanwhile), then follows:
    the path done, the cross-track as from the start. Before, it refused to start ('bring it
    inside first'), and `command` to the start then `follow` left an ArduSub disarmed between
    the two processes (its 3 s pilot-input failsafe)."""
    path = WaypointPath(np.array([[0.8, 0.8, 0.5], [2.0, 0.8, 0.5]]), 0.3, (0.8, 0.6, 0.5), (4.0, 2.4, 1.2))
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", autopilot, start_position_m=(0.3, 0.3, 0.0), nav="builtin").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    logs, depth = [], []

    def stop():
        depth.append(sim.p.copy())
        return False

    try:
        link.wait_autopilot(5.0)
        run = follow_over_mavlink(path, default_vehicle(), link, "rhsc", "autopilot", log=logs.append, stop=stop)
    finally:
        link.close()
        sim.stop()
    s = run.summary
    assert s["ended_by"] == "done" and s["reached_end"], (s, logs)
    assert any(m.startswith("approaching the start") for m in logs) and any(m.startswith("at the start after") for m in logs), logs
    assert 1.0 < s["approach_s"] < 15.0, s
    assert s["cross_track_rms_m"] <= 0.10 and s["cross_track_max_m"] <= 0.30, s
    p = np.array(depth)
    assert p.min() >= -0.05 and np.all(p.max(axis=0) <= np.array([4.0, 2.4, 1.2])), (p.min(axis=0), p.max(axis=0))


def test_track_starts_its_reference_when_the_way_to_the_start_ends():
    """track from the corner at the surface: the way to the circle's start first, the
    reference's clock from its end (a reference that had run on during the way would be 10 s
    ahead of the vehicle)."""
    from hippoloc.control.mavlink_loop import track_over_mavlink
    from hippoloc.control.trajectories import Circle

    traj = Circle(revolutions=0.75)
    port = _port()
    # at the surface 0.9 m from the circle's start (2.8, 1.2, 0.75)
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4", start_position_m=(2.3, 0.8, 0.0), nav="builtin").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        run = track_over_mavlink(traj, default_vehicle(), link, (4.0, 2.4, 1.2), "autopilot", log=lambda m: None)
    finally:
        link.close()
        sim.stop()
    s = run.summary
    assert s["ended_by"] == "done" and s["approach_s"] > 2.0, s
    assert s["position_rms_m"] <= 0.10, s          # measured 0.023 m (from the tank's corner)


def test_simulated_localization_needs_a_simulated_vehicle_and_a_start_in_the_box():
    """Issue 18: over a real autopilot the simulated localization was made from the autopilot's
    own estimate and sent back as positions (the vehicle ran 70 m off while hippoloc reported
    centimetres); and a vehicle at the surface was 'outside the box' for the whole run, which
    ended with exit 0 and an empty summary. The first is refused before anything is armed, and
    so is a vehicle outside the tank (one at the surface is brought to the start now:
    test_follow_brings_the_vehicle_from_the_surface_corner_to_the_start)."""
    path = WaypointPath(np.array([[0.8, 0.8, 0.5], [2.6, 0.8, 0.5]]), 0.3, (0.8, 0.6, 0.5), (4.0, 2.4, 1.2))
    tank = load_tank_config(REPO / "hippoloc" / "examples" / "tank.toml")
    for kw, match in (({"report_truth": False}, "need a simulated vehicle"),
                      ({"start_position_m": (4.3, 0.6, 0.5), "nav": "builtin"}, "not starting: the vehicle at")):
        port = _port()
        sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", **{"start_position_m": (0.8, 0.6, 0.5), **kw}).start()
        link = MavlinkLink(f"udpout:127.0.0.1:{port}")
        try:
            link.wait_autopilot(5.0)
            localization = "acoustic" if "report_truth" in kw else "autopilot"
            with pytest.raises(HippolocError, match=match):
                follow_over_mavlink(path, default_vehicle(), link, "rhsc", localization, tank=tank,
                                    log=lambda m: None)
        finally:
            link.close()
            sim.stop()
        assert not [a for a in sim.mode_changes if a[1] == "GUIDED"] and not sim.armed, kw


def test_guided_is_refused_without_a_position():
    """ArduSub's Sub::set_mode: GUIDED requires a position (a stock ArduSub in a tank has none
    until positions reach its EKF); once they do, it is accepted."""
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        with pytest.raises(HippolocError, match="mode GUIDED refused by the autopilot: failed"):
            link.set_mode("setpoints")
        assert "Guided requires position" in " ".join(link.statustexts)
        link.ekf_origin = (53.4609, 9.9695, 0.0)
        for _ in range(5):
            link.send_position(int(time.time() * 1e6), sim.p, np.eye(3) * 1e-4, force=True)
            time.sleep(0.05)
        assert link.set_mode("setpoints") == "GUIDED"
    finally:
        link.close()
        sim.stop()


def test_the_sitl_study_without_a_binary_says_so():
    """studies/ardusub_sitl.py needs an ArduSub SITL binary the user built; without one it
    says so and exits 0 (the project ships and builds none)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(REPO / "studies" / "ardusub_sitl.py")], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("skipped: no ArduSub SITL binary"), out


class _LinkSeen:
    """What brake() reads of a link (the EKF's velocity report) and what it sends."""

    def __init__(self, velocity):
        self.velocity = velocity
        self.sent = []

    def send_velocity(self, v, yaw_rad=None):
        self.sent.append(np.asarray(v, float))

    def send_neutral(self):
        pass


def test_the_brake_opposes_the_dead_reckoned_velocity_bounded_and_only_while_it_is_fresh():
    """ArduSub's GUIDED loop given zero left 0.06 m/s to drag on SITL; the brake opposes the
    EKF's velocity (BRAKE_GAIN times it), caps it at BRAKE_MAX_M_S, never pushes in depth, and
    sends zero on a report older than 0.5 s (either side of the cap and of the age)."""
    g, cap = BRAKE_GAIN, BRAKE_MAX_M_S
    now = time.monotonic()
    slow = _LinkSeen((now, np.array([0.03, -0.01, 0.05])))
    assert np.allclose(brake(slow), [-0.03 * g, 0.01 * g, 0.0]) and np.allclose(slow.sent[-1], brake(slow))
    fast = _LinkSeen((now, np.array([0.3, 0.4, 0.0])))
    v = brake(fast)
    assert np.isclose(np.hypot(v[0], v[1]), cap) and np.allclose(v[:2] / cap, [-0.6, -0.8])
    assert np.isclose(brake(_LinkSeen((now, np.array([cap * 0.99 / g, 0.0, 0.0]))))[0], -cap * 0.99)
    assert np.isclose(brake(_LinkSeen((now, np.array([cap * 1.01 / g, 0.0, 0.0]))))[0], -cap)
    assert np.allclose(brake(_LinkSeen((now - 0.4, np.array([0.05, 0.0, 0.0])))), [-0.05 * g, 0, 0])
    assert np.allclose(brake(_LinkSeen((now - 0.6, np.array([0.05, 0.0, 0.0])))), 0.0)
    assert np.allclose(brake(_LinkSeen(None)), 0.0)


def test_the_brake_ends_when_the_dead_reckoned_speed_is_gone_or_at_its_limit():
    """Either side of BRAKE_DONE_M_S (a fresh EKF velocity) and of BRAKE_S; a stale or absent
    velocity brakes on to BRAKE_S (a fixed 3 s brake made an EM run on SITL worse: 0.8 -> 3.1 s
    below 0.05 m/s, braking on its drift after the speed was gone)."""
    from hippoloc.control.mavlink_loop import BRAKE_DONE_M_S, brake_done

    now = time.monotonic()
    moving = _LinkSeen((now, np.array([BRAKE_DONE_M_S * 1.1, 0.0, 0.2])))
    still = _LinkSeen((now, np.array([0.0, BRAKE_DONE_M_S * 0.9, 0.2])))    # depth does not count
    assert not brake_done(moving, 0.5) and brake_done(still, 0.5)
    assert brake_done(moving, BRAKE_S) and not brake_done(moving, BRAKE_S - 0.1)
    assert not brake_done(_LinkSeen((now - 0.6, np.zeros(3))), 1.0)    # stale: no word on the speed
    assert not brake_done(_LinkSeen(None), 1.0) and brake_done(_LinkSeen(None), BRAKE_S)


def test_rhsc_on_an_ardusub_plans_from_the_course_not_from_a_strafing_attitude():
    """A vectored ArduSub moving sideways to its heading is shown to RHSC as a HippoCampus
    along its velocity (the same world velocity, all of it surge); at rest (below
    COURSE_MIN_M_S, either side) its own attitude stands."""
    from hippoloc.control.mavlink_loop import COURSE_MIN_M_S
    from hippoloc.vehicle.attitude import euler_zyx, quat_from_euler, quat_to_rot

    x = np.zeros(13)
    x[3:7] = quat_from_euler(0.0, 0.0, np.pi)           # heading -x
    x[7:10] = (0.0, -0.3, 0.05)                          # body: to its right (world +y) and down
    x[10:13] = (0.0, 0.0, 0.4)
    xc = course_state(x)
    assert np.allclose(quat_to_rot(xc[3:7]) @ xc[7:10], quat_to_rot(x[3:7]) @ x[7:10])
    roll, pitch, yaw = euler_zyx(xc[3:7])
    assert np.isclose(yaw, np.pi / 2) and pitch < 0 and np.isclose(roll, 0.0)
    assert np.allclose(xc[8:13], 0.0) and np.isclose(xc[7], np.linalg.norm(x[7:10]))
    for speed, same in ((COURSE_MIN_M_S * 0.9, True), (COURSE_MIN_M_S * 1.1, False)):
        x[7:10] = (0.0, -speed, 0.0)
        assert np.array_equal(course_state(x), x) == same


def test_a_truth_is_measured_only_while_fresh_either_side_of_its_age_limit():
    """TRUTH_MAX_AGE_S: SIM_STATE comes at 20 Hz; a truth older than 0.2 s is a dead sensor and
    makes no measurement (the failsafe then comes lost_after_s after the loss, not later)."""
    from types import SimpleNamespace

    from hippoloc.config import GeodeticOrigin
    from hippoloc.control.mavlink_loop import TRUTH_MAX_AGE_S, _truth

    origin = GeodeticOrigin(47.0, 8.0, 400.0)
    lat, lon, alt = origin.to_geodetic([1.0, 2.0, 0.5])
    now = time.monotonic()
    for age, fresh in ((0.5 * TRUTH_MAX_AGE_S, True), (0.95 * TRUTH_MAX_AGE_S, True),
                       (1.05 * TRUTH_MAX_AGE_S, False), (3 * TRUTH_MAX_AGE_S, False)):
        link = SimpleNamespace(sim_truth=(now - age, lat, lon, alt, np.zeros(3)))
        p = _truth(link, origin, TRUTH_MAX_AGE_S)
        assert (p is not None) == fresh, age
        if fresh:
            assert np.allclose(p, [1.0, 2.0, 0.5], atol=1e-3)
    assert _truth(SimpleNamespace(sim_truth=None), origin, TRUTH_MAX_AGE_S) is None
    assert _truth(SimpleNamespace(sim_truth=(now, lat, lon, alt, np.zeros(3))), None, TRUTH_MAX_AGE_S) is None


def test_the_loop_judges_a_position_source_another_process_sends():
    """`follow` on the autopilot's position while `localize --live` (another client) feeds the
    autopilot: the loop sees those positions forwarded on its own link (ArduPilot's routing) and
    ends the following within lost_after_s + a tick when they stop, although the strict ArduSub
    keeps reporting a dead-reckoned LOCAL_POSITION_NED."""
    import threading

    path = WaypointPath(np.array([[0.8, 0.8, 0.5], [3.0, 0.8, 0.5]]), 0.3, (0.8, 0.6, 0.5), (4.0, 2.4, 1.2))
    tank = load_tank_config(REPO / "hippoloc" / "examples" / "tank.toml")
    origin = tank.geodetic
    p1, p2 = _port(), _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{p1}", "ardusub", extra_urls=(f"udpin:127.0.0.1:{p2}",),
                     start_position_m=(0.8, 0.6, 0.5)).start()
    feed_link, link = MavlinkLink(f"udpout:127.0.0.1:{p1}"), MavlinkLink(f"udpout:127.0.0.1:{p2}")
    stop_feed, when = threading.Event(), {}


    def stop():
        t0 = when.setdefault("t0", time.monotonic())
        if time.monotonic() - t0 > 3.0 and not stop_feed.is_set():
            when["stopped"] = time.monotonic()
            stop_feed.set()
        return time.monotonic() - t0 > 12.0

    threading.Thread(target=feed_true_positions, args=(sim, feed_link, origin, stop_feed, 1), daemon=True).start()
    logs = []
    try:
        link.wait_autopilot(5.0)
        time.sleep(1.5)                                  # the vehicle has fused positions
        run = follow_over_mavlink(path, default_vehicle(), link, "rhsc", "autopilot", tank=tank,
                                  log=logs.append, stop=stop)
    finally:
        stop_feed.set()
        link.close()
        feed_link.close()
        sim.stop()
    assert any("judges the position source the autopilot forwards (VISION_POSITION_ESTIMATE" in m for m in logs), logs
    assert run.ended_by == "no position for more than 0.5 s", (run.ended_by, logs)
    # lost_after_s (0.5 s) after the last position, plus ticks; 2 s of slack for a loaded
    # machine is still far below the 6 s the strict ArduSub's dead reckoning stays good (the
    # old loop, judging LOCAL_POSITION_NED, never ended at all)
    failsafe_t = run.holds[-1][0] + when["t0"]
    assert failsafe_t - when["stopped"] < 2.0, failsafe_t - when["stopped"]


def test_follow_live_on_a_synthesized_dongle_and_the_dongle_unplugged():
    """`follow --live --synthesize` in one process: the RTL-SDR's I/Q made from vehicle-sim's
    true position (em/synthesizer.py), the live RSS chain, the Localizer and RHSC, positions to
    the autopilot and setpoints on one link. The dongle unplugged mid-run (every read and
    reopen fails from then on) is a lost position: the following ends and the vehicle is held
    within 1 s of the unplug."""
    import types

    import hippoloc.em.synthesizer as synthesizer
    from hippoloc.control.commands import live_inputs
    from hippoloc.control.paths import load_path

    wpath = load_path(REPO / "hippoloc" / "examples" / "paths" / "tank-loop.toml")
    tank = load_tank_config(wpath.tank_file)
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4", start_position_m=tuple(wpath.waypoints_m[0])).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    args = types.SimpleNamespace(synthesize=True, seed=1, calibration=None, process_noise=1.0, mavlink="udp",
                                 em=True, acoustic=False)
    build = live_inputs(args, tank, lambda m: None, float(np.mean(wpath.waypoints_m[:, 2])))
    made = []

    def build_and_unplug(link_, truth_of):
        live = build(link_, truth_of)
        made.append(live)
        return live

    original = synthesizer.SynthesizedRtlSdr.__init__

    def unplugging(self, *a, **k):
        original(self, *a, **k, unplug_after_s=9.0)
        made.append(self)

    logs = []
    synthesizer.SynthesizedRtlSdr.__init__ = unplugging
    try:
        link.wait_autopilot(5.0)
        run = follow_over_mavlink(wpath, default_vehicle(), link, "rhsc", "live", tank=tank,
                                  log=lambda m: logs.append((time.monotonic(), m)), live=build_and_unplug,
                                  margin_m=max(wpath.margin_m, 0.1))
    finally:
        synthesizer.SynthesizedRtlSdr.__init__ = original
        link.close()
        sim.stop()
    dongle = next(m for m in made if isinstance(m, synthesizer.SynthesizedRtlSdr))
    live = next(m for m in made if not isinstance(m, synthesizer.SynthesizedRtlSdr))
    s = run.summary
    assert s["localization"] == "live" and s["errors_against"].startswith("the simulator's truth"), s
    assert live.estimates > 50                        # the live chain made the positions
    # how far they could be trusted, beside the errors: every estimate counted by its state
    assert sum(s["estimates_by_integrity"].values()) == live.estimates, s
    assert 0.0 < s["estimates_ok_share"] <= 1.0 and s["estimates_ok_share"] == (
        s["estimates_by_integrity"].get("ok", 0) / live.estimates), s
    assert s["localization_rms_m"] < 0.2 and s["cross_track_rms_m"] < 0.15, s
    assert s["ended_by"].startswith("no position"), s
    held = [t for t, m in logs if m.startswith("failsafe: no position")]
    assert held and 0 < held[0] - dongle.unplug_at < 1.0, (held, dongle.unplug_at)


@pytest.mark.parametrize("extra, said", [
    ([], "--live commands a vehicle: give it --mavlink URL"),
    (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--localization", "em"],
     "--live runs hippoloc's live localization; --localization em"),
])
def test_follow_live_refusals_are_one_line(extra, said, capsys):
    from hippoloc.cli import main

    path = REPO / "hippoloc" / "examples" / "paths" / "tank-loop.toml"
    assert main(["follow", str(path), "--live", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err


@pytest.mark.parametrize("autopilot", ["px4", "ardusub"])
def test_wait_armed_arms_nothing_follows_once_the_operator_arms_and_ends_on_a_disarm(autopilot):
    """The arming gate of a boot-time service (follow --wait-armed): the loop localizes and
    sends positions but neither arms nor sets the mode; the operator arms from another client
    (a ground station on a second link); the loop sets the mode and follows; the operator's
    disarm ends it. Without the operator it arms nothing, ever, and ends when stopped."""
    import threading

    path = WaypointPath(np.array([[0.8, 0.8, 0.5], [3.0, 0.8, 0.5]]), 0.3, (0.8, 0.7, 0.5), (4.0, 2.4, 1.2))
    tank = load_tank_config(REPO / "hippoloc" / "examples" / "tank.toml")
    p1, p2 = _port(), _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{p1}", autopilot, start_position_m=(0.8, 0.7, 0.5),
                     extra_urls=(f"udpin:127.0.0.1:{p2}",)).start()
    link, operator = MavlinkLink(f"udpout:127.0.0.1:{p1}"), MavlinkLink(f"udpout:127.0.0.1:{p2}")
    logs, out, stopping = [], {}, threading.Event()
    try:
        link.wait_autopilot(5.0), operator.wait_autopilot(5.0)
        th = threading.Thread(target=lambda: out.setdefault("run", follow_over_mavlink(
            path, default_vehicle(), link, "rhsc", "em", tank=tank, log=logs.append, stop=stopping.is_set,
            wait_armed=True)))
        th.start()
        deadline = time.monotonic() + 20
        while not any(m.startswith("waiting for the operator") for m in logs) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.5)                       # waiting: positions sent, nothing armed, nothing moved
        assert not sim.armed and sim.mode not in ("GUIDED", "OFFBOARD"), (sim.armed, sim.mode)
        assert np.allclose(sim.p, (0.8, 0.7, 0.5), atol=0.02), sim.p
        assert operator.arm(True)             # the operator arms
        while np.linalg.norm(sim.p[:2] - (0.8, 0.7)) < 0.3 and time.monotonic() < deadline + 20:
            time.sleep(0.1)
        assert sim.mode in ("GUIDED", "OFFBOARD") and sim.p[0] > 1.0, (sim.mode, sim.p)   # following
        assert operator.arm(False)            # the operator disarms
        th.join(10)
        assert not th.is_alive()
        run = out["run"]
        assert run.ended_by == "disarmed by the operator", run.ended_by
        assert run.summary["reached_end"] is False
        # the same gate without an operator: stopped after 1.5 s, never armed
        logs.clear()
        th = threading.Thread(target=lambda: out.update(run2=follow_over_mavlink(
            path, default_vehicle(), link, "rhsc", "em", tank=tank, log=logs.append,
            stop=lambda: any(m.startswith("waiting") for m in logs) and time.sleep(1.5) is None,
            wait_armed=True)))
        th.start()
        th.join(30)
        assert not sim.armed and out["run2"].t_s == [] and "stopped before the vehicle was armed" in logs
    finally:
        stopping.set()
        link.close(), operator.close()
        sim.stop()


def test_ardusubs_velocity_is_slowed_while_its_heading_lags_the_one_sent():
    """A HippoCampus pushes only along its nose and ArduSub slews its heading at 60 deg/s: the
    setpoint's horizontal speed is cut by the cosine of the heading still to turn, never below
    TURN_SPEED_MIN, and not at all once the heading is there (or for the vertical part)."""
    from hippoloc.control.mavlink_loop import TURN_SPEED_MIN, turning_speed
    from hippoloc.vehicle.attitude import quat_from_euler
    from hippoloc.vehicle.dynamics import rest_state

    x = rest_state(np.array([1.0, 1.0, 0.5]))
    v = np.array([0.3, 0.0, 0.05])
    for heading_deg, factor in [(0, 1.0), (30, np.cos(np.radians(30))), (60, 0.5),
                                (70, max(np.cos(np.radians(70)), TURN_SPEED_MIN)), (90, TURN_SPEED_MIN),
                                (180, TURN_SPEED_MIN), (-60, 0.5)]:
        x[3:7] = quat_from_euler(0.0, 0.0, np.radians(heading_deg))
        out = turning_speed(v, 0.0, x)
        assert np.allclose(out[:2], v[:2] * factor) and out[2] == v[2], (heading_deg, out)
    x[3:7] = quat_from_euler(0.0, 0.0, np.radians(179))
    assert np.allclose(turning_speed(v, np.radians(-179), x)[:2], v[:2] * np.cos(np.radians(2)))   # across +-pi


@pytest.mark.parametrize("autopilot", ["px4", "ardusub"])
def test_follow_ended_by_a_failsafe_exits_4_with_its_summary(autopilot, tmp_path, capsys):
    """`hippoloc follow --mavlink` whose position source dies mid-path (issue 30): the run is
    not a path completed. It exits FAILSAFE_EXIT (4) with one line naming the failsafe and writes
    its summary with ``ended_by``; the same run left to finish exits 0 (test_service's)."""
    import json
    import threading

    from hippoloc.cli import main
    from hippoloc.control.commands import FAILSAFE_EXIT

    path = tmp_path / "p.toml"
    path.write_text(f'format_version = 1\nname = "p"\nspeed_m_s = 0.3\nstart_m = [0.8, 0.6, 0.5]\n'
                    f'[domain]\ntank = "{REPO / "hippoloc" / "examples" / "tank.toml"}"\nmargin_m = 0.2\n'
                    '[[waypoint]]\nposition_m = [0.8, 0.8, 0.5]\n[[waypoint]]\nposition_m = [3.2, 0.8, 0.5]\n')
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", autopilot, start_position_m=(0.8, 0.6, 0.5)).start()
    # the position source (the simulator's truth, --localization em) dies once following has begun
    drop = threading.Timer(6.0, lambda: setattr(sim, "report_truth", False))
    drop.start()
    try:
        code = main(["follow", str(path), "--mavlink", f"udpout:127.0.0.1:{port}", "--localization", "em",
                     "--summary-json", str(tmp_path / "s.json")])
    finally:
        drop.cancel()
        sim.stop()
    err = capsys.readouterr().err
    assert code == FAILSAFE_EXIT, err
    assert sum("ended by a failsafe: no position" in ln for ln in err.splitlines()) == 1, err
    s = json.loads((tmp_path / "s.json").read_text())
    # the summary names the autopilot family as the heartbeat reports it (ArduSub: "ardupilot")
    assert s["ended_by"].startswith("no position"), s
    assert s["autopilot"] == {"px4": "px4", "ardusub": "ardupilot"}[autopilot], s


def test_follow_on_the_autopilots_position_is_scored_against_a_simulators_truth(tmp_path, capsys):
    """Issue 31: with the default --localization autopilot, follow's summary was scored against
    the autopilot's own estimate on SITL, contrary to docs/control.md. The path's tank places
    the simulator's truth (SIM_STATE) now (its geodetic origin, sent as the autopilot's EKF
    origin, as localize --live beside the loop sends it)."""
    import json

    from hippoloc.cli import main

    path = tmp_path / "p.toml"
    path.write_text(f'format_version = 1\nname = "p"\nspeed_m_s = 0.3\nstart_m = [0.8, 0.6, 0.5]\n'
                    f'[domain]\ntank = "{REPO / "hippoloc" / "examples" / "tank.toml"}"\nmargin_m = 0.2\n'
                    '[[waypoint]]\nposition_m = [0.8, 0.8, 0.5]\n[[waypoint]]\nposition_m = [2.0, 0.8, 0.5]\n')
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", start_position_m=(0.8, 0.6, 0.5), nav="builtin").start()
    try:
        code = main(["follow", str(path), "--mavlink", f"udpout:127.0.0.1:{port}", "--allow-unsigned",
                     "--summary-json", str(tmp_path / "s.json")])
    finally:
        sim.stop()
    err = capsys.readouterr().err
    assert code == 0, err
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["localization"] == "autopilot" and s["errors_against"] == "the simulator's truth (SIM_STATE)", s


def test_the_loop_ends_when_its_arming_is_not_confirmed_or_undone():
    """The loop arms on the acknowledgement's word (it cannot wait out ArduSub's 1 Hz heartbeat
    with no positions going out) and then judges by the heartbeat: not armed within
    ARM_CONFIRM_S of the accepted arming, or disarmed after it said armed, ends the run
    (issue 32: an ACCEPTED ack let a mission go on with a disarmed vehicle). Both sides of the
    confirmation's time, with a link whose heartbeat state the test sets."""
    from types import SimpleNamespace

    from hippoloc.control.mavlink_loop import OuterLoop
    from hippoloc.drivers.mavlink_link import ARM_CONFIRM_S

    loop = OuterLoop.__new__(OuterLoop)
    loop.link = SimpleNamespace(armed=False, autopilot_alive=True)
    loop.armed_at, loop.arm_confirmed = 100.0, False
    assert loop._armed_problem(100.0 + ARM_CONFIRM_S - 0.01) is None            # still waiting for it
    assert "did not say armed" in loop._armed_problem(100.0 + ARM_CONFIRM_S + 0.01)
    loop.link.armed = True
    assert loop._armed_problem(100.0 + ARM_CONFIRM_S + 0.01) is None and loop.arm_confirmed
    loop.link.armed = False
    assert "the vehicle disarmed" in loop._armed_problem(200.0)
    loop.link.autopilot_alive = False                  # a silent autopilot is the silence failsafe's
    assert loop._armed_problem(200.0) is None
    loop.armed_at = None                               # the operator armed it (wait_armed): not this check
    loop.link.autopilot_alive = True
    assert loop._armed_problem(200.0) is None


def test_the_summary_says_how_many_live_estimates_were_trusted():
    """A live localization's estimates by state and the share ok in the summary; nothing of
    the kind for a position the loop did not make (the autopilot's, a simulated feed)."""
    from hippoloc.control.mavlink_loop import LinkRun, integrity_summary

    assert integrity_summary(LinkRun()) == {}
    s = integrity_summary(LinkRun(integrity={"ok": 30, "degraded": 9, "lost": 1}))
    assert s == {"estimates_by_integrity": {"ok": 30, "degraded": 9, "lost": 1}, "estimates_ok_share": 0.75,
                 "integrity": "not held"}


@pytest.mark.parametrize("ok, degraded, code", [(91, 9, 0), (89, 11, 3)])
def test_a_completed_path_on_positions_whose_integrity_did_not_hold_exits_3(monkeypatch, tmp_path, ok, degraded, code):
    """follow/track over MAVLink: a completed path exits 0 only when the live localization's
    integrity held (at most replay's 10 % of the estimates degraded or lost: 9 % holds, 11 %
    does not); else INTEGRITY_EXIT (3) with one line saying how much and why, the summary
    written with its verdict (the boot service does not take it for success, test_service)."""
    import json
    from types import SimpleNamespace

    from hippoloc.control import commands
    from hippoloc.control.mavlink_loop import LinkRun, integrity_summary

    run = LinkRun()
    run.integrity = {"ok": ok, "degraded": degraded}
    run.integrity_reasons = {"disagrees with a fix from the last measurements": degraded}
    run.summary = {"ended_by": "done", **integrity_summary(run)}
    assert run.summary["integrity"] == ("held" if code == 0 else "not held")

    class Link:
        def wait_autopilot(self, wait):
            return "px4"

        def close(self):
            pass

    monkeypatch.setattr(commands, "_connect", lambda args, log: Link())
    lines = []
    args = SimpleNamespace(wait=1.0, mavlink="udpout:127.0.0.1:1", summary_json=str(tmp_path / "s.json"))
    got = commands._over_link(args, lines.append, "follow p", lambda link: run)
    assert got == code
    verdict = [ln for ln in lines if ln.startswith("hippoloc: integrity not held")]
    assert len(verdict) == (code == 3)
    if verdict:
        assert "11 % of the live estimates" in verdict[0] and "disagrees with a fix" in verdict[0]
    assert json.loads((tmp_path / "s.json").read_text())["integrity"] == run.summary["integrity"]
