"""The live path, rehearsed: a dataset played --realtime through localize, positions over real
UDP sockets to the pure-Python vehicle."""

import socket
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink", reason="pymavlink is part of the test extras")

from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim  # noqa: E402
from hippoloc.csvio import ESTIMATE_COLUMNS  # noqa: E402
from hippoloc.localization.live import localize_dataset  # noqa: E402

# every column but the last (the integrity state, a word) is a number
NUMERIC_COLUMNS = range(len(ESTIMATE_COLUMNS) - 1)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_realtime_dataset_to_vehicle_over_udp(sim_inside, tmp_path):
    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    out = tmp_path / "live.csv"
    speed = 20.0
    try:
        start = time.monotonic()
        result, (t0_wall, first_t) = localize_dataset(
            load_dataset(sim_inside), realtime=True, speed=speed, out=out,
            mavlink_url=f"udpout:127.0.0.1:{port}", rate_limit_hz=0.0, log=lambda *a: None)
        elapsed = time.monotonic() - start
        time.sleep(0.5)
    finally:
        sim.stop()
    rows = np.loadtxt(out, delimiter=",", skiprows=1, usecols=NUMERIC_COLUMNS)
    got = sim.positions
    assert len(got) == len(rows) > 100                      # every estimate arrived, in order
    assert elapsed >= 0.9 * (rows[-1, 0] - first_t) / speed  # paced at 20x recording speed
    xyz = np.array([g.xyz for g in got])
    np.testing.assert_allclose(xyz, rows[:, 1:4], rtol=2e-6, atol=1e-6)   # float32 on the wire
    assert np.allclose(xyz[:, 2], 0.4)                      # tank frame = LOCAL_NED: z down, plane depth
    cov = np.array([g.covariance for g in got])
    # the filter's covariance grown to the protection level (HPL / k on the horizontal major
    # axis), never shrunk: what the autopilot is told the position is worth
    from hippoloc.estimation.integrity import protection_factor
    mu = np.array([np.linalg.eigvalsh([[r[4], r[5]], [r[5], r[7]]])[-1] for r in rows])
    grow = np.maximum(1.0, (rows[:, 10] / protection_factor(1e-3)) ** 2 / mu)
    assert np.mean(grow > 1.01) > 0.2                       # grown where the NIS showed over-confidence (47 % here)
    np.testing.assert_allclose(cov[:, [0, 1, 2, 6, 7, 11]], rows[:, 4:10] * grow[:, None], rtol=2e-5, atol=1e-12)
    # attitude not estimated: large but finite variances (ArduPilot refuses to arm on a NaN)
    assert np.all(np.isfinite(cov)) and np.allclose(cov[:, [15, 18, 20]], np.pi ** 2)
    assert sim.internal_errors == 0
    # stamped with the measurement time, not the send time
    t_meas = (np.array([g.usec for g in got]) / 1e6 - t0_wall) * speed + first_t
    np.testing.assert_allclose(t_meas, rows[:, 0], atol=1e-3 * speed)
    # the rate follows the estimates: 5 Hz of readings at 20x
    rate = (len(got) - 1) / (got[-1].t_wall - got[0].t_wall)
    assert 0.7 * 5 * speed < rate < 1.3 * 5 * speed
    assert sim.gcs_heartbeats >= 1                          # from sysid 255, at 1 Hz
    assert result is not None
    # ArduSub needs an EKF origin for VISION_POSITION_ESTIMATE: the tank's [geodetic], sent
    # once, before the first position
    assert len(sim.ekf_origins) == 1 and sim.ekf_origins[0][1:] == pytest.approx((53.4609, 9.9695, 0.0))
    assert sim.ekf_origins[0][0] <= got[0].t_wall


