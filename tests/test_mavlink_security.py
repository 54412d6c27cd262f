"""Issue 12, the MAVLink link's security: a forged frame must not break signing (pymavlink
stores a stream's timestamp before it checks the signature), addresses are judged by what they
are, not how they are spelled, nothing listens beyond loopback unasked, and localize's failsafe
commands are not sent unsigned over a network."""

import os
import socket
import time
import types

import pytest

pytest.importorskip("pymavlink", reason="pymavlink is part of the test extras")
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from hippoloc.cli import main  # noqa: E402
from hippoloc.drivers.mavlink_link import MavlinkLink  # noqa: E402
from hippoloc.drivers.mavlink_signing import verified_check_signature  # noqa: E402
from hippoloc.drivers.mavlink_url import check_listen, parse_mavlink_url  # noqa: E402
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402

KEY = bytes(range(32))
WRONG = bytes(32)


def _signer(key, sysid, comp, timestamp):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = key, True, timestamp
    return m


def _heartbeat(m) -> bytes:
    return m.heartbeat_encode(6, 8, 0, 0, 4).pack(m)


def _received(rx, frames):
    out = []
    for buf in frames:
        try:
            out.append([m.get_type() for m in rx.parse_buffer(buf) or []])
        except Exception:         # pymavlink raises MAVError('Invalid signature')
            out.append("rejected")
    return out


@pytest.mark.parametrize("verified", [False, True])
def test_a_forged_future_timestamp_does_not_lock_out_the_real_sender(verified):
    now = int(time.time() * 1e5)                              # MAVLink signing: 10 us units
    gcs = _signer(KEY, 255, 190, now)
    forger = _signer(WRONG, 255, 190, now + 10 ** 9)          # same stream, ~3 h ahead
    rx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    rx.signing.secret_key = KEY
    if verified:
        rx.check_signature = types.MethodType(verified_check_signature, rx)
    got = _received(rx, [_heartbeat(gcs), _heartbeat(forger), _heartbeat(gcs), _heartbeat(gcs)])
    if verified:
        assert got == [["HEARTBEAT"], "rejected", ["HEARTBEAT"], ["HEARTBEAT"]]
    else:
        # pymavlink's own check (the bug to report upstream): if this starts failing, pymavlink
        # fixed check_signature and drivers/mavlink_signing.py can go
        assert got == [["HEARTBEAT"], "rejected", "rejected", "rejected"]


def test_a_replayed_or_bit_flipped_frame_is_still_rejected():
    gcs = _signer(KEY, 255, 190, int(time.time() * 1e5))
    rx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    rx.signing.secret_key = KEY
    rx.check_signature = types.MethodType(verified_check_signature, rx)
    first = _heartbeat(gcs)
    flipped = bytearray(_heartbeat(gcs))
    flipped[-8] ^= 0x40                                      # a timestamp bit, signature unchanged
    assert _received(rx, [first, first, bytes(flipped), _heartbeat(gcs)]) == [
        ["HEARTBEAT"], "rejected", "rejected", ["HEARTBEAT"]]


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_forged_frames_into_vehicle_sim_and_the_link_do_not_stop_a_signed_disarm():
    """End to end: frames with a wrong key and a future timestamp, sent to the vehicle (as the
    GCS's stream) and to hippoloc's link (as the vehicle's), and still the signed link arms and
    disarms the vehicle and hears its acknowledgements."""
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", signing_key=KEY).start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}", signing_key=KEY)
    try:
        link.wait_autopilot(5.0)
        assert link.arm(True, timeout_s=2.0) and sim.armed
        future = int(time.time() * 1e5) + 10 ** 9
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            attacker.sendto(_heartbeat(_signer(WRONG, 255, 190, future)), ("127.0.0.1", port))
            attacker.sendto(_heartbeat(_signer(WRONG, 1, 1, future)), link.conn.port.getsockname())
        time.sleep(0.3)
        link.send_neutral()               # udpin answers the last peer it heard: the link again
        assert link.arm(False, timeout_s=2.0), "the signed DISARM was not acknowledged"
        assert not sim.armed
    finally:
        link.close()
        sim.stop()


