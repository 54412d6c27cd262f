"""A MAVLink vehicle in pure Python for tests and rehearsals (``hippoloc vehicle-sim``).

This first version plays the autopilot's side of the position link: it sends heartbeats as
ArduSub (MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA) or PX4, records every
VISION_POSITION_ESTIMATE and GCS heartbeat it receives (with the time it received it), takes
arm/disarm commands, setpoints, GPS_INPUT and MANUAL_CONTROL, with a signing key accepts
commands only when signed with it, and as ArduSub disarms itself 3 s after the last pilot
input and 5 s after the last GCS heartbeat. Motion, modes and PX4's offboard rules are not
simulated yet.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field


@dataclass
class Received:
    t_wall: float
    usec: int
    xyz: tuple[float, float, float]
    covariance: tuple[float, ...]


@dataclass
class VehicleSim:
    url: str = "udpin:127.0.0.1:14550"
    autopilot: str = "ardusub"          # or "px4"
    system_id: int = 1
    positions: list = field(default_factory=list)
    gcs_heartbeats: int = 0
    signing_key: bytes | None = None    # with a key, commands must be signed with it
    armed: bool = False
    rejected_commands: int = 0
    manual_controls: list = field(default_factory=list)   # (t_wall, x, y, z, r)
    gps_inputs: list = field(default_factory=list)        # (t_wall, usec, lat_deg, lon_deg, alt_m, h_acc)
    targets: list = field(default_factory=list)           # (t_wall, type_mask, x, y, z, vx, vy, vz)
    failsafes: list = field(default_factory=list)         # (t_wall, reason) each time it disarmed itself
    pilot_input_timeout_s: float = 3.0                    # ArduSub: no MANUAL_CONTROL for this long
    gcs_timeout_s: float = 5.0                            # ArduSub: no GCS heartbeat for this long

    def __post_init__(self):
        from .mavlink_link import _mavutil

        mavutil = _mavutil()

        self._mavutil = mavutil
        self.conn = mavutil.mavlink_connection(self.url, source_system=self.system_id,
                                               source_component=1, dialect="ardupilotmega")
        if self.signing_key is not None:
            # Unsigned heartbeats and positions pass (ArduPilot, too, accepts some traffic
            # unsigned); an unsigned or wrongly signed command is dropped. pymavlink drops
            # messages with a bad signature before they reach us; unsigned ones come to this
            # callback.
            m = mavutil.mavlink

            def allow_unsigned(mav, msg_id):
                ok = msg_id in (m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE,
                                m.MAVLINK_MSG_ID_GPS_INPUT)
                if not ok:
                    self.rejected_commands += 1
                return ok

            self.conn.setup_signing(self.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=allow_unsigned)
        self._stop = threading.Event()
        self._last_pilot = self._last_gcs = time.monotonic()
        self._threads = [threading.Thread(target=self._receive, daemon=True),
                         threading.Thread(target=self._beat, daemon=True),
                         threading.Thread(target=self._failsafe, daemon=True)]

    def start(self) -> "VehicleSim":
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        self.conn.close()

    def _beat(self) -> None:
        m = self._mavutil.mavlink
        ap = m.MAV_AUTOPILOT_PX4 if self.autopilot == "px4" else m.MAV_AUTOPILOT_ARDUPILOTMEGA
        kind = m.MAV_TYPE_SUBMARINE
        while not self._stop.is_set():
            try:
                self.conn.mav.heartbeat_send(kind, ap, 0, 0, m.MAV_STATE_STANDBY)
            except OSError:
                pass   # no peer has spoken yet on udpin: nowhere to send
            self._stop.wait(1.0)

    def _failsafe(self) -> None:
        """ArduSub's failsafes (FACTS.md): armed, it disarms 3 s after the last pilot input
        (MANUAL_CONTROL) and 5 s after the last GCS heartbeat; both count only from sysid 255,
        and MANUAL_CONTROL counts as GCS contact."""
        if self.autopilot != "ardusub":
            return
        while not self._stop.wait(0.05):
            if not self.armed:
                continue
            now = time.monotonic()
            reason = None
            if now - self._last_pilot > self.pilot_input_timeout_s:
                reason = "pilot input"
            elif now - self._last_gcs > self.gcs_timeout_s:
                reason = "GCS heartbeat"
            if reason:
                self.armed = False
                self.failsafes.append((now, reason))

    def _receive(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "VISION_POSITION_ESTIMATE":
                self.positions.append(Received(time.monotonic(), int(msg.usec),
                                               (msg.x, msg.y, msg.z),
                                               tuple(getattr(msg, "covariance", ()))))
            elif kind == "HEARTBEAT" and msg.get_srcSystem() == 255:
                self.gcs_heartbeats += 1
                self._last_gcs = time.monotonic()
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self.targets.append((time.monotonic(), msg.type_mask, msg.x, msg.y, msg.z,
                                     msg.vx, msg.vy, msg.vz))
            elif kind == "GPS_INPUT":
                self.gps_inputs.append((time.monotonic(), int(msg.time_usec), msg.lat / 1e7,
                                        msg.lon / 1e7, msg.alt, msg.horiz_accuracy))
            elif kind == "MANUAL_CONTROL":
                self.manual_controls.append((time.monotonic(), msg.x, msg.y, msg.z, msg.r))
                if msg.get_srcSystem() == 255:
                    self._last_pilot = self._last_gcs = time.monotonic()
            elif kind == "COMMAND_LONG":
                m = self._mavutil.mavlink
                if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.armed = msg.param1 > 0.5
                    self._last_pilot = self._last_gcs = time.monotonic()   # the clocks start at arming
                    self.conn.mav.command_ack_send(msg.command, m.MAV_RESULT_ACCEPTED)
            elif kind == "BAD_DATA":
                pass
