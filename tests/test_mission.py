"""Scripted missions (hippoloc command) against the pure-Python vehicle over real UDP sockets,
as ArduSub and as PX4; failures, a lost autopilot, and bad mission files."""

import socket
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink", reason="pymavlink is part of the test extras")

# Missions here rehearse on a vehicle with a position source of its own (nav "builtin"); a
# stock ArduSub in a tank has none until positions reach it (tests/test_mavlink_loop.py)
from hippoloc.drivers.mavlink_link import MavlinkLink  # noqa: E402
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402
from hippoloc.control.mission import MissionRunner, load_mission  # noqa: E402

from conftest import REPO, feed_true_positions  # noqa: E402

TANK = REPO / "hippoloc" / "examples" / "tank.toml"


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mission(tmp_path, steps: str, head: str = "") -> object:
    (tmp_path / "tank.toml").write_text(TANK.read_text())
    (tmp_path / "m.toml").write_text(f'format_version = 1\ntank = "tank.toml"\nmargin_m = 0.2\n{head}\n{steps}')
    return tmp_path / "m.toml"


STEPS = '''
[[step]]
action = "arm"
[[step]]
action = "goto"
position_m = [1.3, 1.0, 0.5]
[[step]]
action = "hold"
duration_s = 0.5
[[step]]
action = "goto"
position_m = [1.3, 1.2, 0.6]
tolerance_m = 0.05
[[step]]
action = "surface"
'''


@pytest.mark.parametrize("autopilot", ["ardusub", "px4"])
def test_mission_runs_to_the_end_and_leaves_the_vehicle_disarmed(tmp_path, autopilot):
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", autopilot, nav="builtin", start_position_m=(1.0, 1.0, 0.5)).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    logs = []
    try:
        link.wait_autopilot(5.0)
        MissionRunner(link, load_mission(_mission(tmp_path, STEPS)), logs.append).run()
        time.sleep(0.2)
    finally:
        link.close()
        sim.stop()
    assert logs[-2:] == ["mission complete", "disarmed"] and not sim.armed
    assert sim.p[2] <= 0.2 + 0.1                              # surfaced (PX4: to the margin)
    # the last goto's 5 cm, plus what the underactuated 6-DOF vehicle drifts while it pitches
    # up to surface (it cannot rise straight up without turning)
    assert abs(sim.p[1] - 1.2) < 0.1 and abs(sim.p[0] - 1.3) < 0.1
    positions = [t for t in sim.targets if t[1] & 0b111 == 0]
    if autopilot == "ardusub":
        # each waypoint sent once (a repeat would restart ArduSub's trajectory), in GUIDED
        assert [tuple(np.round(t[2:5], 3)) for t in positions] == [(1.3, 1.0, 0.5), (1.3, 1.2, 0.6)]
        assert [m[1] for m in sim.mode_changes] == ["GUIDED", "SURFACE"]
        assert not sim.failsafes                               # the keep-alive fed it
    else:
        # streamed at ~5 Hz, OFFBOARD entered after the warm-up and never lost
        rate = len(positions) / (positions[-1][0] - positions[0][0])
        assert 3.0 < rate < 7.0, rate
        assert [(m[1], m[2]) for m in sim.mode_changes] == [("OFFBOARD", True)]
        assert not sim.failsafes


def test_a_failed_step_leaves_the_vehicle_neutral_and_disarmed(tmp_path):
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", nav="builtin", start_position_m=(1.0, 1.0, 0.5)).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    steps = STEPS.replace('position_m = [1.3, 1.0, 0.5]', 'position_m = [3.0, 1.0, 0.5]\ntimeout_s = 0.5')
    try:
        link.wait_autopilot(5.0)
        with pytest.raises(HippolocError, match=r"step 2 \(goto\): not done within 0.5 s \(at \["):
            MissionRunner(link, load_mission(_mission(tmp_path, steps)), lambda m: None).run()
        time.sleep(0.3)
    finally:
        link.close()
        sim.stop()
    assert not sim.armed and sim.manual_controls[-1][1:4] == (0, 0, 500)


def test_a_lost_autopilot_pauses_the_mission_until_it_returns(tmp_path):
    port = _port()
    url = f"udpin:127.0.0.1:{port}"
    sim = VehicleSim(url, "ardusub", nav="builtin", start_position_m=(1.0, 1.0, 0.5)).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    link.heartbeat_timeout_s = 1.5
    steps = '''
[[step]]
action = "arm"
[[step]]
action = "hold"
duration_s = 4.0
[[step]]
action = "goto"
position_m = [1.2, 1.0, 0.5]
'''
    logs = []
    link.wait_autopilot(5.0)
    runner = MissionRunner(link, load_mission(_mission(tmp_path, steps)), logs.append)
    import threading

    done = threading.Event()
    errors = []

    def run():
        try:
            runner.run()
        except Exception as exc:   # noqa: BLE001 - handed to the test
            errors.append(exc)
        done.set()

    threading.Thread(target=run, daemon=True).start()
    time.sleep(0.5)
    sim.stop()                                       # the vehicle goes away during the hold
    time.sleep(3.0)
    assert "autopilot heartbeat lost: mission paused" in logs
    sim2 = VehicleSim(url, "ardusub", nav="builtin", start_position_m=(1.0, 1.0, 0.5), armed=True).start()
    sim2.mode = "GUIDED"                             # it rebooted into GUIDED, armed
    try:
        assert done.wait(20), logs
    finally:
        link.close()
        sim2.stop()
    assert not errors, errors
    assert "autopilot back: mission resumed" in logs and "mission complete" in logs
    assert abs(sim2.p[0] - 1.2) < 0.11


