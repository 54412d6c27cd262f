"""A scripted far end of a MAVLink link for tests and the fuzzer (issue 32): a UDP socket that
speaks for the autopilot (system 1, component 1), a stranger (system 7) and a companion
computer on the autopilot's system (system 1, component 191), as a MAVLink router forwards
every system it sees over one peer."""

import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

ARM = mav.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mav.MAV_CMD_DO_SET_MODE
ACCEPTED, DENIED = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED


class Router:
    """The far end of the link. ``answer(command) -> [(speaker, result)]`` scripts who
    acknowledges a COMMAND_LONG and how; ``arms_on`` the heartbeat's armed flag after an ARM
    command (the autopilot's own decision, whatever anybody acknowledged)."""

    def __init__(self, answer, arms_on: bool = True):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.speakers = {"autopilot": mav.MAVLink(None, srcSystem=1, srcComponent=1),
                         "stranger": mav.MAVLink(None, srcSystem=7, srcComponent=1),
                         "companion": mav.MAVLink(None, srcSystem=1, srcComponent=191)}
        self.parser = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.answer, self.arms_on = answer, arms_on
        self.armed = False
        self.peer = None
        self.extra = []               # (speaker, frame-maker) sent with every heartbeat
        self.flood = None             # (speaker, frame-maker): sent on every turn of the loop
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send(self, who, msg):
        if self.peer is not None:
            self.sock.sendto(msg.pack(self.speakers[who]), self.peer)

    def _heartbeat(self, who, armed):
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             (128 if armed else 0) | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                             19, mav.MAV_STATE_STANDBY, 3)

    def _run(self):
        next_beat = 0.0
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(4096)
                self.peer = addr
                for m in self.parser.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_LONG":
                        if m.command == ARM and self.arms_on:
                            self.armed = m.param1 == 1.0
                        for who, result in self.answer(m.command):
                            self.send(who, mav.MAVLink_command_ack_message(m.command, result, 0, 0, 255, 190))
            except (socket.timeout, BlockingIOError):
                pass
            if self.flood is not None:
                who, make = self.flood
                for _ in range(50):
                    self.send(who, make())
            if time.monotonic() >= next_beat:
                next_beat = time.monotonic() + 0.2           # 5 Hz: keeps the tests short
                self.send("autopilot", self._heartbeat("autopilot", self.armed))
                for who, make in self.extra:
                    self.send(who, make())

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()
