"""The vehicle model: the compiled right-hand side against its matrix form, the invariants of
the integrator, thrusters and allocation, flatness open loop, and the vehicle file's errors."""

import numpy as np
import pytest

from hippoloc.errors import HippolocError
from hippoloc.vehicle import default_vehicle, load_vehicle
from hippoloc.vehicle.attitude import euler_zyx, quat_from_euler, quat_to_rot, rot_to_quat
from hippoloc.vehicle.dynamics import QUAT, Dynamics, rest_state
from hippoloc.vehicle.integrate import rk4_step
from hippoloc.vehicle.simulator import SimulationDiverged, VehicleSimulator
from hippoloc.vehicle.thrusters import Thrusters

from conftest import REPO

VEHICLE = REPO / "hippoloc" / "examples" / "vehicle.toml"


def _random_states(rng, k):
    x = rng.standard_normal((k, 13))
    x[:, QUAT] /= np.linalg.norm(x[:, QUAT], axis=1, keepdims=True)
    return x


@pytest.mark.parametrize("coriolis", [True, False])
def test_compiled_rhs_equals_the_matrix_form(coriolis):
    rng = np.random.default_rng(3)
    p = default_vehicle().replace(added_mass_coriolis=coriolis, buoyancy_offset=0.03,
                                  damping_linear_translation=(1.0, 2.0, 3.0), damping_linear_rotation=(1e-3, 2e-3, 3e-3))
    d = Dynamics(p)
    x, tau = _random_states(rng, 50), rng.standard_normal((50, 6))
    np.testing.assert_allclose(d.rhs(x, tau), d.rhs_reference(x, tau), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.rhs(x[0], tau[0]), d.rhs_reference(x[0], tau[0]), rtol=1e-12, atol=1e-12)


def test_rotations_round_trip():
    q = quat_from_euler(np.array([0.3, -2.0]), np.array([-0.2, 1.2]), np.array([1.0, 3.0]))
    np.testing.assert_allclose(euler_zyx(q), [[0.3, -0.2, 1.0], [-2.0, 1.2, 3.0]], atol=1e-12)
    np.testing.assert_allclose(quat_to_rot(rot_to_quat(quat_to_rot(q))), quat_to_rot(q), atol=1e-12)


def test_energy_decays_without_thrust_and_the_quaternion_stays_unit():
    """C_RB and C_A are skew-symmetric: without thrust the kinetic energy can only fall."""
    x = rest_state((1, 1, 1), quat_from_euler(0.4, -0.3, 1.0))
    x[7:] = [0.6, 0.3, -0.2, 2.0, -1.0, 1.5]
    sim = VehicleSimulator(default_vehicle(), x)
    e = [sim.dynamics.kinetic_energy(sim.x)[0]]
    for _ in range(500):
        sim.step(np.zeros(4), 0.01)
        e.append(sim.dynamics.kinetic_energy(sim.x)[0])
    assert np.all(np.diff(e) <= 1e-12) and e[-1] < 0.2 * e[0]
    # RK4 alone (no renormalisation) keeps |q| = 1 to 1e-6 over those 5 s of tumbling
    d = Dynamics(default_vehicle())
    y = x.copy()
    for _ in range(500):
        y = rk4_step(lambda s: d.rhs(s, np.zeros(6)), y, 0.01)
    assert abs(np.linalg.norm(y[QUAT]) - 1) < 1e-6


@pytest.mark.parametrize("damping", ["quadratic", "linear"])
def test_a_thrust_step_settles_at_the_force_balance_speed_without_drift(damping):
    p = default_vehicle()
    if damping == "linear":
        p = p.replace(damping_linear_translation=(3.0, 9.0, 9.0), damping_quadratic_translation=(0.0, 0.0, 0.0))
    sim = VehicleSimulator(p, rest_state((1, 1, 1)))
    for _ in range(2000):
        sim.step(np.array([2.0, 0, 0, 0]), 0.01)
    expect = np.sqrt(2.0 / 5.39) if damping == "quadratic" else 2.0 / 3.0
    assert sim.x[0, 7] == pytest.approx(expect, rel=1e-4)
    # symmetric thrusters: no sway, heave, rotation, nothing off the x axis
    assert np.all(sim.x[0, [1, 2]] == 1.0) and np.all(sim.x[0, 8:] == 0.0)


def test_buoyancy_offset_rises_at_its_terminal_speed():
    p = default_vehicle().replace(buoyancy_offset=0.01)
    sim = VehicleSimulator(p, rest_state((1, 1, 2)))
    for _ in range(2500):
        sim.step(np.zeros(4), 0.01)
    w_terminal = np.sqrt(0.01 * 1.47 * 9.81 / 17.36)
    assert sim.x[0, 9] == pytest.approx(-w_terminal, rel=1e-3) and sim.x[0, 2] < 2


def test_a_batch_steps_like_each_state_alone():
    rng = np.random.default_rng(5)
    x = _random_states(rng, 4) * 0.3
    x[:, QUAT] = quat_from_euler(*rng.uniform(-1, 1, (3, 4)))
    u = rng.uniform(-1, 1, (4, 4))
    batch = VehicleSimulator(default_vehicle(), x)
    batch.step(u, 0.01)
    for k in range(4):
        one = VehicleSimulator(default_vehicle(), x[k])
        one.step(u[k], 0.01)
        np.testing.assert_allclose(batch.x[k], one.x[0], rtol=1e-12, atol=1e-14)