def test_a_recording_stops_feeding_a_vehicle_that_arms(sim_inside, capsys):
    """Issue 18: a recording's positions fed to a real ArduSub while a mission ran drove it
    123 m. To a vehicle that is not the test vehicle (here vehicle-sim without its
    HL_TEST_VEHICLE parameter, as a real autopilot has none) they go only while it is
    disarmed: when it arms, localize stops sending and exits with one line."""
    from hippoloc.cli import main

    from hippoloc.drivers.mavlink_link import MavlinkLink

    port, port2 = _free_udp_port(), _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", extra_urls=(f"udpin:127.0.0.1:{port2}",))
    del sim.params["HL_TEST_VEHICLE"]
    sim.start()
    done = {}
    mission = MavlinkLink(f"udpout:127.0.0.1:{port2}")      # a mission's link, as in docs/mission.md

    def arm_later():
        mission.wait_autopilot(5.0)
        mission.keep_alive(True)
        while len(sim.positions) < 20:
            time.sleep(0.02)
        done["n_at_arm"], done["t_arm"] = len(sim.positions), time.monotonic()
        done["armed"] = mission.arm(True)

    import threading

    threading.Thread(target=arm_later, daemon=True).start()
    try:
        # at 5x the recording lasts seconds after the arming, which the 1 Hz heartbeat tells
        code = main(["localize", "--source", str(sim_inside), "--realtime", "--speed", "5",
                     "--mavlink", f"udpout:127.0.0.1:{port}"])
    finally:
        mission.close()
        sim.stop()
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "error:" in line]
    assert code == 2 and len(err) == 1 and "armed while fed a recording" in err[0], (err, done, len(sim.positions), sim.params.get("HL_TEST_VEHICLE"))
    # the heartbeat says "armed" within a second; nothing is sent after that
    late = [g for g in sim.positions if g.t_wall > done["t_arm"] + 1.2]
    assert not late and len(sim.positions) < done["n_at_arm"] + 60


def test_a_recording_feeds_the_test_vehicle_armed_or_not(sim_inside):
    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", armed=True).start()
    try:
        localize_dataset(load_dataset(sim_inside), realtime=True, speed=40.0,
                         mavlink_url=f"udpout:127.0.0.1:{port}", rate_limit_hz=0.0, log=lambda *a: None)
    finally:
        sim.stop()
    assert len(sim.positions) > 100


def test_localize_live_without_a_tank_is_refused_with_one_line(capsys):
    from hippoloc.cli import main

    assert main(["localize", "--live"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--live needs --tank" in err


def test_localize_live_with_a_fake_dongle(sim_inside, tmp_path, capsys):
    from hippoloc.cli import main

    out = tmp_path / "live.csv"
    assert main(["localize", "--live", "--tank", str(sim_inside / "tank.toml"), "--calibration",
                 str(sim_inside / "true-model.toml"), "--fake-sdr", str(sim_inside), "--duration", "1.0",
                 "--out", str(out)]) == 0
    rows = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2, usecols=NUMERIC_COLUMNS)
    assert len(rows) >= 15                      # 20 readings a second from a continuous stream
    assert "blocks" in capsys.readouterr().err


def test_positions_are_rate_limited():
    from hippoloc.drivers.mavlink_link import MavlinkLink

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}", rate_limit_hz=10.0)
    try:
        assert link.wait_autopilot(5.0) == "px4"
        sent = sum(link.send_position(int(time.time() * 1e6), [1, 1, 0.5], np.eye(3) * 1e-4)
                   for _ in range(50))                      # 50 in well under 0.1 s
        time.sleep(0.3)
    finally:
        link.close()
        sim.stop()
    assert sent == 1 and len(sim.positions) == 1


def _key(tmp_path, name, data, mode=0o600):
    p = tmp_path / name
    p.write_bytes(data)
    p.chmod(mode)
    return p


def test_signing_unsigned_and_wrong_key_commands_are_rejected(tmp_path):
    from hippoloc.drivers.mavlink_link import MavlinkLink, load_signing_key

    key = load_signing_key(_key(tmp_path, "key", bytes(range(32))))
    wrong = load_signing_key(_key(tmp_path, "wrong", (bytes(range(1, 33)).hex() + "\n").encode()))
    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", signing_key=key).start()
    try:
        results = {}
        for name, k in (("unsigned", None), ("wrong", wrong), ("signed", key)):
            link = MavlinkLink(f"udpout:127.0.0.1:{port}", signing_key=k)
            if k is not wrong:
                link.wait_autopilot(5.0)   # with the wrong key even the vehicle's heartbeats fail the check
            link.target_system = 1
            results[name] = link.arm(True, timeout_s=1.0)
            results[name + "_armed"] = sim.armed
            link.close()
    finally:
        sim.stop()
    assert results == {"unsigned": False, "unsigned_armed": False, "wrong": False,
                       "wrong_armed": False, "signed": True, "signed_armed": True}
    assert sim.rejected_commands >= 1


