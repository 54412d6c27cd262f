"""The MAVLink link to a vehicle's autopilot (pymavlink, imported lazily).

Connects over serial, UDP or TCP (pymavlink connection strings: ``udpout:127.0.0.1:14550``,
``udpin:127.0.0.1:14551``, ``tcp:127.0.0.1:5760``, ``/dev/ttyACM0``), sends a GCS heartbeat
at 1 Hz from a background thread, waits for the autopilot's heartbeat and tells PX4 from
ArduPilot (ArduSub). Positions go out as VISION_POSITION_ESTIMATE in the local frame (the tank
frame is LOCAL_NED up to a yaw offset, DESIGN.md), time-stamped with the measurement time and
rate-limited.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from ..errors import HippolocError

GCS_SYSTEM_ID = 255     # ArduSub only takes pilot input and GCS contact from sysid 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER
# An accepted arming is confirmed by the heartbeat within this: ArduSub's 1 Hz heartbeat (it
# sends none on arming itself, ArduSub/mode.cpp sends one on a mode change), and its latency
ARM_CONFIRM_S = 2.5
# What only the autopilot says: taken from its system and component alone (MavlinkLink._read)
AUTOPILOT_STATE = frozenset({"HEARTBEAT", "COMMAND_ACK", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION",
                             "SIM_STATE", "PARAM_VALUE", "NAMED_VALUE_FLOAT", "STATUSTEXT"})


def _mavutil():
    import os

    # MAVLink 2 (extensions such as VISION_POSITION_ESTIMATE.covariance, and signing); pymavlink
    # reads this before its first import.
    os.environ.setdefault("MAVLINK20", "1")
    try:
        from pymavlink import mavutil
    except ImportError:
        raise HippolocError("pymavlink is not installed: pip install 'hippoloc[mavlink]'") from None
    return mavutil


# The attitude variance hippoloc reports (rad^2): it does not estimate attitude and sends
# roll = pitch = yaw = 0, so it says "half a turn, one sigma". It must be finite: ArduPilot
# treats the matrix as unknown only when element 0 is NaN; otherwise it takes the cube root of
# the attitude variances and constrains it, and a NaN there is an internal error
# ("0x400 cnstring_nan") that refuses arming until reboot (FACTS.md, issue 11). PX4 reads the
# same elements as the vision attitude's variance; with this one it fuses no vision attitude.
ATTITUDE_UNKNOWN_VAR_RAD2 = math.pi ** 2


def mavlink_text(field) -> str:
    """A fixed-length MAVLink char field (a parameter id, a value's name) as text: bytes or str
    depending on pymavlink's version, NUL-padded."""
    text = field.decode() if isinstance(field, bytes) else str(field)
    return text.rstrip("\x00")


def covariance_21(P_xyz: np.ndarray) -> list[float]:
    """Upper triangle (row-major, 21 values) of the 6x6 pose covariance (x, y, z, roll, pitch,
    yaw) of VISION_POSITION_ESTIMATE: the position block from the estimate, no correlation
    between position and attitude, and a large finite variance (ATTITUDE_UNKNOWN_VAR_RAD2) for
    the attitude, which hippoloc does not estimate. A position covariance that is not finite
    marks the whole matrix unknown the MAVLink way (NaN in element 0 only)."""
    P = np.asarray(P_xyz, float)
    C = np.zeros((6, 6))
    C[3:, 3:] = np.eye(3) * ATTITUDE_UNKNOWN_VAR_RAD2
    if P.shape == (3, 3) and np.all(np.isfinite(P)):
        C[:3, :3] = P
    else:
        C[0, 0] = np.nan
    iu = np.triu_indices(6)
    return [float(v) for v in C[iu]]


def load_signing_key(path) -> bytes:
    """A MAVLink 2 signing key: a file of 32 raw bytes or 64 hex digits that only its owner
    may read (like an ssh key)."""
    import stat
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise HippolocError("signing key file not found", path)
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise HippolocError(f"signing key file is accessible to others (mode {oct(mode & 0o777)}); "
                            f"chmod 600 it", path)
    data = path.read_bytes()
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if len(data) == 32:
        return data
    raise HippolocError("signing key must be 32 bytes (raw) or 64 hex digits", path)


def is_loopback(url: str) -> bool:
    """True for serial links and for UDP/TCP links whose traffic stays on this machine
    (mavlink_url.py judges the address, not its spelling)."""
    from .mavlink_url import parse_mavlink_url

    return parse_mavlink_url(url).local


def commanding_allowed(url: str, signed: bool, allow_unsigned: bool = False) -> bool:
    """Commands go out signed, or over a loopback or serial link, or when explicitly allowed."""
    return signed or is_loopback(url) or allow_unsigned


def check_commanding(url: str, signing_key: bytes | None, allow_unsigned: bool = False,
                     why: str = "") -> None:
    """One clear error when commanding over ``url`` would be unsigned on a network; the
    commands call it before any link opens, so nothing at all is sent. ``why``: what the
    commands are, for a command whose name does not say it commands."""
    if not commanding_allowed(url, signing_key is not None, allow_unsigned):
        raise HippolocError(f"refusing to command over {url!r} without MAVLink signing{why}: "
                            "give --signing-key, or --allow-unsigned")


# What the control loops read, at the rate they ask for it: neither autopilot streams both
# fast enough unasked (ArduSub LOCAL_POSITION_NED at 3 Hz and ATTITUDE_QUATERNION never; PX4's
# GCS link LOCAL_POSITION_NED at 1 Hz; drivers/mavlink_vehicle_sim.py DEFAULT_STREAMS_S cites
# both sources), so they request them with MAV_CMD_SET_MESSAGE_INTERVAL.
STATE_MESSAGES = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")
STATE_RATE_HZ = 20.0


class StreamClock:
    """The autopilot's clock (its messages' time_boot_ms) on this machine's monotonic clock.
    The offset is the smallest (arrival - time_boot) seen, which is the link's latency at its
    least: a message read late by a starved reader or out of a socket's backlog then carries
    the time it was sent, and its age is its real age (issue 31: the failsafes' 0.5 s judged on
    measurement time, not on a starved thread's clock; before, every message was stamped when
    it was read, so a backlog looked fresh). The offset may grow at
    DRIFT (the two clocks' rates differ by up to that) and starts anew when time_boot goes back
    (the autopilot rebooted)."""

    DRIFT = 1e-4

    def __init__(self):
        self.offset = None
        self._boot = self._local = self._latest = None

    def sent_at(self, now: float, time_boot_ms: int) -> float:
        tb = time_boot_ms / 1000.0
        if self.offset is None or tb < self._boot - 1.0:
            self.offset = now - tb
        else:
            self.offset = min(now - tb, self.offset + self.DRIFT * (now - self._local))
        self._boot, self._local = tb, now
        self._latest = min(tb + self.offset, now)
        return self._latest

    def latest(self, now: float) -> float:
        """The sending time of an unstamped message read ``now``: the stream's last stamped
        message's, carried on by the time since it was read (``now`` before any). Read in a
        backlog right after that message, it is as old as that message; read in step with the
        stream, as fresh as the link's latency."""
        return now if self._latest is None else min(self._latest + (now - self._local), now)


class NeutralSetpoints:
    """A neutral setpoint stream from a background thread while the loop prepares (requests
    its state, localizes, changes mode, arms): PX4 grants OFFBOARD only to a stream at > 2 Hz
    running for > 1 s and leaves it when the stream stops (COM_OF_LOSS_T), however long the
    preparation takes. ``ready()``: the stream has run long enough for the mode change."""

    def __init__(self, links, rate_hz: float = 10.0, warm_up_s: float = 1.5):
        self.links, self.period, self.warm_up_s = list(links), 1.0 / rate_hz, warm_up_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="neutral-setpoints", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            for link in self.links:
                if link.autopilot_alive:
                    link.send_neutral()
            self._stop.wait(self.period)

    def __enter__(self) -> "NeutralSetpoints":
        self._t0 = time.monotonic()
        self._thread.start()
        return self

    def ready(self) -> None:
        """Wait until the stream has run for ``warm_up_s``."""
        time.sleep(max(self._t0 + self.warm_up_s - time.monotonic(), 0.0))

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


class MavlinkLink:
    def __init__(self, url: str, source_system: int = GCS_SYSTEM_ID, rate_limit_hz: float = 30.0,
                 heartbeat_hz: float = 1.0, signing_key: bytes | None = None,
                 allow_unsigned_commands: bool = False, allow_remote_listen: bool = False):
        mavutil = _mavutil()
        self.url = url
        from .mavlink_url import check_listen

        ep = check_listen(url, allow_remote_listen)
        if ep.broadcast and signing_key is None and not allow_unsigned_commands:
            # its heartbeats would go to every host on the network, and the first to answer
            # would become the peer
            raise HippolocError(f"refusing to broadcast unsigned MAVLink over {url!r}: give a "
                                "signing key, or --allow-unsigned")
        self.signed = signing_key is not None
        self.may_command = commanding_allowed(url, self.signed, allow_unsigned_commands)
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                                   source_component=GCS_COMPONENT_ID,
                                                   dialect="ardupilotmega", autoreconnect=True)
        except Exception as exc:  # pymavlink raises OSError, SerialException, ValueError...
            raise HippolocError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        from .mavlink_peer import restrict_to_peer, thread_safe_clients
        from .mavlink_url import parse_mavlink_url

        thread_safe_clients(self.conn)          # its reader thread and the senders share the set
        try:
            restrict_to_peer(self.conn, parse_mavlink_url(url))     # only the peer is heard
        except OSError as exc:
            self.conn.close()
            raise HippolocError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        if signing_key is not None:
            from .mavlink_signing import setup_signing

            setup_signing(self.conn, signing_key)
        self.autopilot: str | None = None
        self.min_interval_s = 1.0 / rate_limit_hz if rate_limit_hz > 0 else 0.0
        self._last_sent = -math.inf
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._hb_period = 1.0 / heartbeat_hz
        self._hb = threading.Thread(target=self._heartbeats, name="gcs-heartbeat", daemon=True)
        self._hb.start()
        self.sent = 0
        self.last_position_sent = None   # (monotonic time, 3x3 covariance) of the last position sent
        self.sim_truth = None            # (monotonic time, lat deg, lon deg, alt m, v_ned) of SIM_STATE
        self.ignore_truth = False        # a study's switch: SIM_STATE no longer read (a sensor dies)
        self.heartbeat_timeout_s = 3.0
        self._last_heartbeat = -math.inf
        import queue

        self._acks: queue.Queue = queue.Queue()
        self.armed = False            # from the autopilot's heartbeat
        # ArduPilot fuses VISION_POSITION_ESTIMATE only with an EKF origin from the client
        # (FACTS.md): (lat deg, lon deg, alt m), sent before the first position and again
        # after the autopilot comes back from a heartbeat loss (it may have rebooted)
        self.ekf_origin: tuple[float, float, float] | None = None
        self._origin_due = True
        self.origins_sent = 0
        self.custom_mode: int | None = None
        self.position = None          # (monotonic time, xyz) of the last LOCAL_POSITION_NED
        # (monotonic time, message, system) of the last position another client sent the
        # autopilot, which forwards it here: an ArduPilot forwards messages without a target
        # (VISION_POSITION_ESTIMATE, GPS_INPUT) to every link it has seen a system on
        # (libraries/GCS_MAVLink/MAVLink_routing.cpp, check_and_forward, rules 2a/2b)
        self.position_source = None
        self.velocity = None          # (monotonic time, vxyz) of the same message
        self._stream_clock = StreamClock()   # the times above are when the autopilot sent them
        self.attitude = None          # (monotonic time, q_wxyz, body rates) of ATTITUDE_QUATERNION
        self.target_system = 1        # the autopilot's system id, once its heartbeat came
        # and its component: a router forwards every system it sees over one peer (and a
        # companion computer shares the autopilot's system id), so what the autopilot says is
        # told by both (issue 32: an ACCEPTED arm from system 7 let a mission go on disarmed)
        self.target_component = 1
        self._box = None              # setpoints must lie in it (set_box)
        self._last_target = None      # the last position setpoint sent
        self._reader = self._ka = None
        self.statustexts: list[str] = []   # the autopilot's STATUSTEXT messages, newest last
        self.named_values: dict = {}       # NAMED_VALUE_FLOAT name -> (monotonic time, value, position)
        import queue

        self._params: queue.Queue = queue.Queue()   # PARAM_VALUE (name, value) as they come
        self._arrivals: dict = {}                    # state message -> (count, last monotonic time)

    def _heartbeats(self) -> None:
        mavutil = _mavutil()
        while not self._stop.is_set():
            with self._lock:
                try:
                    self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                                 mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 mavutil.mavlink.MAV_STATE_ACTIVE)
                except OSError:
                    pass   # the peer is gone for now; the next beat tries again
            self._stop.wait(self._hb_period)

    def wait_autopilot(self, timeout_s: float = 10.0) -> str:
        """Wait for the autopilot's heartbeat; returns 'px4', 'ardupilot' or 'other'."""
        mavutil = _mavutil()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is None or msg.get_srcSystem() == GCS_SYSTEM_ID:
                continue
            if msg.type == mavutil.mavlink.MAV_TYPE_GCS or msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                continue          # a ground station, a companion computer, a camera: no autopilot
            self.autopilot = {mavutil.mavlink.MAV_AUTOPILOT_PX4: "px4",
                              mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(msg.autopilot, "other")
            self.target_system = msg.get_srcSystem()
            self.target_component = msg.get_srcComponent()
            self._last_heartbeat = time.monotonic()
            from .mavlink_peer import pin

            pin(self.conn)          # a listening link: the autopilot's address only, from now on
            self._reader = threading.Thread(target=self._read, name="mavlink-reader", daemon=True)
            self._reader.start()
            return self.autopilot
        raise HippolocError(f"no autopilot heartbeat on {self.url} within {timeout_s:g} s")

    def _position_due(self, force: bool) -> bool:
        """A position may go out now: not rate-limited (unless forced), and the autopilot is
        there (while it is gone, wait for its heartbeat to return)."""
        if not force and time.monotonic() - self._last_sent < self.min_interval_s:
            return False
        return self.autopilot_alive

    def _position_sent(self, P_xyz) -> None:
        self._last_sent = time.monotonic()
        self.sent += 1
        self.last_position_sent = (self._last_sent, np.asarray(P_xyz, float).copy())

    def send_position(self, t_usec: int, p_xyz, P_xyz, force: bool = False) -> bool:
        """VISION_POSITION_ESTIMATE with the measurement time; False when rate-limited."""
        if not self._position_due(force):
            return False
        if self._origin_due and self.ekf_origin is not None and self.autopilot == "ardupilot":
            self.send_ekf_origin(*self.ekf_origin)
        x, y, z = (float(v) for v in p_xyz)
        with self._lock:
            self.conn.mav.vision_position_estimate_send(int(t_usec), x, y, z, 0.0, 0.0, 0.0,
                                                        covariance_21(np.asarray(P_xyz, float)))
        self._position_sent(P_xyz)
        return True

    def send_ekf_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        """SET_GPS_GLOBAL_ORIGIN: where the autopilot's local frame (the tank frame) is."""
        with self._lock:
            self.conn.mav.set_gps_global_origin_send(self.target_system,
                                                     int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)),
                                                     int(round(alt_m * 1000)), int(time.time() * 1e6))
        self._origin_due = False
        self.origins_sent += 1

    def send_gps(self, t_usec: int, lat_deg: float, lon_deg: float, alt_m: float, P_xyz,
                 force: bool = False, v_ned=None, v_sigma: float | None = None) -> bool:
        """GPS_INPUT, as a Water Linked underwater GPS sends it: accuracies from the covariance;
        with ``v_ned`` (north, east, down m/s, from the constant-velocity model) also the
        velocity and its accuracy, otherwise velocities flagged ignored; rate-limited like
        send_position."""
        mavutil = _mavutil()
        if not self._position_due(force):
            return False
        P = np.asarray(P_xyz, float)
        horiz = float(np.sqrt(max(np.linalg.eigvalsh(P[:2, :2]).max(), 0.0)))
        vert = float(np.sqrt(max(P[2, 2], 0.0)))
        m = mavutil.mavlink
        if v_ned is None or not np.all(np.isfinite(v_ned)):
            ignore = (m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | m.GPS_INPUT_IGNORE_FLAG_VEL_VERT
                      | m.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY)
            vn = ve = vd = 0.0
            speed_acc = 0.0
        else:
            ignore = 0
            vn, ve, vd = (float(v) for v in v_ned)
            speed_acc = float(v_sigma) if v_sigma is not None and np.isfinite(v_sigma) else 0.0
        gps_s = t_usec / 1e6 - 315964800 + 18          # GPS epoch and leap seconds
        week, week_ms = int(gps_s // 604800), int((gps_s % 604800) * 1000)
        with self._lock:
            self.conn.mav.gps_input_send(int(t_usec), 0, ignore, week_ms, week, 3,
                                         int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), float(alt_m),
                                         1.0, 1.0, vn, ve, vd, speed_acc, horiz, vert, 10)
        self._position_sent(P)
        return True

    def send_velocity_estimate(self, t_usec: int, v_xyz, Pv_xyz) -> None:
        """VISION_SPEED_ESTIMATE: the tank-frame velocity (LOCAL_NED up to yaw, as the
        positions) with its covariance, stamped with the measurement time. Sent with a
        position, never alone (the position's rate limit applies to the pair)."""
        v = np.asarray(v_xyz, float)
        Pv = np.asarray(Pv_xyz, float)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(Pv))):
            return
        with self._lock:
            self.conn.mav.vision_speed_estimate_send(int(t_usec), float(v[0]), float(v[1]), float(v[2]),
                                                     [float(c) for c in Pv.reshape(9)], 0)

    def keep_alive(self, on: bool = True, rate_hz: float = 2.0) -> None:
        """Neutral MANUAL_CONTROL at ``rate_hz`` while on: ArduSub disarms 3 s after the last
        pilot input, so a vehicle commanded by setpoints needs it."""
        self._keepalive_period = 1.0 / rate_hz if on else None
        if on and self._ka is None:
            def loop():
                while not self._stop.is_set():
                    period = self._keepalive_period
                    if period is None:
                        self._stop.wait(0.1)
                        continue
                    if self.autopilot_alive:
                        self.send_neutral()
                    self._stop.wait(period)

            self._ka = threading.Thread(target=loop, name="manual-control-keepalive", daemon=True)
            self._ka.start()

    def _read(self) -> None:
        """The one reader of the connection once the autopilot is known: heartbeats keep
        ``autopilot_alive`` up, acknowledgements go to ``arm``."""
        from ..ops.priority import urgent_thread

        urgent_thread()          # the loop's positions and failsafes wait on what it reads
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except OSError:
                msg = None
            if msg is None:
                continue
            kind = msg.get_type()
            if kind in AUTOPILOT_STATE and not self._from_autopilot(msg):
                continue                          # another system or component: not the autopilot's
            if kind == "HEARTBEAT":
                if not self.autopilot_alive:
                    self._origin_due = True       # back after a loss: maybe a reboot
                self._last_heartbeat = time.monotonic()
                self.armed = bool(msg.base_mode & 128)       # MAV_MODE_FLAG_SAFETY_ARMED
                self.custom_mode = int(msg.custom_mode)
            elif kind in ("VISION_POSITION_ESTIMATE", "GPS_INPUT") and msg.get_srcSystem() != self.target_system:
                self.position_source = (time.monotonic(), kind, msg.get_srcSystem())
            elif kind == "LOCAL_POSITION_NED":
                now = self._stream_clock.sent_at(time.monotonic(), msg.time_boot_ms)
                self.position = (now, np.array([msg.x, msg.y, msg.z]))
                self.velocity = (now, np.array([msg.vx, msg.vy, msg.vz]))
                self._count_arrival(kind, now)
            elif kind == "ATTITUDE_QUATERNION":
                now = self._stream_clock.sent_at(time.monotonic(), msg.time_boot_ms)
                self.attitude = (now, np.array([msg.q1, msg.q2, msg.q3, msg.q4]),
                                 np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))
                self._count_arrival(kind, now)
            elif kind == "SIM_STATE" and not self.ignore_truth:
                # SITL's truth: lat_int/lon_int in degE7 (its float lat/lon carry degE7 too,
                # libraries/SITL/SITL.cpp), so the integers are read. It has no time of its own:
                # it was sent when the stream's last stamped message was, or later
                now = self._stream_clock.latest(time.monotonic())
                self.sim_truth = (now, msg.lat_int / 1e7, msg.lon_int / 1e7, float(msg.alt),
                                  np.array([msg.vn, msg.ve, msg.vd]))
                self._count_arrival(kind, now)
            elif kind == "COMMAND_ACK" and getattr(msg, "target_system", 0) in (0, self.conn.mav.srcSystem):
                # addressed to us (ArduPilot and PX4 address an ACK to the command's sender,
                # GCS_Common.cpp handle_command_long; 0: a MAVLink 1 ACK without the field)
                self._acks.put(msg)
            elif kind == "PARAM_VALUE":
                self._params.put((mavlink_text(msg.param_id), float(msg.param_value)))
            elif kind == "NAMED_VALUE_FLOAT":
                where = None if self.position is None else self.position[1].copy()
                self.named_values[mavlink_text(msg.name)] = (time.monotonic(), float(msg.value), where)
            elif kind == "STATUSTEXT":
                self.statustexts = (self.statustexts + [str(msg.text)])[-20:]

    @property
    def last_heartbeat(self) -> float:
        """time.monotonic() of the autopilot's last heartbeat (-inf before the first)."""
        return self._last_heartbeat

    def _from_autopilot(self, msg) -> bool:
        return msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == self.target_component

    @property
    def autopilot_alive(self) -> bool:
        """The autopilot's heartbeat came within ``heartbeat_timeout_s``: while it does not,
        nothing but our heartbeat is sent, and everything resumes when it returns."""
        return time.monotonic() - self._last_heartbeat <= self.heartbeat_timeout_s

    def send_neutral(self) -> None:
        """A neutral hold: for ArduSub a centred MANUAL_CONTROL (which also keeps its 3 s
        pilot-input failsafe fed), for PX4 a zero-velocity setpoint in the local frame."""
        if self.autopilot == "px4":
            # velocity only, and also ignoring yaw and yaw rate
            self._local_setpoint(0b0000_1101_1100_0111, v=(0.0, 0.0, 0.0))
        else:
            with self._lock:
                self.conn.mav.manual_control_send(self.target_system, 0, 0, 500, 0, 0)   # z 500: neutral

    def wait_position_source(self, timeout_s: float, fresh_s: float) -> tuple | None:
        """``position_source`` once it has come (waiting up to ``timeout_s``), or None when none
        came or the last is older than ``fresh_s``: whether another client feeds the autopilot."""
        deadline = time.monotonic() + timeout_s
        while self.position_source is None and time.monotonic() < deadline:
            time.sleep(0.05)
        got = self.position_source
        return None if got is None or time.monotonic() - got[0] > fresh_s else got

    def send_manual(self, x: int = 0, y: int = 0, z: int = 500, r: int = 0) -> None:
        """A MANUAL_CONTROL (the pilot's sticks: x forward, y right, r yaw in -1000..1000; z the
        throttle, 0..1000, 500 neutral for ArduSub), e.g. a dive in MANUAL."""
        self._check_command()
        with self._lock:
            self.conn.mav.manual_control_send(self.target_system, int(x), int(y), int(z), int(r), 0)

    def hold(self) -> None:
        """A neutral hold that stops the vehicle whatever mode it is in: PX4, a zero-velocity
        setpoint (send_neutral); ArduSub, a zero velocity as well (in GUIDED it keeps the last
        velocity setpoint for 3 s and ignores pilot input for motion; outside GUIDED it drops
        the setpoint silently), then a centred MANUAL_CONTROL. Like the neutral it is sent over
        any link: it is the safe action. send_neutral alone is the keep-alive, which must not
        cancel a running setpoint."""
        if self.autopilot != "px4":
            self._local_setpoint(0b0000_1111_1100_0111, v=(0.0, 0.0, 0.0))
            self._last_target = None
        self.send_neutral()

    def safe_hold(self) -> str:
        """The hold after a position failsafe, one the autopilot keeps without a position:
        ArduSub ALT_HOLD (depth from its pressure sensor, no horizontal loop: neutral sticks put
        no thrust in; GUIDED at zero velocity would be flown on a dead-reckoned estimate that
        drifts), MANUAL if ALT_HOLD is refused; PX4 a zero-velocity setpoint. Returns the mode."""
        if self.autopilot == "px4":
            self.hold()
            return "OFFBOARD (zero velocity)"
        self.send_neutral()
        for mode in ("ALT_HOLD", "MANUAL"):
            try:
                return self.set_mode(mode)
            except HippolocError:
                continue
        return "the current mode (ALT_HOLD and MANUAL refused)"

    def set_box(self, size_m, margin_m: float = 0.1) -> None:
        """Setpoints must lie in the tank box [0, size] shrunk by ``margin_m``."""
        self._box = (tuple(size_m), float(margin_m))

    def _check_command(self) -> None:
        if not self.may_command:
            raise HippolocError(f"refusing to command over {self.url!r} without MAVLink signing: "
                                "give a signing key, or allow unsigned commands explicitly")

    def check_in_box(self, xyz) -> np.ndarray:
        """``xyz`` as an array, or one clear error when it lies outside the tank box less its margin."""
        from ..config import outside_inner_box

        p = np.asarray(xyz, float)
        why = None if self._box is None else outside_inner_box(p, *self._box)
        if why:
            raise HippolocError(f"setpoint {why}")
        return p

    def send_position_target(self, xyz, repeat: bool = False) -> bool:
        """A position setpoint (SET_POSITION_TARGET_LOCAL_NED), sent once per new target:
        ArduSub restarts its trajectory on every repeat, so repeating one stalls the vehicle
        (``repeat=True`` sends it again anyway: PX4's offboard mode needs a stream).
        A target outside the tank box (minus the margin) is refused."""
        self._check_command()
        p = self.check_in_box(xyz)
        if not repeat and self._last_target is not None and np.array_equal(p, self._last_target):
            return False
        self._local_setpoint(0b0000_1111_1111_1000, p=p)      # position only
        self._last_target = p
        return True

    def send_velocity(self, vxyz, yaw_rad: float | None = None) -> None:
        """A velocity setpoint; velocities are streamed (ArduSub drops one after 3 s). With
        ``yaw_rad`` the setpoint also carries the heading (tank frame, from x towards y): ArduSub
        holds its heading under a yaw-less velocity (a vectored frame strafes, a HippoCampus
        cannot), so a vehicle that must turn to its velocity needs it."""
        self._check_command()
        if yaw_rad is None or not math.isfinite(yaw_rad):
            self._local_setpoint(0b0000_1111_1100_0111, v=vxyz)   # velocity only
        else:
            self._local_setpoint(0b0000_1011_1100_0111, v=vxyz, yaw=yaw_rad)   # velocity and yaw
        self._last_target = None            # after a velocity, a position target is new again

    def _local_setpoint(self, type_mask: int, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), yaw: float = 0.0) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in the local (tank) frame; ``type_mask`` says which of
        position, velocity and yaw the autopilot is to use."""
        mavutil = _mavutil()
        x, y, z = (float(a) for a in p)
        vx, vy, vz = (float(a) for a in v)
        with self._lock:
            self.conn.mav.set_position_target_local_ned_send(
                0, self.target_system, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, type_mask,
                x, y, z, vx, vy, vz, 0, 0, 0, float(yaw), 0)

    def send_attitude_target(self, q_wxyz, thrust: float) -> None:
        """SET_ATTITUDE_TARGET: an attitude (unit quaternion, scalar first, NED) and a thrust in
        [0, 1] (0.5 is neutral for ArduSub's depth axis); body rates are not commanded."""
        self._check_command()
        q = np.asarray(q_wxyz, float)
        if q.shape != (4,) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise HippolocError(f"attitude target must be a unit quaternion (w, x, y, z), got {q.round(4).tolist()}")
        if not 0.0 <= thrust <= 1.0:
            raise HippolocError(f"thrust must be in [0, 1], got {thrust}")
        mask = 0b0000_0111                 # ignore body roll, pitch and yaw rates
        with self._lock:
            self.conn.mav.set_attitude_target_send(0, self.target_system, 1, mask,
                                                   [float(v) for v in q], 0.0, 0.0, 0.0, float(thrust))

    def _command(self, cmd: int, params, timeout_s: float) -> int | None:
        """COMMAND_LONG and its COMMAND_ACK's result (None: no acknowledgement in time)."""
        import queue

        p = list(params) + [0.0] * (7 - len(params))
        while not self._acks.empty():             # acknowledgements of earlier commands
            self._acks.get_nowait()
        with self._lock:
            self.conn.mav.command_long_send(self.target_system, 1, cmd, 0, *p)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                ack = self._acks.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                break
            if ack.command == cmd:
                return int(ack.result)
        return None

    def request_message_interval(self, name: str, rate_hz: float, timeout_s: float = 2.0) -> None:
        """Ask the autopilot to stream message ``name`` at ``rate_hz`` on this link
        (MAV_CMD_SET_MESSAGE_INTERVAL); one clear error when it refuses or does not answer.
        Not a command that moves anything, so it goes out over any link."""
        mavutil = _mavutil()
        msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
        for _ in range(2):           # a lost request or acknowledgement: once more
            result = self._command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                   [float(msg_id), 1e6 / rate_hz], timeout_s / 2)
            if result is not None:
                break
        if result is None:
            raise HippolocError(f"the autopilot did not answer the request for {name} at {rate_hz:g} Hz")
        if result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
            raise HippolocError(f"the autopilot refused to stream {name} at {rate_hz:g} Hz (result {result})")

    def request_state(self, rate_hz: float = STATE_RATE_HZ, timeout_s: float = 5.0) -> None:
        """Request the state the control loops read (STATE_MESSAGES) and wait until each has
        arrived at least three times since: a loop must not arm on a vehicle whose state it
        does not get. The error names what is missing (an ArduSub sends LOCAL_POSITION_NED
        only once its EKF has a position: positions must be reaching it)."""
        self._arrivals.clear()
        for name in STATE_MESSAGES:
            self.request_message_interval(name, rate_hz)
        deadline = time.monotonic() + timeout_s
        while True:
            missing = [n for n in STATE_MESSAGES if self._arrivals.get(n, (0, None))[0] < 3]
            if not missing:
                return
            if time.monotonic() > deadline:
                hint = (" (ArduPilot reports a position only once its EKF has one: are positions "
                        "being sent, and `hippoloc autopilot setup` done?)"
                        if "LOCAL_POSITION_NED" in missing and self.autopilot == "ardupilot" else "")
                raise HippolocError(f"requested {', '.join(STATE_MESSAGES)} at {rate_hz:g} Hz, but no "
                                    f"{' or '.join(missing)} arrived within {timeout_s:g} s{hint}")
            time.sleep(0.02)

    def request_truth(self, rate_hz: float = STATE_RATE_HZ, timeout_s: float = 3.0) -> bool:
        """Ask for SIM_STATE, the simulator's truth, which only a simulated autopilot (SITL,
        vehicle-sim) has: True once it arrives, False when the autopilot refuses or never
        sends it (a real vehicle)."""
        try:
            self.request_message_interval("SIM_STATE", rate_hz)
        except HippolocError:
            return False
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.sim_truth is not None:
                return True
            time.sleep(0.02)
        return False

    def _count_arrival(self, kind: str, now: float) -> None:
        """How many of a state message arrived since request_state asked, and when last."""
        n, _ = self._arrivals.get(kind, (0, now))
        self._arrivals[kind] = (n + 1, now)

    def _param_answer(self, name: str, timeout_s: float) -> float | None:
        import queue

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                got, value = self._params.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                break
            if got == name:
                return value
        return None

    def get_param(self, name: str, timeout_s: float = 2.0, tries: int = 3) -> float | None:
        """A parameter's value (PARAM_REQUEST_READ, answered by PARAM_VALUE); None when the
        autopilot has no such parameter (it does not answer). Asked again on a lost reply."""
        for _ in range(tries):
            with self._lock:
                self.conn.mav.param_request_read_send(self.target_system, 1, name.encode(), -1)
            value = self._param_answer(name, timeout_s / tries)
            if value is not None:
                return value
        return None

    def set_param(self, name: str, value: float, timeout_s: float = 2.0, tries: int = 3) -> float | None:
        """PARAM_SET, and the value the autopilot reports back (its PARAM_VALUE echo)."""
        mavutil = _mavutil()
        self._check_command()
        for _ in range(tries):
            with self._lock:
                self.conn.mav.param_set_send(self.target_system, 1, name.encode(), float(value),
                                             mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            got = self._param_answer(name, timeout_s / tries)
            if got is not None:
                return got
        return None

    def reboot(self, timeout_s: float = 3.0) -> bool:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (reboot the autopilot); True when accepted."""
        mavutil = _mavutil()
        self._check_command()
        result = self._command(mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, [1.0], timeout_s)
        return result == mavutil.mavlink.MAV_RESULT_ACCEPTED

    def arm(self, arm: bool = True, timeout_s: float = 3.0, confirm: bool = True) -> bool:
        """MAV_CMD_COMPONENT_ARM_DISARM; True when the autopilot accepted it and its heartbeat
        then says so (MAV_MODE_FLAG_SAFETY_ARMED), within ``timeout_s``. The acknowledgement
        alone is not the state: an autopilot may disarm again at once (ArduSub's pre-arm and
        pilot-input checks), and ArduSub sends no heartbeat on arming (only on a mode change,
        ArduSub/mode.cpp), so the confirmation takes up to its 1 Hz period. ``confirm``
        False: the acknowledgement's word only, for a caller that cannot wait that second
        (the control loop, whose positions must keep going out) and checks ``armed`` itself
        (ARM_CONFIRM_S). Refused, with one line, over a network link without signing unless
        allowed."""
        mavutil = _mavutil()
        self._check_command()
        deadline = time.monotonic() + timeout_s
        result = self._command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0], timeout_s)
        if result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
            return False
        if not confirm:
            return True
        while self.armed != arm and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(0.02)
        return self.armed == arm

    def arm_or_fail(self, who: str = "", confirm: bool = True) -> None:
        """Arm, or one clear error saying what the autopilot said (its last STATUSTEXT, e.g.
        ArduPilot's "Arm: Internal errors"); ``confirm`` as for arm()."""
        if not self.arm(True, confirm=confirm):
            said = f" (it said: {self.statustexts[-1]})" if self.statustexts else ""
            raise HippolocError(f"{who}the autopilot did not accept arming{said}")

    def set_mode(self, name: str, timeout_s: float = 3.0) -> str:
        """Change the flight mode (a generic name, drivers/autopilot_modes.py, or the autopilot's
        own) with MAV_CMD_DO_SET_MODE; returns the mode's own name once the autopilot has
        accepted it, and raises one clear error when it refuses or does not answer."""
        from .autopilot_modes import mode_number, resolve

        mavutil = _mavutil()
        self._check_command()
        own = resolve(self.autopilot or "ardupilot", name)
        p2, p3, _ = mode_number(self.autopilot or "ardupilot", own)
        result = self._command(mavutil.mavlink.MAV_CMD_DO_SET_MODE,
                               [mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2, p3], timeout_s)
        if result is None:
            raise HippolocError(f"mode {own}: the autopilot did not answer within {timeout_s:g} s")
        if result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
            why = {mavutil.mavlink.MAV_RESULT_DENIED: "denied", mavutil.mavlink.MAV_RESULT_FAILED: "failed",
                   mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
                   mavutil.mavlink.MAV_RESULT_UNSUPPORTED: "unsupported"}.get(result, f"result {result}")
            hint = (" (PX4 enters OFFBOARD only after setpoints at > 2 Hz for > 1 s)"
                    if own == "OFFBOARD" else "")
            raise HippolocError(f"mode {own} refused by the autopilot: {why}{hint}")
        return own

    @property
    def mode(self) -> str | None:
        """The autopilot's mode by name, from its last heartbeat."""
        from .autopilot_modes import mode_name

        return None if self.custom_mode is None else mode_name(self.autopilot or "ardupilot", self.custom_mode)

    def close(self) -> None:
        self._stop.set()
        self._hb.join(timeout=2)
        for t in (self._reader, self._ka):
            if t is not None:
                t.join(timeout=2)
        self.conn.close()
