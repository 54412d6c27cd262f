"""Issue 32: a second system on the same link (a MAVLink router forwards every system it sees
over one UDP peer, so the peer pinning of drivers/mavlink_peer.py cannot tell them apart).
Only the autopilot (the system and component whose heartbeat was accepted) is heard: its
COMMAND_ACKs for the command sent, its heartbeat's armed flag, its STATUSTEXTs. Arming is
judged by the heartbeat, not by the acknowledgement alone.

The far end here is a scripted router: a UDP socket that speaks for the autopilot (system 1,
component 1), a stranger (system 7) and a companion computer on the autopilot's system
(system 1, component 191): tests/mavlink_router.py."""

import os
import time

import pytest

pytest.importorskip("pymavlink", reason="pymavlink is part of the test extras")
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from hippoloc.drivers.mavlink_link import MavlinkLink  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402

from mavlink_router import ACCEPTED, DENIED, Router  # noqa: E402


@pytest.fixture
def linked():
    made = []

    def make(answer, arms_on=True):
        router = Router(answer, arms_on)
        link = MavlinkLink(f"udpout:127.0.0.1:{router.port}")
        made.append((router, link))
        assert link.wait_autopilot(5.0) == "ardupilot"
        return router, link

    yield make
    for router, link in made:
        link.close()
        router.close()


def test_an_accepted_arm_from_a_stranger_does_not_arm(linked):
    router, link = linked(lambda cmd: [("stranger", ACCEPTED)], arms_on=False)
    assert link.arm(True, timeout_s=1.0) is False
    assert not link.armed


def test_an_accepted_arm_is_judged_by_the_heartbeat(linked):
    """The autopilot acknowledges the arming but its heartbeat stays disarmed (it disarmed at
    once, or the ACK was not for this request): not armed."""
    router, link = linked(lambda cmd: [("autopilot", ACCEPTED)], arms_on=False)
    assert link.arm(True, timeout_s=1.0) is False


def test_the_autopilots_accepted_arm_arms(linked):
    """The other side of both: the autopilot's own ACK and an armed heartbeat."""
    router, link = linked(lambda cmd: [("stranger", DENIED), ("autopilot", ACCEPTED)])
    assert link.arm(True, timeout_s=2.0) is True
    assert link.armed


def test_a_strangers_denial_does_not_abort_a_mode_change(linked):
    """DENIED acknowledgements from another system (for the command sent, or for one never
    sent) aborted missions, blamed on the autopilot."""
    router, link = linked(lambda cmd: [("stranger", DENIED), ("companion", DENIED), ("autopilot", ACCEPTED)])
    assert link.set_mode("GUIDED", timeout_s=2.0) == "GUIDED"


def test_the_autopilots_denial_still_aborts(linked):
    router, link = linked(lambda cmd: [("autopilot", DENIED)])
    with pytest.raises(HippolocError, match="denied"):
        link.set_mode("GUIDED", timeout_s=2.0)


def test_a_companions_heartbeat_and_texts_are_not_the_autopilots(linked):
    """A companion computer on the autopilot's system id (component 191) sends an armed
    heartbeat and a STATUSTEXT: neither is taken as the autopilot's; the autopilot's text is."""
    router, link = linked(lambda cmd: [])
    router.extra = [("companion", lambda: router._heartbeat("companion", True)),
                    ("companion", lambda: mav.MAVLink_statustext_message(4, b"companion says hi")),
                    ("stranger", lambda: mav.MAVLink_statustext_message(4, b"stranger says hi")),
                    ("autopilot", lambda: mav.MAVLink_statustext_message(4, b"PreArm: autopilot"))]
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not link.statustexts:
        time.sleep(0.05)
    time.sleep(0.5)
    assert link.statustexts and set(link.statustexts) == {"PreArm: autopilot"}, link.statustexts
    assert not link.armed


@pytest.mark.parametrize("who", ["stranger", "companion"])
def test_a_statustext_flood_from_another_system_neither_blocks_arming_nor_speaks_for_the_autopilot(linked, who):
    """Issue 32: a STATUSTEXT flood from another system blocked arming and was quoted as the
    autopilot's words. 50 a turn of the router's loop (whose read waits 1 ms; the peer pinning cannot
    drop them: they come from the autopilot's address), from system 7 or from a companion on
    the autopilot's own system: the autopilot's arming goes through and only its own text is
    kept."""
    router, link = linked(lambda cmd: [("autopilot", ACCEPTED)])
    router.sock.settimeout(0.001)
    router.extra = [("autopilot", lambda: mav.MAVLink_statustext_message(6, b"ArduSub ready"))]
    router.flood = (who, lambda: mav.MAVLink_statustext_message(2, b"PreArm: flood"))
    time.sleep(1.0)                                  # the flood under way
    assert link.arm(True, timeout_s=3.0) is True
    assert link.statustexts and set(link.statustexts) == {"ArduSub ready"}, link.statustexts[-3:]