def test_signing_key_file_and_network_rules(tmp_path):
    from hippoloc.drivers.mavlink_link import MavlinkLink, commanding_allowed, is_loopback, load_signing_key
    from hippoloc.errors import HippolocError

    with pytest.raises(HippolocError, match="accessible to others"):
        load_signing_key(_key(tmp_path, "open", bytes(32), 0o644))
    with pytest.raises(HippolocError, match="32 bytes"):
        load_signing_key(_key(tmp_path, "short", bytes(16)))
    assert is_loopback("udpout:127.0.0.1:14550") and is_loopback("/dev/ttyACM0")
    assert not is_loopback("udpout:192.0.2.7:14550")
    with pytest.raises(HippolocError, match="refusing to listen"):
        MavlinkLink("udpin:0.0.0.0:14599")
    # (checked without opening a link: no test sends anything beyond this machine)
    assert not commanding_allowed("udpout:192.0.2.7:14550", signed=False)
    assert commanding_allowed("udpout:192.0.2.7:14550", signed=True)
    assert commanding_allowed("udpout:192.0.2.7:14550", signed=False, allow_unsigned=True)
    assert commanding_allowed("udpout:127.0.0.1:14550", signed=False)


def test_stopping_the_source_commands_neutral_within_a_second():
    from hippoloc.localization.live import Sinks
    from hippoloc.localization.localizer import Estimate

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    sinks = Sinks(None, f"udpout:127.0.0.1:{port}", lambda t: time.time(), 0.4, rate_limit_hz=0.0,
                  log=lambda *a: None, ekf_origin=(53.5, 10.0, 0.0))
    try:
        for k in range(10):                                  # estimates at 20 Hz, then the source stops
            sinks(Estimate(0.05 * k, np.array([1.0, 1.0]), np.eye(2) * 1e-4))
            time.sleep(0.05)
        stopped = time.monotonic()
        time.sleep(1.2)
        assert sinks.failsafe
    finally:
        sinks.close()
        time.sleep(0.3)
        sim.stop()
    neutral = [m for m in sim.manual_controls if m[3] == 500 and m[1] == m[2] == m[4] == 0]
    assert neutral and neutral[0][0] - stopped < 1.0
    assert len(sim.positions) == 10                          # no positions once localization is lost


def test_a_vanished_vehicle_stops_the_link_until_it_returns():
    from hippoloc.drivers.mavlink_link import MavlinkLink

    port = _free_udp_port()
    url = f"udpin:127.0.0.1:{port}"
    sim = VehicleSim(url, "ardusub").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}", rate_limit_hz=0.0)
    link.heartbeat_timeout_s = 1.5
    link.ekf_origin = (53.5, 10.0, 2.0)
    try:
        link.wait_autopilot(5.0)
        assert link.send_position(1, [1, 1, 0.4], np.eye(3))
        assert link.send_position(2, [1, 1, 0.4], np.eye(3))
        time.sleep(0.2)
        assert [o[1:] for o in sim.ekf_origins] == [pytest.approx((53.5, 10.0, 2.0))]   # once
        sim.stop()                                       # the vehicle goes away
        time.sleep(2.0)
        assert not link.autopilot_alive
        assert not link.send_position(9, [1, 1, 0.4], np.eye(3))      # nothing is sent to it
        sim = VehicleSim(url, "ardusub").start()         # ... and comes back on the same port
        deadline = time.monotonic() + 5
        while not link.autopilot_alive and time.monotonic() < deadline:
            time.sleep(0.1)
        assert link.autopilot_alive
        assert link.send_position(3, [1, 1, 0.4], np.eye(3))
        time.sleep(0.3)
        assert [p.usec for p in sim.positions] == [3]
        assert len(sim.ekf_origins) == 1          # the returned autopilot got the origin again
    finally:
        link.close()
        sim.stop()