def test_allocation_keeps_the_torques_first_and_every_thruster_in_its_limit():
    p = default_vehicle()
    th = Thrusters(p)
    f, sat = th.allocate(np.array([[2.0, 0.01, 0.05, -0.03], [100.0, 0.0, 0.2, 0.0], [0.0, 0.0, 50.0, 50.0]]))
    np.testing.assert_allclose(th.A @ f[0], [2.0, 0.01, 0.05, -0.03], atol=1e-12)   # feasible: exact
    assert not sat[0] and sat[1] and sat[2]
    assert np.all(np.abs(f) <= p.max_thrust_n + 1e-12)
    w1 = th.A @ f[1]
    assert w1[2] == pytest.approx(0.2) and w1[0] < 100.0      # collective cut, the pitch torque kept
    w2 = th.A @ f[2]
    assert w2[2] == pytest.approx(w2[3]) and w2[2] < 50       # scaled down together: direction kept
    assert p.rev_s(p.thrust_n(30.0)) == pytest.approx(30.0) and p.max_thrust_n == pytest.approx(12.8549)


def test_a_non_finite_state_stops_the_simulation_with_one_clear_message():
    sim = VehicleSimulator(default_vehicle(), rest_state((1, 1, 1)))
    with pytest.raises(SimulationDiverged, match=r"simulation diverged at t = 0.01 s: a non-finite state"):
        sim.step(np.array([np.nan, 0, 0, 0]), 0.01)


def test_flatness_inputs_open_loop_reproduce_the_trajectory():
    """Eqs. 2.11-2.19 are exact under the thesis' assumptions (isotropic added mass and linear
    damping, instant thrusters): open loop the vehicle stays on the circle; the real,
    anisotropic vehicle drifts off slowly."""
    from hippoloc.control.flatness import Flatness
    from hippoloc.control.trajectories import Circle, FigureEight

    p = default_vehicle()
    iso = p.replace(added_mass_translation_kg=(1.11,) * 3, damping_quadratic_translation=(0.0,) * 3,
                    damping_linear_translation=(3.0,) * 3, thruster_time_constant_s=0.0)
    for traj in (Circle(), FigureEight()):
        fl = Flatness(iso)
        sim = VehicleSimulator(iso, fl.state(traj, 0.0))
        err = []
        for k in range(300):
            sim.step(fl.inputs(traj, k * 0.01 + 0.005), 0.01)
            err.append(np.linalg.norm(sim.x[0, :3] - traj.position((k + 1) * 0.01)))
        assert max(err) < 1e-5
    fl = Flatness(p)
    sim = VehicleSimulator(p, fl.state(Circle(), 0.0))
    for k in range(100):
        sim.step(fl.inputs(Circle(), k * 0.01 + 0.005), 0.01)
    assert np.linalg.norm(sim.x[0, :3] - Circle().position(1.0)) < 0.06


def _vehicle_file(tmp_path, text):
    f = tmp_path / "v.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize("change, message", [
    (("mass_kg = 1.47", "mass_kg = 1470"), "rigid_body.mass_kg: 1470 kg is outside 0.1-500 kg: a micro underwater vehicle weighs 0.1-500 kg (grams?"),
    (("mass_kg = 1.47", "mass_kg = -1"), "rigid_body.mass_kg: -1 kg is outside 0.1-500 kg"),
    (("radius_m = 0.097", "radius_m = 97"), "thrusters.radius_m: 97.0 m is implausible (millimetres?"),
    (("[damping]", "[damping]\ncolour = 1"), "damping.colour: unknown key"),
    (("translation_kg = [1.11, 2.8, 2.8]", "translation_kg = [1.11, 2.8]"), "added_mass.translation_kg: expected an array of 3 numbers"),
    (("spin = [1, -1, 1, -1]", "spin = [1, -1, 1, 0]"), "thrusters.spin: each spin must be 1 or -1"),
    (("angles_deg = [45.0, 135.0, 225.0, 315.0]", "angles_deg = [45.0, 225.0, 45.0, 225.0]"),
     "thrusters.angles_deg: these thrusters cannot produce thrust, roll, pitch and yaw independently"),
    (("format_version = 1", "format_version = 2"), "format_version: version 2 is not supported"),
    (("mass_kg = 1.47", "mass_kg = nan"), "rigid_body.mass_kg: expected a finite number"),
])
def test_bad_vehicle_files_are_one_line_naming_the_key(tmp_path, change, message):
    text = VEHICLE.read_text()
    assert change[0] in text
    f = _vehicle_file(tmp_path, text.replace(change[0], change[1], 1))
    with pytest.raises(HippolocError) as exc:
        load_vehicle(f)
    assert str(exc.value) == f"{f}: {message}" or str(exc.value).startswith(f"{f}: {message}")
    assert "\n" not in str(exc.value)


def test_the_bundled_vehicles_load():
    assert load_vehicle(VEHICLE).mass_kg == 1.47
    assert load_vehicle(REPO / "hippoloc" / "examples" / "vehicle-hippo3.toml").mass_kg == 2.31