def test_command_cli_dry_run_and_bad_missions(tmp_path, capsys):
    from hippoloc.cli import main

    assert main(["command", str(REPO / "hippoloc" / "examples" / "mission.toml"), "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "step 1/5: arm" and out[-1] == "step 5/5: surface"

    def err(text, pattern, extra=()):
        m = _mission(tmp_path, text)
        assert main(["command", str(m), *extra]) == 2
        e = capsys.readouterr().err.strip()
        assert len(e.splitlines()) == 1 and pattern in e, e

    err('[[step]]\naction = "fly"', "step[0].action: 'fly' is not one of")
    err('[[step]]\naction = "goto"\nposition_m = [3.9, 1.0, 0.5]', "step[0].position_m: [3.9, 1.0, 0.5] is outside the tank box")
    err('[[step]]\naction = "goto"', "step[0].position_m: missing")
    err('[[step]]\naction = "hold"\nduration_s = -1', "duration_s: must be from 0 to 43200 s, got -1")
    err('[[step]]\naction = "arm"\nspeed = 2', "speed")
    err('', "step: missing array of tables")
    err('[[step]]\naction = "arm"', "--mavlink URL is required")
    err('[[step]]\naction = "arm"', "refusing to command over 'udpout:10.0.0.2:14550' without MAVLink signing",
        ["--mavlink", "udpout:10.0.0.2:14550"])
    (tmp_path / "m.toml").write_text('format_version = 2\ntank = "tank.toml"\n')
    assert main(["command", str(tmp_path / "m.toml")]) == 2
    assert "format_version: version 2 is not supported" in capsys.readouterr().err
    (tmp_path / "m.toml").write_text('format_version = 1\ntank = "none.toml"\n[[step]]\naction = "arm"\n')
    assert main(["command", str(tmp_path / "m.toml")]) == 2
    assert "tank: names 'none.toml', which does not exist" in capsys.readouterr().err


def test_localize_and_a_mission_on_two_links_to_one_vehicle(tmp_path, sim_inside):
    """The rehearsal of the whole system: positions from `localize --source --realtime` on one
    link, the mission on another, one vehicle."""
    import threading

    from hippoloc.dataset import load_dataset
    from hippoloc.localization.live import localize_dataset

    p1, p2 = _port(), _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{p1}", "ardusub", nav="builtin", extra_urls=(f"udpin:127.0.0.1:{p2}",),
                     start_position_m=(1.0, 1.0, 0.5)).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{p2}")
    logs, errors = [], []
    steps = '[[step]]\naction = "arm"\n[[step]]\naction = "goto"\nposition_m = [1.2, 1.0, 0.5]\n'
    mission = load_mission(_mission(tmp_path, steps))

    def run_mission():
        try:
            link.wait_autopilot(5.0)
            MissionRunner(link, mission, logs.append).run()
        except Exception as exc:   # noqa: BLE001 - handed to the test
            errors.append(exc)

    t = threading.Thread(target=run_mission, daemon=True)
    t.start()
    try:
        # localize in the main thread (it takes SIGTERM), the mission beside it
        localize_dataset(load_dataset(sim_inside), realtime=True, speed=4.0, out=str(tmp_path / "e.csv"),
                         mavlink_url=f"udpout:127.0.0.1:{p1}", log=lambda *a: None)
        t.join(timeout=30)
    finally:
        link.close()
        sim.stop()
    assert not errors, errors
    assert "mission complete" in logs and not sim.armed
    assert len(sim.positions) > 100                 # the other link's positions all came in


def test_a_refused_arming_names_what_the_autopilot_said(tmp_path):
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", nav="builtin", internal_errors=0x400).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        with pytest.raises(HippolocError, match=r"step 1: the autopilot did not accept arming "
                                                r"\(it said: Arm: Internal errors\)"):
            MissionRunner(link, load_mission(_mission(tmp_path, STEPS)), lambda m: None).run()
    finally:
        link.close()
        sim.stop()
    assert not sim.armed