@pytest.mark.parametrize("url, transport, listens, local", [
    ("udpout:127.0.0.1:14550", "udp", False, True),
    ("udpin:127.0.0.1:14550", "udp", True, True),
    ("tcp:127.0.0.1:5760", "tcp", False, True),
    ("tcp:localhost:5760", "tcp", False, True),
    ("/dev/ttyACM0", "serial", False, True),
    ("udpout:127.0.0.1.nip.io:14550", "udp", False, False),    # a DNS name, not an address
    ("tcp:127.attacker.example:5760", "tcp", False, False),
    ("udpout:192.0.2.7:14550", "udp", False, False),
    ("udp:0.0.0.0:14550", "udp", True, False),                  # pymavlink's alias of udpin
    ("udp:127.0.0.1:14550", "udp", True, True),
    ("tcpin:0.0.0.0:5760", "tcp", True, False),
    ("0.0.0.0:14550", "udp", True, False),                      # bare HOST:PORT listens too
    ("udpbcast:127.255.255.255:14550", "udp", False, False),
])
def test_urls_are_read_as_pymavlink_opens_them(url, transport, listens, local):
    ep = parse_mavlink_url(url)
    assert (ep.transport, ep.listens, ep.local) == (transport, listens, local)


@pytest.mark.parametrize("url, message", [
    ("udpout:127.0.0.1", "expected HOST:PORT"),
    ("udpout:127.0.0.1:port", "not a number"),
    ("tcp:127.0.0.1:70000", "outside 1-65535"),
    ("ws:127.0.0.1:8080", "udpin/udpout"),
    ("", "empty"),
])
def test_bad_urls_are_one_line(url, message):
    with pytest.raises(HippolocError, match=message):
        parse_mavlink_url(url)


@pytest.mark.parametrize("url", ["udp:0.0.0.0:14599", "tcpin:0.0.0.0:5799", "0.0.0.0:14599",
                                 "udpin::14599"])
