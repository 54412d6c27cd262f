"""Controllers closed over the in-process simulator: geometric tracking of the circle, a
waypoint, RHSC and ALOS on the thesis' Table 2.1 path (ideal and realistic, a few seeds), the
solver against SLSQP, path and trajectory files' errors, and the track/follow commands."""

import json

import numpy as np
import pytest

from hippoloc.cli import main
from hippoloc.control.closed_loop import Scenario, Sensing, follow, start_state, track
from hippoloc.control.paths import THESIS_TABLE_2_1, WaypointPath, load_path
from hippoloc.control.trajectories import Circle, load_trajectory_csv
from hippoloc.errors import HippolocError
from hippoloc.vehicle import default_vehicle

from conftest import REPO

PATHS = REPO / "hippoloc" / "examples" / "paths"
TABLE = PATHS / "thesis-table-2.1.toml"


def test_circle_of_eq_2_25_is_tracked_within_the_issue_bounds():
    res = track(Circle(), default_vehicle())
    s = res.summary
    assert s["roll_rms_deg"] <= 2.0 and s["depth_rms_m"] <= 0.02 and s["position_rms_m"] <= 0.05
    # with noisy fixes (5 cm, 10 Hz) fused with the vehicle's velocity it still holds the depth
    noisy = track(Circle(), default_vehicle(), Sensing.parse("noise:0.05"), seed=1).summary
    assert noisy["position_rms_m"] <= 0.05 and noisy["depth_rms_m"] <= 0.03


def test_waypoint_mode_reaches_a_waypoint_and_stays():
    from hippoloc.vehicle.simulator import VehicleSimulator
    from hippoloc.control.geometric import GeometricController

    p = default_vehicle()
    ctrl = GeometricController(p)
    sim = VehicleSimulator(p, start_state(WaypointPath(np.array([[2.0, 1.0, 0.6], [3.0, 1.0, 0.6]]), start_m=(1.0, 1.0, 0.5))))
    wp = np.array([2.0, 1.4, 0.7])
    dist = []
    for _ in range(1500):
        sim.step(ctrl.waypoint(sim.x[0], wp), 0.01)
        dist.append(np.linalg.norm(sim.x[0, :3] - wp))
    assert max(dist[-300:]) < 0.05


def test_rhsc_ideal_follows_table_2_1():
    path = load_path(TABLE)
    np.testing.assert_array_equal(path.waypoints_m, THESIS_TABLE_2_1)
    s = follow(path, default_vehicle(), "rhsc", Scenario.named("ideal")).summary
    assert s["reached_end"] and s["cross_track_rms_m"] <= 0.03 and s["cross_track_max_m"] <= 0.2


def test_rhsc_realistic_beats_alos_on_the_same_seeds():
    """The 20-seed study is studies/path_following.py; this is its seeded miniature."""
    path = load_path(TABLE)
    rhsc = [follow(path, default_vehicle(), "rhsc", Scenario.named("realistic"), seed=s).summary for s in (0, 1, 2)]
    alos = [follow(path, default_vehicle(), "alos", Scenario.named("realistic"), seed=s).summary for s in (0, 1, 2)]
    for s in rhsc:
        assert s["reached_end"] and s["cross_track_rms_m"] <= 0.10 and s["cross_track_max_m"] <= 0.3
    assert np.mean([s["cross_track_rms_m"] for s in rhsc]) < np.mean([s["cross_track_rms_m"] for s in alos])
    assert all(s["reached_end"] for s in alos)