def test_gps_input_from_the_tank_origin():
    from hippoloc.config import GeodeticOrigin
    from hippoloc.localization.live import Sinks
    from hippoloc.localization.localizer import Estimate

    origin = GeodeticOrigin(53.5, 9.9, 2.0, heading_deg=90.0)     # tank x points east
    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    t0 = float(int(time.time()))          # positions older than a second are not sent
    sinks = Sinks(None, f"udpout:127.0.0.1:{port}", lambda t: t0 + t, 0.4, rate_limit_hz=0.0,
                  log=lambda *a: None, geodetic=origin)
    try:
        sinks(Estimate(1.0, np.array([3.0, 1.0]), np.diag([0.04, 0.01])))
        time.sleep(0.3)
    finally:
        sinks.close()
        sim.stop()
    (_, usec, lat, lon, alt, h_acc), = sim.gps_inputs
    assert usec == int(t0 + 1.0) * 10**6
    r = 6378137.0
    north = np.radians(lat - 53.5) * r
    east = np.radians(lon - 9.9) * r * np.cos(np.radians(53.5))
    assert abs(east - 3.0) < 0.02 and abs(north - (-1.0)) < 0.02   # x east, y south (heading 90)
    assert alt == pytest.approx(2.0 - 0.4)
    assert h_acc == pytest.approx(0.2, rel=1e-6)


def test_setpoints_once_per_target_and_inside_the_tank():
    from hippoloc.drivers.mavlink_link import MavlinkLink
    from hippoloc.errors import HippolocError

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    link.set_box((4.0, 2.4, 1.2), margin_m=0.2)
    try:
        link.wait_autopilot(5.0)
        assert link.send_position_target([1.0, 1.0, 0.5])
        assert not link.send_position_target([1.0, 1.0, 0.5])   # the same target is not repeated
        for _ in range(3):
            link.send_velocity([0.1, 0.0, 0.0])                 # velocities stream
        assert link.send_position_target([1.0, 1.0, 0.5])       # new again after a velocity
        with pytest.raises(HippolocError, match="outside the tank box"):
            link.send_position_target([3.9, 1.0, 0.5])          # beyond 4.0 - 0.2
        time.sleep(0.3)
    finally:
        link.close()
        sim.stop()
    kinds = ["pos" if t[1] & 0b111 == 0 else "vel" for t in sim.targets]
    assert kinds == ["pos", "vel", "vel", "vel", "pos"]
    assert sim.targets[0][2:5] == pytest.approx((1.0, 1.0, 0.5))


def test_ardusub_pilot_input_failsafe_and_the_keep_alive():
    from hippoloc.drivers.mavlink_link import MavlinkLink

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", pilot_input_timeout_s=1.0).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        assert link.arm(True)
        time.sleep(1.6)                                  # no pilot input: the vehicle disarms
        assert not sim.armed and sim.failsafes[-1][1] == "pilot input"
        assert sim.statustexts and sim.statustexts[-1][1] == "Lost manual control"   # as ArduSub says it
        link.keep_alive(True)
        assert link.arm(True)
        time.sleep(1.6)                                  # neutral MANUAL_CONTROL at 2 Hz keeps it armed
        assert sim.armed
        link.keep_alive(False)
        time.sleep(1.6)
        assert not sim.armed and len(sim.failsafes) == 2
    finally:
        link.close()
        sim.stop()


def test_ardusub_gcs_heartbeat_failsafe():
    from hippoloc.drivers.mavlink_link import MavlinkLink

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", pilot_input_timeout_s=30.0,
                     gcs_timeout_s=1.5).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        assert link.arm(True)
        time.sleep(2.5)                                  # our heartbeat at 1 Hz keeps it armed
        assert sim.armed
        link.close()                                     # the GCS goes silent
        time.sleep(2.2)
        assert not sim.armed and sim.failsafes[-1][1] == "GCS heartbeat"
    finally:
        sim.stop()