def test_nothing_listens_beyond_loopback_unasked(url, capsys):
    with pytest.raises(HippolocError, match="refusing to listen"):
        check_listen(url)
    with pytest.raises(HippolocError, match="refusing to listen"):
        MavlinkLink(url)
    with pytest.raises(HippolocError, match="refusing to listen"):
        VehicleSim(url, "ardusub")
    assert main(["vehicle-sim", "--listen", url]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to listen" in err[0] and "--allow-remote-listen" in err[0]
    assert check_listen(url, allow_remote_listen=True).listens


@pytest.mark.parametrize("url, message", [
    ("udpbcast:255.255.255.255:14599", "refusing to broadcast"),
    ("udpout:10.0.0.1:14599", "refusing to talk to 10.0.0.1"),       # nothing is sent: refused first
])
def test_the_test_vehicle_reaches_nobody_beyond_this_machine_unasked(url, message, capsys):
    """Issue 18: vehicle-sim took --listen udpbcast:255.255.255.255 and udpout:10.0.0.1
    without --allow-remote-listen."""
    with pytest.raises(HippolocError, match=message):
        VehicleSim(url, "ardusub")
    assert main(["vehicle-sim", "--listen", url]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "--allow-remote-listen" in err[0]


def test_no_unsigned_broadcast_from_hippolocs_link(capsys):
    """Its heartbeats would reach every host on the network (doctor's too)."""
    with pytest.raises(HippolocError, match="refusing to broadcast unsigned"):
        MavlinkLink("udpbcast:255.255.255.255:14599")
    tank = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "tank.toml")
    assert main(["doctor", "--tank", tank, "--mavlink", "udpbcast:255.255.255.255:14599"]) != 0
    said = capsys.readouterr()
    assert "refusing to broadcast unsigned" in said.out + said.err


def test_localize_over_a_network_without_signing_is_refused_before_sending(sim_inside, capsys):
    """Its failsafe hold and --disarm-on-exit are commands (nothing is sent: the URL is a
    TEST-NET address and the refusal comes before the link opens)."""
    assert main(["localize", "--source", str(sim_inside), "--mavlink", "udpout:192.0.2.7:14550"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "without MAVLink signing" in err[0] and "neutral hold" in err[0]


# Run in a private network namespace (only loopback): a stranger on 127.0.0.2 and one on
# another port of 127.0.0.1 send forged frames to both ends of an established link.
STRANGER_SCRIPT = r"""
import json, os, socket, sys, time
os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav
from hippoloc.drivers.mavlink_link import MavlinkLink
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim

def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

def forge(sysid, build):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return build(m).pack(m)

as_autopilot = [
    forge(1, lambda m: m.heartbeat_encode(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          mav.MAV_MODE_FLAG_SAFETY_ARMED | 1, 4, mav.MAV_STATE_ACTIVE)),
    forge(1, lambda m: m.local_position_ned_encode(0, 9.0, 9.0, 9.0, 0, 0, 0)),
    forge(1, lambda m: m.statustext_encode(3, b"stranger")),
]
as_gcs = [
    forge(255, lambda m: m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4)),
    forge(255, lambda m: m.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)),
]
result = {}
for case in ("link-udpout", "link-udpin"):
    p = free_port()
    if case == "link-udpout":
        sim = VehicleSim(f"udpin:127.0.0.1:{p}", "ardusub", nav="builtin").start()
        link = MavlinkLink(f"udpout:127.0.0.1:{p}")
    else:
        link = MavlinkLink(f"udpin:127.0.0.1:{p}")
        sim = VehicleSim(f"udpout:127.0.0.1:{p}", "ardusub", nav="builtin").start()
    link.wait_autopilot(5.0)
    link.request_state()
    time.sleep(0.5)
    link_addr = link.conn.port.getsockname() if case == "link-udpout" else ("127.0.0.1", p)
    sim_addr = ("127.0.0.1", p) if case == "link-udpout" else sim.conn.port.getsockname()
    strangers = []
    for host in ("127.0.0.2", "127.0.0.1"):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, 0))
        strangers.append(s)
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        for s in strangers:
            for frame in as_autopilot:
                s.sendto(frame, link_addr)
            for frame in as_gcs:
                s.sendto(frame, sim_addr)
        time.sleep(0.05)
    result[case] = {"link_armed": link.armed, "link_position": link.position[1].tolist(),
                    "link_texts": link.statustexts, "sim_armed": sim.armed,
                    "sim_p": sim.p.tolist(), "alive": link.autopilot_alive}
    link.close()
    sim.stop()
print(json.dumps(result))
"""


def test_a_strangers_frames_on_either_end_of_a_link_are_ignored():
    """Issue 18: on an unsigned loopback link a stranger's heartbeat was taken as the
    autopilot's. Both ends now hear their peer only (drivers/mavlink_peer.py)."""
    import json
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        if os.environ.get("HIPPOLOC_REQUIRE_NETNS") == "1":
            pytest.fail("HIPPOLOC_REQUIRE_NETNS=1 but no private network namespace can be made here "
                        "(root, unshare and ip are needed)")
        pytest.skip("needs a private network namespace: run as root with unshare and ip (CI does)")
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run(["unshare", "--net", "sh", "-c", 'ip link set lo up && exec "$0" "$@"',
                          sys.executable, "-c", STRANGER_SCRIPT], capture_output=True, text=True,
                         timeout=120, cwd=repo, env=dict(os.environ, PYTHONPATH=str(repo)))
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for case, r in result.items():
        assert r["alive"] and not r["link_armed"], (case, r)        # the forged armed heartbeat
        assert max(abs(v) for v in r["link_position"]) < 5.0, (case, r)   # the forged x = 9 m
        assert "stranger" not in r["link_texts"], (case, r)
        assert not r["sim_armed"], (case, r)                       # the forged ARM command


def test_a_udp_servers_clients_can_be_added_while_it_writes():
    """pymavlink's udpin connection adds each sender to its client set in recv() while write()
    loops over it: vehicle-sim's stream thread died of "Set changed size during iteration" in
    the suite. thread_safe_clients makes the loop run over a copy."""
    import threading

    from hippoloc.drivers.mavlink_peer import thread_safe_clients

    class Conn:
        clients = None

    conn = Conn()
    conn.clients = {("127.0.0.1", p) for p in range(10)}
    thread_safe_clients(conn)
    stop, errors = threading.Event(), []

    def add():
        for p in range(1000, 21000):
            conn.clients.add(("127.0.0.1", p))
            if stop.is_set():
                return
            if p % 100 == 0:
                time.sleep(0)      # hand the GIL to the reader: on a loaded machine the adder
                #                    could otherwise finish inside the reader's first loop

    t = threading.Thread(target=add)
    t.start()
    loops = 0
    try:
        while t.is_alive() or loops == 0:
            loops += 1
            try:
                for _address in conn.clients:      # what mavudp.write does
                    pass
            except RuntimeError as exc:
                errors.append(exc)
    finally:
        stop.set()
        t.join()
    assert errors == [] and len(conn.clients) > 10 and loops > 1, (errors[:1], loops)
    plain = {("127.0.0.1", 1)}
    with pytest.raises(RuntimeError):              # the race itself, without the copy
        for a in plain:
            plain.add(("127.0.0.1", len(plain) + 1))


def test_every_record_of_the_test_vehicle_is_bounded():
    """Every list vehicle-sim keeps of what it heard or did is bounded (issue 21: 13 MB per
    40 s of an unsigned GPS_INPUT flood, which a signed link lets through as ArduPilot does):
    a field of the dataclass that holds a container must keep at most LOG_MAX entries."""
    import collections
    import dataclasses

    from hippoloc.drivers import mavlink_vehicle_sim as vs

    sim = VehicleSim(f"udpin:127.0.0.1:{_port()}", "ardusub", signing_key=KEY).start()
    try:
        records = [f.name for f in dataclasses.fields(sim)
                   if isinstance(getattr(sim, f.name), (list, dict, set, collections.deque))]
        assert {"gps_inputs", "positions", "statustexts", "manual_controls"} <= set(records)
        unbounded = [n for n in records if getattr(getattr(sim, n), "maxlen", None) != vs.LOG_MAX]
        assert not unbounded, f"records that a flood grows without bound: {unbounded}"
    finally:
        sim.stop()


def test_an_unsigned_gps_input_flood_keeps_the_newest_and_no_more(monkeypatch):
    """End to end on a signed vehicle: more unsigned GPS_INPUTs than its record holds; it keeps
    at most LOG_MAX of them, the newest (sent in batches of 100 that it has heard before the
    next, so that UDP on a loaded machine drops none)."""
    from hippoloc.drivers import mavlink_vehicle_sim as vs

    monkeypatch.setattr(vs, "LOG_MAX", 500)
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", signing_key=KEY).start()
    try:
        m = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        def heard(usec):
            deadline = time.monotonic() + 20          # a bound, not a pace: it returns when heard
            while time.monotonic() < deadline and (not sim.gps_inputs or sim.gps_inputs[-1][1] != usec):
                time.sleep(0.01)

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k in range(2000):
                s.sendto(m.gps_input_encode(k + 1, 0, 0, 0, 0, 3, 473977420, 85455940, 0.5, 1, 1, 0, 0, 0,
                                            0.1, 0.1, 0.1, 10).pack(m), ("127.0.0.1", port))
                if k % 100 == 99:
                    heard(k + 1)   # in batches the socket's buffer holds: none dropped, even loaded
        heard(2000)
        assert len(sim.gps_inputs) == 500
        usecs = [g[1] for g in sim.gps_inputs]
        assert usecs == sorted(usecs) and usecs[-1] == 2000
    finally:
        sim.stop()