def test_the_gauss_newton_solver_matches_slsqp_on_the_same_problem():
    from hippoloc.control.rhsc import RHSC, RHSCSettings

    path = load_path(TABLE)
    from hippoloc.vehicle.attitude import quat_from_euler

    x0 = start_state(path)                  # cruising along segment AB, 0.4 m off it, 0.2 m deep
    x0[:3] = (5.0, 4.6, 0.2)
    x0[3:7] = quat_from_euler(0.0, 0.0, np.pi / 4)
    x0[7] = 0.5
    costs = {}
    for solver in ("gn", "slsqp"):
        ctrl = RHSC(default_vehicle(), path, RHSCSettings(solver=solver, torque_limit_nm=0.5, max_iterations=20))
        U, _ = ctrl.solve(x0)
        assert np.all(np.abs(U) <= 0.5 + 1e-9)
        r = ctrl.rollout_residuals(x0, U[None])[0]
        costs[solver] = r @ r
    zero = RHSC(default_vehicle(), path).rollout_residuals(x0, np.zeros((1, 8, 2)))[0]
    assert costs["gn"] < 0.9 * (zero @ zero)
    assert costs["gn"] <= 1.05 * costs["slsqp"]


def _path_file(tmp_path, body, head='format_version = 1\n[domain]\nsize_m = [20.0, 12.0, 10.0]\n'):
    f = tmp_path / "p.toml"
    f.write_text(head + body)
    return f


WP = '[[waypoint]]\nposition_m = [{}]\n'


@pytest.mark.parametrize("body, message", [
    (WP.format("1, 1, 1") + WP.format("1, 1, 1"), "waypoint[1].position_m: repeats the previous waypoint"),
    (WP.format("1, 1, 1") + WP.format("25, 1, 1"), "waypoint[1].position_m: [25.0, 1.0, 1.0] is outside the tank box"),
    (WP.format("1, 1, 1") + WP.format("nan, 1, 1"), "waypoint[1].position_m: expected a finite number"),
    (WP.format("1, 1, 1"), "waypoint: a path needs at least 2 waypoints"),
    (WP.format("1, 1, 1") + WP.format("2, 1, 1") + "speed_mps = 1\n", "waypoint[1].speed_mps: unknown key"),
    (WP.format("1, 1, 1") + WP.format("2, 1, 1").replace("position_m", "position_mm"), "waypoint[1].position_m: missing (required)"),
])
def test_bad_path_files_are_one_line(tmp_path, body, message):
    f = _path_file(tmp_path, body)
    with pytest.raises(HippolocError) as exc:
        load_path(f)
    assert str(exc.value).startswith(f"{f}: {message}"), str(exc.value)


def test_path_file_speed_domain_and_tank(tmp_path):
    body = WP.format("1, 1, 1") + WP.format("2, 1, 1")
    with pytest.raises(HippolocError, match="speed_m_s: 5 m/s is outside 0.01-2 m/s"):
        load_path(_path_file(tmp_path, body, head='format_version = 1\nspeed_m_s = 5.0\n[domain]\nsize_m = [20.0, 12.0, 10.0]\n'))
    with pytest.raises(HippolocError, match="domain: missing table"):
        load_path(_path_file(tmp_path, body, head="format_version = 1\n"))
    loop = load_path(PATHS / "tank-loop.toml")       # the domain from a tank config
    assert loop.domain_m == (4.0, 2.4, 1.2)


def test_trajectory_csv_is_checked(tmp_path):
    f = tmp_path / "t.csv"
    rows = "\n".join(f"{t},{1 + 0.1 * t},1,0.5" for t in range(8))
    f.write_text("t,x,y,z\n" + rows + "\n")
    traj = load_trajectory_csv(f)
    assert traj.duration_s == 7 and np.allclose(traj.position(3.0), [1.3, 1, 0.5])
    for text, message in [("t,x,y\n", "header is 't,x,y'"),
                          ("t,x,y,z\n0,1,1,1\n0,1,1,1\n" + rows, "line 3: times must increase strictly"),
                          ("t,x,y,z\n0,1,inf,1\n", "line 2: a value is not finite"),
                          ("t,x,y,z\n0,1,1,1\n1,1,1,1\n", "2 points: a trajectory needs at least 6"),
                          ("t,x,y,z\n0,1,a,1\n", "line 2: not a number")]:
        f.write_text(text)
        with pytest.raises(HippolocError, match=message):
            load_trajectory_csv(f)