def test_localize_bad_inputs(sim_inside, tmp_path, capsys):
    from hippoloc.cli import main

    def err(args, pattern):
        assert main([str(a) for a in args]) == 2
        e = capsys.readouterr().err.strip()
        assert len(e.splitlines()) == 1 and pattern in e, e

    err(["localize", "--source", tmp_path / "none"], "dataset directory not found")
    err(["localize", "--source", sim_inside, "--realtime", "--speed", "0"], "--speed must be a finite number")
    import shutil

    no_geo = tmp_path / "no-geodetic"
    shutil.copytree(sim_inside, no_geo)
    tank = (no_geo / "tank.toml").read_text()
    (no_geo / "tank.toml").write_text(tank[: tank.index("[geodetic]")])
    err(["localize", "--source", no_geo, "--position-message", "gps"], "needs a [geodetic] origin")
    key = tmp_path / "key"
    key.write_bytes(bytes(32))
    key.chmod(0o644)
    err(["localize", "--source", sim_inside, "--signing-key", key], "accessible to others")
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "em.sigmf-data").write_bytes(b"")
    err(["localize", "--live", "--tank", sim_inside / "tank.toml", "--fake-sdr", sim_inside,
         "--record", rec, "--duration", "0.2"], "a recording is already there")
    err(["localize", "--source", sim_inside, "--lost-after", "0"], "--lost-after must be a finite number from 0.001 to 3600 s")
    err(["localize", "--source", sim_inside, "--max-sigma", "-0.1"], "--max-sigma must be a finite number from 0.0001 to 100 m")


def test_an_uncertain_estimate_stops_positions_and_holds_then_disarm_on_exit():
    from hippoloc.localization.live import Sinks
    from hippoloc.localization.localizer import Estimate

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    logs = []
    sinks = Sinks(None, f"udpout:127.0.0.1:{port}", lambda t: time.time(), 0.4, rate_limit_hz=0.0,
                  log=logs.append, max_sigma_m=0.2, disarm_on_exit=True, ekf_origin=(53.5, 10.0, 0.0))
    try:
        assert sinks.link.arm(True)
        for k in range(20):                     # 0.5 s good, 0.5 s at sigma 0.3 m, 0.5 s good again
            sigma = 0.3 if 10 <= k < 20 else 0.01
            sinks(Estimate(0.05 * k, np.array([1.0, 1.0]), np.eye(2) * sigma ** 2))
            time.sleep(0.05)
        held = sinks.failsafe
        n_before = len(sim.positions)
        t_bad = time.monotonic()
        for k in range(20, 30):
            sinks(Estimate(0.05 * k, np.array([1.0, 1.0]), np.eye(2) * 1e-4))
            time.sleep(0.05)
        assert not sinks.failsafe
    finally:
        sinks.close()
        time.sleep(0.3)
        sim.stop()
    assert held and any("position sigma above 0.2 m" in m for m in logs)
    assert n_before == 10 and len(sim.positions) == 20       # none of the uncertain ones was sent
    neutral = [m for m in sim.manual_controls if m[3] == 500 and m[0] < t_bad]
    assert neutral                                            # held while uncertain
    assert logs[-1] == "disarmed" and not sim.armed


def test_stale_estimates_are_not_sent():
    from hippoloc.localization.live import Sinks
    from hippoloc.localization.localizer import Estimate

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    clock = {}
    sinks = Sinks(None, f"udpout:127.0.0.1:{port}", lambda t: clock["now"] + t, 0.4, rate_limit_hz=0.0,
                  log=lambda *a: None, ekf_origin=(53.5, 10.0, 0.0))
    now = clock["now"] = time.time()       # after waiting for the autopilot
    try:
        for t in (-3.0, -2.0, -1.5, 0.0, 0.1):      # measured 3, 2 and 1.5 s ago, then now
            sinks(Estimate(t, np.array([1.0, 1.0]), np.eye(2) * 1e-4))
        time.sleep(0.3)
    finally:
        sinks.close()
        sim.stop()
    assert sinks.stale == 3 and [p.usec for p in sim.positions] == [int(round((now + t) * 1e6)) for t in (0.0, 0.1)]