def test_a_mode_the_autopilot_does_not_have_is_caught_before_anything_is_sent(tmp_path, capsys):
    """Issue 12: an unknown mode name passed --dry-run and failed only after arming and
    driving. A name no autopilot has fails at load (so --dry-run); a name the connected one
    does not have (SURFACE on PX4) fails before the first command."""
    from hippoloc.cli import main

    m = _mission(tmp_path, '[[step]]\naction = "arm"\n[[step]]\naction = "mode"\nmode = "FLYY"')
    assert main(["command", str(m), "--dry-run"]) == 2
    e = capsys.readouterr().err.strip()
    assert len(e.splitlines()) == 1 and "step[1].mode: 'FLYY' is no mode of ArduSub or PX4" in e
    mission = load_mission(_mission(tmp_path, '[[step]]\naction = "arm"\n[[step]]\naction = "mode"\nmode = "SURFACE"'))
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    try:
        link.wait_autopilot(5.0)
        with pytest.raises(HippolocError, match="step 2: px4 has no mode 'SURFACE'.*nothing was sent"):
            MissionRunner(link, mission, log=lambda m: None).run()
        time.sleep(0.2)
        assert not sim.armed and not sim.mode_changes
    finally:
        link.close()
        sim.stop()


def test_a_mission_stops_when_the_position_source_it_saw_stops(tmp_path):
    """Issue 18's rehearsal on a strict ArduSub (nav external: only the positions another
    client sends, which it forwards to the mission's link as ArduPilot's routing does): the
    feed stops 2 s into a long goto. The mission must not go on on the dead reckoning (SITL:
    24 m at up to 1.1 m/s): it brakes, holds in ALT_HOLD, fails in one line, disarms; the
    vehicle stays within 1 m of where the feed stopped and slows down."""
    import threading

    from hippoloc.config import load_tank_config

    origin = load_tank_config(TANK).geodetic
    p1, p2 = _port(), _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{p1}", "ardusub", extra_urls=(f"udpin:127.0.0.1:{p2}",),
                     start_position_m=(1.0, 1.0, 0.5)).start()
    feed_link, link = MavlinkLink(f"udpout:127.0.0.1:{p1}"), MavlinkLink(f"udpout:127.0.0.1:{p2}")
    stop_feed, stopped = threading.Event(), {}


    steps = '[[step]]\naction = "arm"\n[[step]]\naction = "goto"\nposition_m = [3.2, 1.0, 0.5]\ntimeout_s = 60\n'
    mission = load_mission(_mission(tmp_path, steps))
    logs = []
    feeder = threading.Thread(target=feed_true_positions, args=(sim, feed_link, origin, stop_feed, 0), daemon=True)
    feeder.start()
    try:
        link.wait_autopilot(5.0)
        time.sleep(1.5)                                  # the vehicle has fused positions

        def kill_after_goto_began():
            while not any(m.startswith("step 2/2") for m in logs):
                time.sleep(0.05)
            time.sleep(2.0)
            stopped["p"], stopped["t"] = sim.p.copy(), time.monotonic()
            stop_feed.set()

        threading.Thread(target=kill_after_goto_began, daemon=True).start()
        with pytest.raises(HippolocError, match=r"step 2 \(goto\): the position source stopped "
                                                r"\(no VISION_POSITION_ESTIMATE for 1\.\d s.*holding in ALT_HOLD"):
            MissionRunner(link, mission, logs.append).run()
        after = time.monotonic()
        time.sleep(1.0)
        far = float(np.linalg.norm(sim.p - stopped["p"]))
        speed = float(np.linalg.norm(sim.v))
    finally:
        stop_feed.set()
        link.close()
        feed_link.close()
        sim.stop()
    assert any(m.startswith("position source: VISION_POSITION_ESTIMATE") for m in logs), logs
    assert after - stopped["t"] < 1.0 + 0.3 + 1.5 + 1.0       # lost after 1 s, a tick, the brake, slack
    assert far < 1.0 and speed < 0.15, (far, speed)
    assert not sim.armed and [m for t, m, ok in sim.mode_changes if ok][-1] == "ALT_HOLD"


def test_a_mission_that_leaves_an_ardusub_armed_says_that_it_will_disarm(tmp_path):
    """The hand-over the issue tried (`command` to a path's start, then `follow`) cannot keep an
    ArduSub armed: its pilot-input failsafe disarms 3 s after the last MANUAL_CONTROL, and the
    mission's process sent them. The mission's end says so, and vehicle-sim does disarm."""
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", nav="builtin", start_position_m=(1.0, 1.0, 0.5)).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    logs = []
    steps = STEPS.split('[[step]]\naction = "surface"')[0]
    try:
        link.wait_autopilot(5.0)
        MissionRunner(link, load_mission(_mission(tmp_path, steps, "disarm_on_exit = false")), logs.append).run()
        ended = time.monotonic()
        assert sim.armed                                  # left armed, as asked
        while sim.armed and time.monotonic() - ended < 6.0:
            time.sleep(0.1)
        disarmed_after = time.monotonic() - ended
    finally:
        link.close()
        sim.stop()
    assert logs[-2] == "mission complete" and logs[-1].startswith("left armed, but ArduSub disarms it within 3 s")
    assert not sim.armed and [f[1] for f in sim.failsafes] == ["pilot input"]
    assert 2.5 < disarmed_after < 4.5, disarmed_after