def test_track_and_follow_commands(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["track", "circle", "--revolutions", "0.5", "--summary-json", str(out), "--out", str(tmp_path / "r.csv")]) == 0
    s = json.loads(out.read_text())
    assert s["position_rms_m"] <= 0.05 and s["localization"] == "ideal"
    rows = np.loadtxt(tmp_path / "r.csv", delimiter=",", skiprows=1)
    assert rows.shape[1] == 25 and rows[-1, 0] == pytest.approx(4.0)
    loop = tmp_path / "f.json"
    assert main(["follow", str(PATHS / "tank-loop.toml"), "--summary-json", str(loop)]) == 0
    s = json.loads(loop.read_text())
    assert s["reached_end"] and s["cross_track_rms_m"] < 0.1
    capsys.readouterr()
    for argv, message in [(["follow", str(tmp_path / "none.toml")], "path file not found"),
                          (["track", "circle", "--mavlink", "udpout:127.0.0.1:1", "--plot", str(tmp_path / "x.png")], "--mavlink: --out and --plot are for the in-process simulator"),
                          (["track", "circle", "--localization", "gps"], "--localization 'gps': expected ideal, noise:SIGMA, em, acoustic or fused"),
                          (["track", "circle", "--localization", "noise:-1"], "noise:SIGMA needs a SIGMA in m, > 0 and <= 10"),
                          (["track", "circle", "--vehicle", str(tmp_path / "v.toml")], "vehicle file not found")]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "none.json").exists()


def test_circle_with_hippolocs_own_localization_in_the_loop():
    """TDOAs of the example tank's schedule (and RSS readings) made online from the true
    position, fused by the Localizer's constant-velocity EKF with a depth sensor: the
    controller sees only the estimate and its velocity."""
    ac = track(Circle(), default_vehicle(), Sensing.parse("acoustic"), seed=1)
    e = np.linalg.norm(ac.measured_m - ac.states[:, :3], axis=1)
    assert np.sqrt(np.mean(e ** 2)) < 0.03                        # the localization itself
    assert ac.summary["position_rms_m"] < 0.07 and ac.summary["depth_rms_m"] < 0.03
    em = track(Circle(), default_vehicle(), Sensing.parse("em"), seed=1).summary
    assert em["position_rms_m"] < 0.15 and em["depth_rms_m"] < 0.03


def test_realistic_follow_on_hippolocs_own_localization_in_the_example_tank():
    from hippoloc.config import load_tank_config

    path = load_path(PATHS / "tank-loop.toml")
    tank = load_tank_config(path.tank_file)
    for kind in ("em", "acoustic"):
        s = follow(path, default_vehicle(), "rhsc", Scenario.named("realistic"), seed=2,
                   localization=kind, tank=tank).summary
        assert s["reached_end"] and s["cross_track_rms_m"] < 0.1 and s["localization"] == kind, s