def test_ardupilot_without_a_geodetic_origin_is_refused_before_anything_is_sent():
    """ArduPilot ignores an EKF origin at 0 N 0 E (FACTS.md): its positions would never be used."""
    from hippoloc.errors import HippolocError
    from hippoloc.localization.live import Sinks

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    try:
        for origin in (None, (0.0, 0.0, 0.0)):
            with pytest.raises(HippolocError, match=r"set \[geodetic\]"):
                Sinks(None, f"udpout:127.0.0.1:{port}", lambda t: time.time(), 0.4, log=lambda *a: None,
                      ekf_origin=origin)
        time.sleep(0.2)
        assert len(sim.positions) == 0 and not sim.ekf_origins
    finally:
        sim.stop()


@pytest.mark.parametrize("route", ["vision", "gps"])
def test_the_constant_velocity_model_sends_velocity_to_the_autopilot(sim_inside, tmp_path, route):
    """VISION_SPEED_ESTIMATE beside every position (vision), or vn/ve/vd in GPS_INPUT, from the
    constant-velocity model: the EKF of the autopilot need not differentiate positions."""
    ds = load_dataset(sim_inside)
    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    try:
        localize_dataset(ds, realtime=True, speed=40.0, mavlink_url=f"udpout:127.0.0.1:{port}",
                         rate_limit_hz=0.0, log=lambda *a: None, process="constant_velocity",
                         geodetic=ds.tank.geodetic if route == "gps" else None, out=tmp_path / "o.csv")
        time.sleep(0.5)
    finally:
        sim.stop()
    truth = ds.truth()
    speed = np.median(np.hypot(np.diff(truth["x_m"]), np.diff(truth["y_m"])) / np.diff(truth["t_s"]))
    if route == "vision":
        assert len(sim.velocities) == len(sim.positions) > 100
        v = np.array([g[2:4] for g in sim.velocities])
        assert np.all(np.array([g[4] for g in sim.velocities]) == 0.0)       # 2-D: vz 0
    else:
        assert len(sim.gps_velocities) == len(sim.gps_inputs) > 100
        v = np.array([g[2:4] for g in sim.gps_velocities])                   # heading 0: N = x, E = y
    assert abs(np.median(np.hypot(v[:, 0], v[:, 1])) - speed) < 0.5 * speed + 0.02, speed


def test_localize_out_is_renamed_at_the_end_and_a_failed_run_leaves_the_old_file(sim_inside, tmp_path, monkeypatch):
    """Issue 12: `localize --out` truncated an existing file even when the run failed, and a
    killed run left a partial CSV under the final name."""
    import hippoloc.localization.replay as replay_module
    from hippoloc.errors import HippolocError
    from hippoloc.localization.localizer import Estimate

    ds = load_dataset(sim_inside)
    out = tmp_path / "est.csv"
    localize_dataset(ds, realtime=False, out=out, log=lambda *a: None)
    rows = np.loadtxt(out, delimiter=",", skiprows=1, usecols=NUMERIC_COLUMNS)
    assert len(rows) > 100 and not (tmp_path / "est.csv.partial").exists()
    before = out.read_bytes()

    def failing_replay(ds, method, on_estimate=None, **kw):
        for k in range(5):
            on_estimate(Estimate(0.1 * k, np.array([1.0, 1.0]), np.eye(2) * 1e-4))
        raise HippolocError("the recording broke off")

    monkeypatch.setattr(replay_module, "replay", failing_replay)
    with pytest.raises(HippolocError, match="broke off"):
        localize_dataset(ds, realtime=False, out=out, log=lambda *a: None)
    assert out.read_bytes() == before                        # the old file as it was
    partial = (tmp_path / "est.csv.partial").read_text().splitlines()
    assert partial[0].startswith("t_s,") and len(partial) == 6