def test_bad_numbers_on_the_command_line_are_one_line_before_any_work(tmp_path, capsys):
    for argv, message in [(["track", "circle", "--radius", "nan"], "--radius must be a finite number from 0.01 to 100 m"),
                          (["track", "circle", "--revolutions", "inf"], "--revolutions must be a finite number from 0.001 to 1000"),
                          (["track", "circle", "--seed", "-1"], "--seed must be >= 0, got -1"),
                          (["follow", str(TABLE), "--seed", "-3"], "--seed must be >= 0, got -3"),
                          (["vehicle-sim", "--seed", "-1"], "--seed must be >= 0"),
                          (["explore", "run", str(REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"),
                            "--duration", "-5"], "--duration must be finite and > 0"),
                          (["explore", "campaign", str(REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"),
                            "--out", str(tmp_path / "c"), "--workers", "0"], "--workers must be >= 1")]:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("margin, message", [("-1.0", "domain.margin_m: -1.0 m: expected >= 0"),
                                             ("6.0", "domain.margin_m: 6.0 m: expected >= 0 and below half")])
def test_a_path_margin_must_leave_a_domain(tmp_path, margin, message):
    f = _path_file(tmp_path, WP.format("1, 1, 1") + WP.format("2, 1, 1"),
                   head=f"format_version = 1\n[domain]\nsize_m = [20.0, 12.0, 10.0]\nmargin_m = {margin}\n")
    with pytest.raises(HippolocError, match=message):
        load_path(f)


def _circle_behind_a_weak_velocity_loop(integral: bool, delivered: float = 0.67, t_end: float = 16.0):
    """ArduSub's velocity command on `track circle` (the reference ahead by LEAD_S, the bounded
    proportional correction, with or without the path-frame integral), flown by a point whose
    velocity is ``delivered`` times the command after a 0.3 s first-order lag (ArduSub SITL
    delivers about 0.67 of a turning setpoint), from rest at the reference's start. Returns
    the horizontal errors (m) every 0.05 s from 2 s on (the track summary's count)."""
    from hippoloc.control.mavlink_loop import LEAD_S, PathFrameIntegral, bounded_correction

    traj, dt = Circle(revolutions=2.0), 0.01
    p, v = traj.position(0.0).copy(), np.zeros(3)
    pi = PathFrameIntegral()
    errors = []
    for k in range(int(t_end / dt)):
        t = k * dt
        r, _ = traj.derivatives(t)
        ra, _ = traj.derivatives(t + LEAD_S)
        cmd = ra[1] + bounded_correction(p, r[0]) + (pi.correction(t, p, r[0], r[1]) if integral else 0.0)
        v += (delivered * cmd - v) * dt / 0.3
        p = p + v * dt
        if t >= 2.0 and k % 5 == 0:
            errors.append(float(np.hypot(*(p - r[0])[:2])))
    return np.array(errors)


def test_the_path_frame_integral_removes_the_lag_a_weak_velocity_loop_leaves():
    """On ArduSub SITL the proportional correction alone left `track circle` 0.136-0.139 m off
    (along the track); the integral summed along and across the path took it to 0.05-0.06 m. A
    plant of another form (a point with a 0.67 gain, not vehicle-sim, not SITL): the steady
    error of the second revolution falls from 10.9 cm to 0.6 cm (measured), and a velocity loop
    with no deficit keeps what it had (1.9 cm without, 0.7 cm with)."""
    weak_p, weak_pi = (_circle_behind_a_weak_velocity_loop(i) for i in (False, True))
    second = slice(len(weak_p) // 2, None)
    assert np.sqrt(np.mean(weak_p[second] ** 2)) > 0.06, weak_p[second].mean()
    assert np.sqrt(np.mean(weak_pi[second] ** 2)) < 0.02, weak_pi[second].mean()
    full_p, full_pi = (_circle_behind_a_weak_velocity_loop(i, delivered=1.0) for i in (False, True))
    assert np.sqrt(np.mean(full_pi ** 2)) <= np.sqrt(np.mean(full_p ** 2)) + 0.01


def test_the_path_frame_integral_waits_for_the_start_and_is_bounded():
    from hippoloc.control.mavlink_loop import CORRECTION_MAX_M_S, PathFrameIntegral

    pi = PathFrameIntegral()
    r, v_ref = np.array([1.0, 1.0, 0.5]), np.array([0.5, 0.0, 0.0])
    behind = r - np.array([0.2, 0.0, 0.0])          # 0.2 m behind, along +x
    assert not np.any([pi.correction(t, behind, r, v_ref) for t in np.arange(0.0, pi.after_s, 0.1)])
    c = [pi.correction(pi.after_s + t, behind, r, v_ref) for t in np.arange(0.0, 30.0, 0.1)]
    assert c[5][0] > 0 and abs(c[5][1]) < 1e-12        # forward, along the reference's velocity
    assert max(np.abs(c[-1])) == pytest.approx(CORRECTION_MAX_M_S)     # held at the bound
    assert not np.any(pi.correction(40.0, behind, r, np.zeros(3)))    # a reference at rest: nothing