def test_integrity_grows_the_sent_covariance_and_a_lost_estimate_is_withheld():
    """Integrity reaches the autopilot: an ok estimate goes out with the covariance whose major
    sigma is HPL / k, a degraded one with its (larger) protection level, a lost one not at all
    (the watchdog holds, with the reason), and positions resume after it."""
    from hippoloc.estimation.integrity import Integrity, protection_factor
    from hippoloc.localization.live import Sinks
    from hippoloc.localization.localizer import Estimate

    port = _free_udp_port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub").start()
    logs = []
    sinks = Sinks(None, f"udpout:127.0.0.1:{port}", lambda t: time.time(), 0.4, rate_limit_hz=0.0,
                  log=logs.append, ekf_origin=(53.5, 10.0, 0.0))
    k = protection_factor(1e-3)
    P = np.eye(2) * 0.01 ** 2                                   # the filter says 1 cm
    states = [Integrity(0.02, "ok", "", 1.0),                   # HPL/k < 1 cm: the filter's own
              Integrity(0.30, "degraded", "acoustic: lambda 9.0", 9.0),
              Integrity(float("inf"), "lost", "no measurement used for 2.0 s", np.inf),
              Integrity(0.05, "ok", "", 1.0)]
    try:
        for j, integ in enumerate(states):
            for i in range(8 if integ.state == "lost" else 3):
                sinks(Estimate(0.05 * (8 * j + i), np.array([1.0, 1.0]), P, integrity=integ))
                time.sleep(0.05)
            if integ.state == "lost":
                held, reason = sinks.failsafe, sinks.status()["reason"]
    finally:
        sinks.close()
        time.sleep(0.3)
        sim.stop()
    sent = sorted(sim.positions, key=lambda p: p.usec)
    assert len(sent) == 9 and sinks.integrity_lost == 8          # 3 ok + 3 degraded + 3 ok; 8 lost withheld
    xx = np.array([p.covariance[0] for p in sent])
    assert np.allclose(xx[:3], 1e-4, rtol=1e-4)                # never smaller than the filter's
    assert np.allclose(xx[3:6], (0.30 / k) ** 2, rtol=1e-4)
    assert np.allclose(xx[6:], (0.05 / k) ** 2, rtol=1e-4)
    assert held and reason == "integrity lost: no measurement used for 2.0 s"
    assert any("localization lost (integrity lost" in m for m in logs) and "localization back" in logs


def test_the_loops_live_localization_sends_and_judges_the_integrity_covariance():
    """follow --live: the position sent to the autopilot and the sigma its failsafe judges are
    the estimate's covariance grown to its protection level (as localize --live sends it); a
    lost estimate sends nothing and is no position. Before, the raw filter covariance went out
    whatever the integrity said (issue 31: a stuck estimate 1.1 m off at a sigma of 0.15 m)."""
    from hippoloc.config import load_tank_config
    from hippoloc.control.live_localization import LiveLocalization
    from hippoloc.estimation.integrity import Integrity, protection_factor
    from hippoloc.localization.localizer import Estimate

    class Link:
        def __init__(self):
            self.sent = []

        def send_position(self, usec, x, P):
            self.sent.append((usec, np.asarray(x), np.asarray(P)))

    from hippoloc.config import example_tank_path

    tank = load_tank_config(example_tank_path())
    link = Link()
    live = LiveLocalization(tank, link, plane_depth_m=0.5, origin=time.monotonic(), wall0=0.0)
    P = np.eye(2) * 0.02 ** 2                                   # the filter says 2 cm
    k = protection_factor(1e-3)
    live.last = Estimate(0.0, np.array([1.0, 1.0]), P, integrity=Integrity(k * 0.02, "ok", "", 1.0))
    x, sigma, _ = live.step(0.0)
    assert sigma == pytest.approx(0.02) and np.sqrt(link.sent[-1][2][0, 0]) == pytest.approx(0.02)
    live.last = Estimate(0.1, np.array([1.0, 1.0]), P, integrity=Integrity(1.2, "degraded", "apart", 4.0))
    x, sigma, _ = live.step(0.1)
    assert sigma == pytest.approx(1.2 / k) and np.sqrt(link.sent[-1][2][0, 0]) == pytest.approx(1.2 / k)
    n = len(link.sent)
    live.last = Estimate(0.2, np.array([1.0, 1.0]), P, integrity=Integrity(np.inf, "lost", "no measurement", np.nan))
    assert live.step(0.2) is None and len(link.sent) == n
