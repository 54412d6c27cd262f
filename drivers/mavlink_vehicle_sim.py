"""A MAVLink vehicle in pure Python for tests and rehearsals (``hippoloc vehicle-sim``).

It plays the autopilot's side of the link as ArduSub (MAV_TYPE_SUBMARINE,
MAV_AUTOPILOT_ARDUPILOTMEGA) or PX4. The vehicle is the 6-DOF model (hippoloc/vehicle,
docs/vehicle.md) driven by the autopilot's inner loops (hippoloc/control/inner_loops.py):
attitude targets are tracked by the geometric attitude law, velocities (sent, or asked for by
the autopilot's own position logic below, with its speed and acceleration limits) by a
velocity loop that points the vehicle along the force it needs. ``dynamics="kinematic"`` keeps
the earlier point mass (a speed limit, an acceleration limit, a first-order velocity lag). It
streams what the autopilot streams by default (DEFAULT_STREAMS_S: ArduSub LOCAL_POSITION_NED
at 3 Hz and no ATTITUDE_QUATERNION; PX4 LOCAL_POSITION_NED at 1 Hz) and what a client asked for
on its link with MAV_CMD_SET_MESSAGE_INTERVAL, and its armed state and mode in its heartbeat. It records every VISION_POSITION_ESTIMATE, GPS_INPUT, setpoint, MANUAL_CONTROL
and GCS heartbeat it receives (with the time it received it), and reproduces the autopilot
behaviours of FACTS.md:

ArduSub
    disarms 3 s after the last pilot input (MANUAL_CONTROL) and 5 s after the last GCS
    heartbeat, both only from sysid 255; takes setpoints only in GUIDED (others are dropped
    silently); every SET_POSITION_TARGET restarts the trajectory from rest, so repeating one at
    10 Hz stalls the vehicle; a velocity setpoint lapses after 3 s. A velocity setpoint steers
    the heading only through its yaw field: with yaw ignored ArduSub holds the heading it had
    (a vectored frame strafes; the HippoCampus, with no lateral thrust, moves only along its
    own axis), with a yaw it turns there at 60 deg/s (ArduSub mode_guided.cpp
    guided_set_yaw_state, config.h AUTO_YAW_SLEW_RATE).
PX4
    enters OFFBOARD only after setpoints at > 2 Hz for > 1 s (else the mode change is denied),
    and leaves it for AUTO.LOITER (a failsafe) when setpoints stop for 1 s.
Both
    with a signing key, commands must be signed with it (unsigned positions and heartbeats pass).
ArduSub's covariance check
    a VISION_POSITION_ESTIMATE whose covariance is not marked unknown (element 0 NaN) but has
    a NaN among the position or attitude variances raises internal error 0x400
    ("cnstring_nan", as ArduPilot's constrain of cbrt(NaN) does), announced by STATUSTEXT;
    from then on arming fails ("Arm: Internal errors") until the vehicle is restarted.
ArduPilot's EKF
    every position it fuses (by the route its parameters take) goes into a model of EKF3
    (autopilot_ekf.py: lag behind positions the IMU does not see, noise floors, rate caps,
    gate); ``ekf_track``/``ekf_errors()`` say what the autopilot would have believed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .autopilot_modes import mode_name, mode_number

MAX_SPEED_M_S = 0.3        # a HippoCampus-class vehicle: ~0.3 m/s cruising in a tank
# What each autopilot streams unasked, as intervals (s); anything else only after a
# MAV_CMD_SET_MESSAGE_INTERVAL. ArduSub: SR*_POSITION 3 Hz carries LOCAL_POSITION_NED,
# SR*_EXTRA1 10 Hz carries ATTITUDE (Euler); ATTITUDE_QUATERNION is in no stream at all
# (ArduPilot libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp: AP_MAV_DEFAULT_STREAM_RATE_* for
# APM_BUILD_ArduSub and STREAM_POSITION_msgs / STREAM_EXTRA1_msgs). PX4 on a normal-mode link
# (the GCS port): LOCAL_POSITION_NED 1 Hz, ATTITUDE_QUATERNION 10 Hz (PX4
# src/modules/mavlink/mavlink_main.cpp, configure_streams, MAVLINK_MODE_NORMAL).
DEFAULT_STREAMS_S = {
    "ardupilot": {"LOCAL_POSITION_NED": 1 / 3, "ATTITUDE": 0.1},
    "px4": {"LOCAL_POSITION_NED": 1.0, "ATTITUDE_QUATERNION": 0.1},
}
YAW_SLEW_RAD_S = np.radians(60.0)     # ArduSub config.h AUTO_YAW_SLEW_RATE
YAW_IGNORE = 1 << 10                  # POSITION_TARGET_TYPEMASK_YAW_IGNORE
LOG_MAX = 20000            # entries each record keeps (a stream of 100k would otherwise be 60 MB)


def _log() -> deque:
    """A record of what the vehicle received or did, bounded: a flood of any message (unsigned
    positions and GPS_INPUT pass a signed link, issue 21) cannot fill memory; the newest
    LOG_MAX entries are kept."""
    return deque(maxlen=LOG_MAX)


MAX_ACCEL_M_S2 = 0.2
VELOCITY_LAG_S = 0.3
TICK_S = 0.02
MAX_CATCH_UP_S = 0.5
PILOT_MODES = ("MANUAL", "STABILIZE", "ALT_HOLD", "ACRO")
GCS_REPIN_S = 1.5
SITL_HOME = (-35.363261, 149.165230, 584.0)   # ArduPilot SITL's default location (CMAC)


def _vision_pos_err(cov) -> float:
    """AP_VisualOdom's posErr: cube root of the sum of the squared position variances (the
    covariance unknown, element 0 NaN: 0, so the EKF's floor applies)."""
    if len(cov) < 12 or not np.isfinite(cov[0]):
        return 0.0
    err = float(np.cbrt(cov[0] ** 2 + cov[6] ** 2 + cov[11] ** 2))
    return err if np.isfinite(err) else 0.0


@dataclass
class Received:
    t_wall: float
    usec: int
    xyz: tuple[float, float, float]
    covariance: tuple[float, ...]


# What a send on a udpin link may raise: OSError with no peer yet, and RuntimeError when the
# receiving thread adds a new peer to pymavlink's set of clients while the send iterates it
# ("Set changed size during iteration", mavutil.mavudp.write): that one message is lost, as a
# datagram may be, instead of the sending thread (seen once in a full suite run, killing the
# simulator's stream thread mid-test)
SEND_ERRORS = (OSError, RuntimeError)


@dataclass
class VehicleSim:
    url: str = "udpin:127.0.0.1:14550"
    autopilot: str = "ardusub"          # or "px4"
    # More links to the same vehicle, as an autopilot has several ports (or mavlink-router
    # gives it): e.g. one for `localize`'s positions, one for `command`'s mission. pymavlink's
    # udpin answers only the last peer it heard, so two clients need two links.
    extra_urls: tuple = ()
    system_id: int = 1
    start_position_m: tuple = (1.0, 1.0, 0.5)
    positions: deque = field(default_factory=_log)
    gcs_heartbeats: int = 0
    signing_key: bytes | None = None    # with a key, commands must be signed with it
    armed: bool = False
    rejected_commands: int = 0
    manual_controls: deque = field(default_factory=_log)   # (t_wall, x, y, z, r)
    gps_inputs: deque = field(default_factory=_log)        # (t_wall, usec, lat_deg, lon_deg, alt_m, h_acc)
    gps_velocities: deque = field(default_factory=_log)    # (t_wall, usec, vn, ve, vd, speed_acc) when not ignored
    velocities: deque = field(default_factory=_log)        # VISION_SPEED_ESTIMATE (t_wall, usec, vx, vy, vz)
    targets: deque = field(default_factory=_log)           # (t_wall, type_mask, x, y, z, vx, vy, vz)
    attitude_targets: deque = field(default_factory=_log)  # (t_wall, q_wxyz, thrust)
    dropped_targets: int = 0                              # ArduSub: setpoints outside GUIDED
    failsafes: deque = field(default_factory=_log)         # (t_wall, reason)
    mode_changes: deque = field(default_factory=_log)      # (t_wall, mode name, accepted)
    ekf_origins: deque = field(default_factory=_log)       # (t_wall, lat_deg, lon_deg, alt_m)
    pilot_input_timeout_s: float = 3.0                    # ArduSub: no MANUAL_CONTROL for this long
    gcs_timeout_s: float = 5.0                            # ArduSub: no GCS heartbeat for this long
    velocity_lapse_s: float = 3.0                         # ArduSub: a velocity setpoint lasts this long
    offboard_loss_s: float = 1.0                          # PX4: no setpoint for this long in OFFBOARD
    offboard_warmup_s: float = 1.0                        # PX4: setpoints for this long before OFFBOARD
    dynamics: str = "6dof"                                # or "kinematic"
    vehicle_file: str | None = None                       # the 6-DOF vehicle (default: the bundled one)
    attitude_timeout_s: float = 0.5                       # an attitude target older than this is dropped
    report_position: bool = True                          # False: LOCAL_POSITION_NED stops (a lost fix)
    report_truth: bool = True                             # False: SIM_STATE stops (the simulator's truth)
    # Where the autopilot's position comes from (ArduSub): "external", only from the positions
    # it fuses (VISION_POSITION_ESTIMATE / GPS_INPUT by its parameters), as a real ArduSub in a
    # tank, which has no GPS; "builtin", its own source (a DVL and a positioning system wired
    # to it), which earlier rehearsals assumed. PX4 is always "builtin" here.
    nav: str = "external"
    # ArduSub dead reckoning after the last fused position: the EKF's estimate holds for a few
    # seconds, then its velocity error grows as from an uncorrected accelerometer bias until
    # aiding stops. Measured on ArduSub SITL (master of 2025-09, vectored frame, vehicle at
    # rest, VISION_POSITION_ESTIMATE at 5 Hz then none): the reported position stayed within
    # 5 cm for ~6 s, then ran off as 0.5 a (t - 6 s)^2 with a = 0.028 m/s^2 (0.23 m at 10 s,
    # 1.4 m at 16 s). issue 18 saw "EKF3 IMU0 stopped aiding" 15 s after the loss.
    dead_reckoning_hold_s: float = 6.0
    dead_reckoning_bias_m_s2: object = 0.028        # m/s^2, or an (x, y, z) vector
    aiding_timeout_s: float = 15.0
    # A simulated field (explore/fleet.TruthField) the vehicle samples at 1 Hz and reports as
    # NAMED_VALUE_FLOAT "conc", "flow_x", "flow_y" (with this noise variance); its flow also
    # carries the vehicle along
    sample_field: object = None
    field_noise_var: tuple = (0.3, 0.05)
    field_seed: int = 0
    internal_errors: int = 0                              # ArduPilot's internal-error bitmask
    statustexts: deque = field(default_factory=_log)       # (t_wall, text) sent to the GCS
    # Parameters: "configured" (set up for hippoloc's positions, as every earlier rehearsal
    # assumed) or "stock" (the firmware's defaults: external positions are not fused until
    # `hippoloc autopilot setup` and a reboot). Those marked reboot take effect only then.
    params_profile: str = "configured"
    allow_remote_listen: bool = False                     # bind beyond loopback (udpin:0.0.0.0 ...)
    reboots: int = 0
    positions_fused: int = 0                              # positions the EKF would take
    # ArduPilot's EKF fed with the external positions (drivers/autopilot_ekf.py): what the
    # autopilot would believe, against what was sent: (t_wall, sent x, y, EKF x, y). The
    # reported LOCAL_POSITION_NED stays the vehicle's true position.
    ekf_track: deque = field(default_factory=_log)

    def __post_init__(self):
        from .mavlink_link import _mavutil

        mavutil = _mavutil()
        self._mavutil = mavutil
        self._ap = "px4" if self.autopilot == "px4" else "ardupilot"
        self.mode = "MANUAL"
        self.p = np.array(self.start_position_m, float)
        self.v = np.zeros(3)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.w = np.zeros(3)
        self._attitude = None                  # (time, q_wxyz, thrust) of the attitude target
        self._field_rng = np.random.default_rng(self.field_seed)
        if self.dynamics == "6dof":
            from ..control.inner_loops import InnerLoops
            from ..vehicle import default_vehicle, load_vehicle
            from ..vehicle.dynamics import rest_state
            from ..vehicle.simulator import VehicleSimulator

            params = load_vehicle(self.vehicle_file) if self.vehicle_file else default_vehicle()
            self.plant = VehicleSimulator(params, rest_state(self.p))
            self.inner = InnerLoops(params)
        elif self.dynamics != "kinematic":
            raise ValueError("dynamics must be 6dof or kinematic")
        from .autopilot_params import sim_params

        self.params = sim_params(self._ap, self.params_profile)      # what PARAM_* see
        self._active = dict(self.params)                             # what the firmware runs on
        self._lock = threading.Lock()
        from .mavlink_url import check_local

        for u in (self.url, *self.extra_urls):
            check_local(u, self.allow_remote_listen)     # nothing beyond this machine unasked
        self.conns = [mavutil.mavlink_connection(u, source_system=self.system_id, source_component=1,
                                                 dialect="ardupilotmega")
                      for u in (self.url, *self.extra_urls)]
        self.conn = self.conns[0]
        from .mavlink_peer import restrict_to_peer
        from .mavlink_url import parse_mavlink_url

        from .mavlink_peer import thread_safe_clients

        for u, conn in zip((self.url, *self.extra_urls), self.conns):
            # only its client is heard; a new one (the next command) once the last one has
            # missed its 1 Hz heartbeat by half a period
            restrict_to_peer(conn, parse_mavlink_url(u), repin_after_s=GCS_REPIN_S)
            thread_safe_clients(conn)       # its stream thread writes while its receiver reads
        if self.signing_key is not None:
            # Unsigned heartbeats and positions pass (ArduPilot, too, accepts some traffic
            # unsigned); an unsigned or wrongly signed command is dropped. pymavlink drops
            # messages with a bad signature before they reach us; unsigned ones come to this
            # callback.
            m = mavutil.mavlink

            def allow_unsigned(mav, msg_id):
                ok = msg_id in (m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE,
                                m.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE,
                                m.MAVLINK_MSG_ID_GPS_INPUT)
                if not ok:
                    self.rejected_commands += 1
                return ok

            from .mavlink_signing import setup_signing

            for conn in self.conns:
                setup_signing(conn, self.signing_key, allow_unsigned)
        self._stop = threading.Event()
        now = time.monotonic()
        self._last_pilot = self._last_gcs = now
        self._manual = np.zeros(3)             # MANUAL_CONTROL as a velocity demand
        self._target = None                    # (start time, position) of the position trajectory
        self._velocity = None                  # (time, velocity) of the velocity setpoint
        if self.nav not in ("external", "builtin"):
            raise ValueError("nav must be external or builtin")
        self._last_fused = None                # ArduSub, nav external: when a position last fused
        self._p_err = np.zeros(3)              # ... and its estimate's error since (dead reckoning)
        self._v_err = np.zeros(3)
        self._frozen = None                    # ... aiding stopped: the position it keeps
        if np.ndim(self.dead_reckoning_bias_m_s2) == 0:      # a size: in a seeded direction
            bias_dir = np.random.default_rng(self.system_id).normal(size=2)
            self._bias = np.r_[bias_dir / np.linalg.norm(bias_dir) * self.dead_reckoning_bias_m_s2, 0.0]
        else:                                                # the vector itself (x, y, z)
            self._bias = np.asarray(self.dead_reckoning_bias_m_s2, float).reshape(3)
        self._yaw_goal = None                  # ArduSub GUIDED: the heading it turns to (rad)
        self._yaw_cmd = None                   # ... and where its 60 deg/s slew has got
        self._setpoint_times: deque = deque(maxlen=64)
        self._ekf = None                       # (route, ExternalNavEKF) once positions are fused
        # per link, as an autopilot keeps stream rates per channel: message name -> interval (s)
        self.streams = [dict(DEFAULT_STREAMS_S[self._ap]) for _ in self.conns]
        self._stream_sent = [dict() for _ in self.conns]       # name -> time last sent
        self._peer_seen: set = set()       # links a client has been heard on (ids of conns)
        self._threads = [threading.Thread(target=self._receive, args=(conn,), daemon=True) for conn in self.conns]
        self._threads += [threading.Thread(target=self._beat, daemon=True),
                          threading.Thread(target=self._run, daemon=True)]

    def start(self) -> "VehicleSim":
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        for conn in self.conns:
            conn.close()

    def _broadcast(self, send) -> None:
        """``send(conn)`` on every link; a link with no peer yet (udpin) is skipped."""
        for conn in self.conns:
            try:
                send(conn)
            except SEND_ERRORS:
                pass

    # -- what the vehicle says ------------------------------------------------------------
    def _heartbeat(self, conn) -> None:
        m = self._mavutil.mavlink
        ap = m.MAV_AUTOPILOT_PX4 if self._ap == "px4" else m.MAV_AUTOPILOT_ARDUPILOTMEGA
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        custom = mode_number(self._ap, self.mode)[2]
        state = m.MAV_STATE_ACTIVE if self.armed else m.MAV_STATE_STANDBY
        try:
            conn.mav.heartbeat_send(m.MAV_TYPE_SUBMARINE, ap, base, custom, state)
        except SEND_ERRORS:
            pass                         # a link with no peer yet (udpin)

    def _beat(self) -> None:
        while not self._stop.is_set():
            for conn in self.conns:
                self._heartbeat(conn)
            self._stop.wait(1.0)

    # -- the vehicle ----------------------------------------------------------------------
    def _run(self) -> None:
        """Failsafes and steps of TICK_S until the vehicle's clock has caught up with the wall
        clock, then the streams that are due. The vehicle moves in real time however late this
        thread wakes on a loaded machine (a real autopilot's physics does not slow down with
        its companion computer); a stall beyond MAX_CATCH_UP_S is lost, not replayed."""
        k = 0
        sim_t = time.monotonic()
        while not self._stop.wait(TICK_S):
            now = time.monotonic()
            sim_t = max(sim_t, now - MAX_CATCH_UP_S)
            with self._lock:
                while sim_t + TICK_S <= now:
                    sim_t += TICK_S
                    self._failsafe(sim_t)
                    self._dead_reckon(sim_t)
                    self._step(sim_t)
                    k += 1
                    if self._ekf is not None:
                        self._ekf[1].inertial(sim_t, self.p, self.v)
                    if self.sample_field is not None and k % 50 == 0:
                        self._report_field(sim_t, self.p.copy())
                q, w = self.q.copy(), self.w.copy()
                est = self.estimate(now)
                est = None if est is None else (est[0].copy(), est[1].copy())
                truth = (self.p.copy(), self.v.copy())
            self._send_streams(now, est, truth, q, w)

    def _send_streams(self, now: float, est, truth, q, w) -> None:
        """Each link's streams that are due (at most one message per name per tick):
        LOCAL_POSITION_NED the autopilot's estimate ``est`` (none without one), SIM_STATE the
        simulator's ``truth``."""
        from ..vehicle.attitude import euler_zyx

        ms = int(now * 1000) & 0xFFFFFFFF
        for conn, streams, sent in zip(self.conns, self.streams, self._stream_sent):
            for name, interval in list(streams.items()):   # the receiver may change them
                if now - sent.get(name, -np.inf) < interval - 0.5 * TICK_S:
                    continue
                sent[name] = now
                try:
                    if name == "LOCAL_POSITION_NED":
                        if self.report_position and est is not None:
                            conn.mav.local_position_ned_send(ms, *est[0], *est[1])
                    elif name == "SIM_STATE":
                        if self.report_truth:
                            self._send_sim_state(conn, truth, q, w)
                    elif name == "ATTITUDE_QUATERNION":
                        conn.mav.attitude_quaternion_send(ms, *q, *w)
                    elif name == "ATTITUDE":
                        roll, pitch, yaw = euler_zyx(q)
                        conn.mav.attitude_send(ms, roll, pitch, yaw, *w)
                except SEND_ERRORS:
                    pass            # a link with no peer yet (udpin)

    def _send_sim_state(self, conn, truth, q, w) -> None:
        """SIM_STATE as ArduPilot's SITL sends it (libraries/SITL/SITL.cpp sim_state_send):
        the true attitude, and the true position as latitude and longitude (lat_int, lon_int in
        degE7; the float fields carry degE7 too there), here from the client's EKF origin (else
        SITL's default home), whose local frame is the tank's."""
        from ..vehicle.attitude import euler_zyx

        p, v = truth
        lat0, lon0, alt0 = self.ekf_origins[-1][1:] if self.ekf_origins else SITL_HOME
        r = 6378137.0
        lat = lat0 + np.degrees(p[0] / r)
        lon = lon0 + np.degrees(p[1] / (r * np.cos(np.radians(lat0))))
        roll, pitch, yaw = (float(a) for a in euler_zyx(q))
        conn.mav.sim_state_send(*(float(c) for c in q), roll, pitch, yaw, 0.0, 0.0, 0.0, *(float(c) for c in w),
                                float(lat * 1e7), float(lon * 1e7), float(alt0 - p[2]), 0.0, 0.0,
                                float(v[0]), float(v[1]), float(v[2]), int(round(lat * 1e7)), int(round(lon * 1e7)))

    def _set_message_interval(self, conn, msg) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL on the link it came by: param1 the message id, param2
        the interval in us, 0 = the default rate, -1 = stop (ArduPilot GCS_Common.cpp
        GCS_MAVLINK::set_message_interval; PX4 answers the same way)."""
        m = self._mavutil.mavlink
        names = {m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
                 m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION",
                 m.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
                 m.MAVLINK_MSG_ID_SIM_STATE: "SIM_STATE"}     # a simulator's (SITL) message
        if not (np.isfinite(msg.param1) and np.isfinite(msg.param2)):
            return m.MAV_RESULT_DENIED
        name = names.get(int(msg.param1))
        interval_us = float(msg.param2)
        if name is None or (interval_us < 0 and interval_us != -1):
            return m.MAV_RESULT_DENIED
        streams = self.streams[self.conns.index(conn)]
        if interval_us == -1:
            streams.pop(name, None)
        elif interval_us == 0:
            default = DEFAULT_STREAMS_S[self._ap].get(name)
            if default is None:
                streams.pop(name, None)
            else:
                streams[name] = default
        else:
            streams[name] = max(min(interval_us, 60e6), 1e3) / 1e6
        return m.MAV_RESULT_ACCEPTED

    def _report_field(self, now: float, p) -> None:
        """One field sample at the vehicle's position: NAMED_VALUE_FLOAT (name <= 10 chars)."""
        ms = int(now * 1000) & 0xFFFFFFFF
        c = float(self.sample_field.concentration(p[:2]))
        fl = self.sample_field.flow(p[:2])
        nc, nf = (np.sqrt(v) for v in self.field_noise_var)
        vals = (("conc", c + nc * self._field_rng.standard_normal()),
                ("flow_x", fl[0] + nf * self._field_rng.standard_normal()),
                ("flow_y", fl[1] + nf * self._field_rng.standard_normal()))
        for name, v in vals:
            self._broadcast(lambda conn: conn.mav.named_value_float_send(ms, name.encode(), float(v)))

    def _failsafe(self, now: float) -> None:
        if self._ap == "px4":
            # PX4's failsafe selects no action while disarmed (commander/failsafe/framework.cpp,
            # FailsafeBase::getSelectedAction: "if (!state.armed) ... Action::None"): a stream
            # that stops after disarming is no offboard loss
            if (self.armed and self.mode == "OFFBOARD" and self._setpoint_times
                    and now - self._setpoint_times[-1] > self.offboard_loss_s):
                self.mode = "AUTO.LOITER"
                self.failsafes.append((now, "offboard loss"))
            return
        if not self.armed:
            return
        reason = None
        if now - self._last_pilot > self.pilot_input_timeout_s:
            # ArduSub failsafe.cpp, Sub::failsafe_pilot_input_check (50 Hz): no MANUAL_CONTROL for
            # FS_PILOT_TIMEOUT (3 s): "Lost manual control" at MAV_SEVERITY_CRITICAL, neutral
            # controls, and with FS_PILOT_INPUT = disarm (its default) a disarm
            reason = "pilot input"
            self.statustexts.append((now, "Lost manual control"))
            self._broadcast(lambda c: c.mav.statustext_send(2, b"Lost manual control"))
        elif now - self._last_gcs > self.gcs_timeout_s:
            reason = "GCS heartbeat"
        if reason:
            self.armed = False
            self.failsafes.append((now, reason))

    # -- the autopilot's own estimate (ArduSub, nav external) -----------------------------
    @property
    def _external(self) -> bool:
        return self._ap == "ardupilot" and self.nav == "external"

    def position_ok(self, now: float) -> bool:
        """ArduSub's position_ok (system.cpp): the EKF has a horizontal position: here, a
        position fused within aiding_timeout_s (or the autopilot's own source)."""
        if not self._external:
            return True
        return self._last_fused is not None and now - self._last_fused <= self.aiding_timeout_s

    def estimate(self, now: float):
        """(position, velocity) the autopilot believes and reports in LOCAL_POSITION_NED, or
        None before it has one (ArduPilot sends no LOCAL_POSITION_NED without an EKF position:
        GCS_MAVLINK::send_local_position)."""
        if not self._external:
            return self.p, self.v
        if self._last_fused is None:
            return None
        if self._frozen is not None:            # EKF3 without aiding: a constant position
            return self._frozen, np.zeros(3)
        return self.p + self._p_err, self.v + self._v_err

    def _dead_reckon(self, now: float) -> None:
        """After the positions stop the estimate drifts: velocity error from the bias, position
        error from the velocity error; when aiding stops the EKF keeps the position it has."""
        if not self._external or self._last_fused is None:
            return
        since = now - self._last_fused
        if since > self.aiding_timeout_s:
            if self._frozen is None:
                self._frozen = self.p + self._p_err
                self.statustexts.append((now, "EKF3 IMU0 stopped aiding"))
                self._broadcast(lambda c: c.mav.statustext_send(6, b"EKF3 IMU0 stopped aiding"))
        elif since > self.dead_reckoning_hold_s:
            self._v_err += self._bias * TICK_S
            self._p_err += self._v_err * TICK_S

    def _fused(self, now: float) -> None:
        """A position reached the EKF: the estimate is pulled back to the truth (an
        idealisation: ArduPilot's EKF converges over its gate and reset logic)."""
        self._last_fused = now
        self._p_err[:] = 0.0
        self._v_err[:] = 0.0
        self._frozen = None

    def _demand(self, now: float) -> np.ndarray:
        """The velocity the autopilot asks for in its mode, for the true vehicle: its
        controllers act on its estimate, so a velocity error in it is a true velocity the other
        way (dead reckoning, ArduSub)."""
        return self._demand_on_estimate(now) - (self._v_err if self._external and self.mode == "GUIDED" else 0.0)

    def _demand_on_estimate(self, now: float) -> np.ndarray:
        """The velocity the autopilot asks for in its mode."""
        if not self.armed:
            return np.zeros(3)
        mode = self.mode
        if mode in ("GUIDED", "OFFBOARD"):
            if self._velocity is not None and (self._ap == "px4" or now - self._velocity[0] <= self.velocity_lapse_s):
                return self._velocity[1]
            if self._target is not None:
                t0, target = self._target
                est = self.estimate(now)
                d = target - (self.p if est is None else est[0])
                dist = float(np.linalg.norm(d))
                if dist < 1e-4:
                    return np.zeros(3)
                # ArduSub: a trajectory from rest at each new target (so repeats stall it);
                # both: braking in time to stop at the target
                ramp = MAX_ACCEL_M_S2 * (now - t0) if self._ap == "ardupilot" else np.inf
                speed = min(MAX_SPEED_M_S, ramp, np.sqrt(2 * MAX_ACCEL_M_S2 * dist), dist / VELOCITY_LAG_S)
                return d / dist * speed
            return np.zeros(3)
        if mode == "SURFACE":
            return np.array([0.0, 0.0, -0.2 if self.p[2] > 0 else 0.0])
        if mode in PILOT_MODES:
            return self._manual
        return np.zeros(3)     # POSHOLD, AUTO.LOITER and the rest: hold

    def _step(self, now: float) -> None:
        if self.dynamics == "kinematic":
            demand = self._demand(now)
            self.v += (demand - self.v) * min(TICK_S / VELOCITY_LAG_S, 1.0)
            self.p = self.p + self.v * TICK_S
            if self.p[2] < 0:            # the surface
                self.p[2], self.v[2] = 0.0, 0.0
            return
        from ..vehicle.attitude import quat_to_rot

        x = self.plant.x[0]
        att = self._attitude
        if (self.armed and self.mode in ("GUIDED", "OFFBOARD") and att is not None
                and now - att[0] <= self.attitude_timeout_s):
            # PX4: normalised thrust; ArduSub reads it as a climb rate: no forward thrust
            thrust = att[2] * self.inner.full_thrust_n if self._ap == "px4" else 0.0
            u = self.inner.attitude(x, att[1], thrust)
        elif self.armed and self.mode in PILOT_MODES and not np.any(self._manual):
            # neutral sticks in a pilot mode: no thrust, attitude level at the heading it has;
            # nothing brakes the vehicle but its drag (ArduSub's MANUAL / STABILIZE / ALT_HOLD
            # run no horizontal position or velocity loop: mode_althold.cpp)
            from ..vehicle.attitude import euler_zyx, quat_from_euler

            level = quat_from_euler(0.0, 0.0, float(euler_zyx(x[3:7])[2]))
            u = self.inner.attitude(x, level, 0.0)
        elif self.armed and self._ap == "ardupilot" and self.mode == "GUIDED" and self._yaw_goal is not None:
            # ArduSub's heading: the goal approached at AUTO_YAW_SLEW_RATE (60 deg/s)
            err = (self._yaw_goal - self._yaw_cmd + np.pi) % (2 * np.pi) - np.pi
            self._yaw_cmd += float(np.clip(err, -YAW_SLEW_RAD_S * TICK_S, YAW_SLEW_RAD_S * TICK_S))
            u = self.inner.velocity_at_heading(x, self._demand(now), self._yaw_cmd)
        elif self.armed:
            u = self.inner.velocity(x, self._demand(now))
        else:
            u = np.zeros(4)          # disarmed: thrusters off
        self.plant.step(u, TICK_S)
        if self.sample_field is not None:    # the field's flow carries the vehicle
            self.plant.x[0, :2] += self.sample_field.flow(self.plant.x[0, :2]) * TICK_S
        x = self.plant.x[0]
        if x[2] < 0:                 # the surface: no higher, and no speed upwards
            R = quat_to_rot(x[3:7])
            vw = R @ x[7:10]
            vw[2] = max(vw[2], 0.0)
            self.plant.x[0, 2] = 0.0
            self.plant.x[0, 7:10] = R.T @ vw
            x = self.plant.x[0]
        R = quat_to_rot(x[3:7])
        self.p, self.v, self.q, self.w = x[:3].copy(), R @ x[7:10], x[3:7].copy(), x[10:13].copy()

    # -- what the vehicle hears -----------------------------------------------------------
    INTERNAL_ERROR_CONSTRAINT_NAN = 0x400

    def _say(self, conn, text: str, now: float) -> None:
        """STATUSTEXT to the GCS (severity ERROR), as ArduPilot reports pre-arm failures."""
        self.statustexts.append((now, text))
        conn.mav.statustext_send(3, text.encode()[:50])

    def _check_vision_covariance(self, conn, cov, now: float) -> None:
        """ArduPilot (AP_VisualOdom): unknown when element 0 is NaN, else posErr and angErr
        are cube roots of sums of squared variances, constrained; a NaN there is internal
        error 0x400 (FACTS.md)."""
        if self._ap != "ardupilot" or len(cov) < 21 or np.isnan(cov[0]):
            return
        pos_err = np.cbrt(cov[0] ** 2 + cov[6] ** 2 + cov[11] ** 2)
        ang_err = np.cbrt(cov[15] ** 2 + cov[18] ** 2 + cov[20] ** 2)
        if np.isnan(pos_err) or np.isnan(ang_err):
            if not self.internal_errors & self.INTERNAL_ERROR_CONSTRAINT_NAN:
                self._say(conn, "Internal errors 0x400 l:34 cnstring_nan", now)
            self.internal_errors |= self.INTERNAL_ERROR_CONSTRAINT_NAN

    def _fuse(self, now: float, route: str, xy, pos_err: float, stamp_s, vel=None, vel_err=None) -> None:
        """An external position into the autopilot's EKF (one per route, made at the first
        position with the parameters then running)."""
        if self._ekf is None or self._ekf[0] != route:
            from .autopilot_ekf import ExternalNavEKF

            velxy = self._active.get("EK3_SRC1_VELXY", 0.0)
            floor = self._active.get("EK3_POSNE_M_NSE") if route == "gps" else None
            ekf = ExternalNavEKF(route, pos_floor_m=floor, fuse_velocity=velxy == (6 if route == "vision" else 3))
            ekf.inertial(now, self.p, self.v)
            self._ekf = (route, ekf)
        ekf = self._ekf[1]
        ekf.position(now, xy, pos_err, t_stamp=stamp_s, vel_xy=vel, vel_err_m_s=vel_err)
        est = ekf.estimate(now)
        if est is not None:
            self.ekf_track.append((now, float(xy[0]), float(xy[1]), float(est[0]), float(est[1])))

    def _local_ne(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """North and east (m) of a GPS fix from the EKF origin (the client's, else the first
        fix, as ArduPilot takes it)."""
        if not self.ekf_origins:
            self.ekf_origins.append((time.monotonic(), lat_deg, lon_deg, 0.0))
        _, lat0, lon0, _ = self.ekf_origins[-1]
        r = 6378137.0
        return (np.radians(lat_deg - lat0) * r, np.radians(lon_deg - lon0) * r * np.cos(np.radians(lat0)))

    def ekf_errors(self, after_s: float = 0.0) -> np.ndarray:
        """Distances (m) between what the autopilot's EKF believed and what was last sent,
        for positions received ``after_s`` after the first."""
        with self._lock:
            track = np.array(self.ekf_track, float).reshape(-1, 5)
        if not len(track):
            return np.zeros(0)
        track = track[track[:, 0] >= track[0, 0] + after_s]
        return np.hypot(track[:, 1] - track[:, 3], track[:, 2] - track[:, 4])

    def _param_value(self, conn, raw_name) -> None:
        from .mavlink_link import mavlink_text

        name = mavlink_text(raw_name)
        if name not in self.params:
            return                              # as an autopilot does: no answer
        names = list(self.params)
        conn.mav.param_value_send(name.encode(), float(self.params[name]),
                                  self._mavutil.mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name))

    def takes(self, route: str) -> bool:
        """Whether the running parameters fuse external positions by this route."""
        from .autopilot_params import requirements

        try:
            reqs = requirements(self._ap, route)
        except ValueError:
            return False
        return all(abs(self._active.get(r.name, float("nan")) - r.value) < 1e-6 for r in reqs if r.essential)

    def _ack(self, conn, command: int, result: int) -> None:
        conn.mav.command_ack_send(command, result)

    def _set_mode(self, conn, msg, now: float) -> None:
        m = self._mavutil.mavlink
        if not (np.isfinite(msg.param2) and np.isfinite(msg.param3)) or \
                not (0 <= msg.param2 < 2**16 and 0 <= msg.param3 < 2**16):
            # a real autopilot refuses such a mode; int(nan) would have killed this thread
            self._ack(conn, msg.command, m.MAV_RESULT_DENIED)
            return
        p2, p3 = int(msg.param2), int(msg.param3)
        custom = (p2 << 16) | (p3 << 24) if self._ap == "px4" else p2
        name = mode_name(self._ap, custom)
        ok = name != "?"
        if ok and name == "GUIDED" and not self.position_ok(now):
            # ArduSub mode.cpp Sub::set_mode: requires_GPS() && !position_ok() -> refused,
            # MAV_RESULT_FAILED (GCS_MAVLINK::_set_mode_common)
            self._say(conn, "Mode change failed: Guided requires position", now)
            self.mode_changes.append((now, name, False))
            self._ack(conn, msg.command, m.MAV_RESULT_FAILED)
            return
        if ok and name == "OFFBOARD" and self.mode != "OFFBOARD":
            # PX4: a setpoint stream at > 2 Hz for > offboard_warmup_s, still going now
            ts = list(self._setpoint_times)
            recent = [t for t in ts if now - t <= self.offboard_warmup_s]
            gaps = np.diff([t for t in ts if now - t <= self.offboard_warmup_s + 0.5])
            ok = (bool(ts) and now - ts[-1] < 0.5 and len(recent) > 2 * self.offboard_warmup_s
                  and ts[0] <= now - self.offboard_warmup_s and (gaps.size == 0 or gaps.max() < 0.5))
        self.mode_changes.append((now, name, ok))
        if ok:
            self.mode = name
            if name not in ("GUIDED", "OFFBOARD"):
                self._target = self._velocity = self._attitude = None
            self._yaw_goal = self._yaw_cmd = None
        self._ack(conn, msg.command, m.MAV_RESULT_ACCEPTED if ok else m.MAV_RESULT_DENIED)

    def _position_target(self, msg, now: float) -> None:
        self.targets.append((now, msg.type_mask, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        used_p = not msg.type_mask & 0b111
        used_v = not msg.type_mask & 0b111000
        if (used_p and not np.all(np.isfinite([msg.x, msg.y, msg.z]))) or \
                (used_v and not np.all(np.isfinite([msg.vx, msg.vy, msg.vz]))):
            self.dropped_targets += 1          # a non-finite setpoint would make the state NaN
            return
        self._setpoint_times.append(now)
        if self.mode not in ("GUIDED", "OFFBOARD"):
            self.dropped_targets += 1          # ArduSub drops them silently; PX4 counts them
            return                             # towards OFFBOARD's warm-up and ignores them
        if not msg.type_mask & 0b111:           # position used
            self._target = (now, np.array([msg.x, msg.y, msg.z]))
            self._velocity = self._attitude = None
            # Not modelled (yet): ArduSub holds the heading for a yaw-less position target too
            # (guided_set_destination -> guided_set_yaw_state); here the vehicle turns to it.
            self._yaw_goal = self._yaw_cmd = None
        elif not msg.type_mask & 0b111000:      # velocity used
            self._velocity = (now, np.array([msg.vx, msg.vy, msg.vz]))
            self._attitude = None
            if self._ap == "ardupilot":
                from ..vehicle.attitude import euler_zyx

                if self._yaw_goal is None:        # velocity control starts: hold this heading
                    self._yaw_goal = self._yaw_cmd = float(euler_zyx(self.q)[2])
                if not msg.type_mask & YAW_IGNORE and np.isfinite(msg.yaw):
                    self._yaw_goal = float(msg.yaw)

    def _forward(self, came_on, msg) -> None:
        """ArduPilot's routing: a message without a target (a position a client sends) goes
        on to every other link a system has been seen on (MAVLink_routing.cpp,
        check_and_forward, rules 2a/2b), its bytes as they came; a mission runner on another
        link sees from them whether the positions still flow. PX4's forwarding (its
        MAV_x_FORWARD parameters) is not modelled: as PX4, nothing is forwarded."""
        if self._ap != "ardupilot":
            return
        buf = msg.get_msgbuf()
        for other in self.conns:
            if other is not came_on and id(other) in self._peer_seen:
                try:
                    other.write(buf)
                except SEND_ERRORS:
                    pass

    def _receive(self, conn) -> None:
        m = self._mavutil.mavlink
        while not self._stop.is_set():
            msg = conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            now = time.monotonic()
            self._peer_seen.add(id(conn))
            if kind in ("VISION_POSITION_ESTIMATE", "GPS_INPUT"):
                self._forward(conn, msg)
            with self._lock:
                if kind == "VISION_POSITION_ESTIMATE":
                    cov = tuple(getattr(msg, "covariance", ()))
                    self.positions.append(Received(now, int(msg.usec), (msg.x, msg.y, msg.z), cov))
                    self._check_vision_covariance(conn, cov, now)
                    if self.takes("vision") and np.all(np.isfinite([msg.x, msg.y, msg.z])):
                        self.positions_fused += 1
                        self._fused(now)
                        self._fuse(now, "vision", (msg.x, msg.y), _vision_pos_err(cov), msg.usec / 1e6)
                elif kind == "PARAM_REQUEST_READ":
                    self._param_value(conn, msg.param_id)
                elif kind == "PARAM_REQUEST_LIST":
                    for name in self.params:
                        self._param_value(conn, name)
                elif kind == "PARAM_SET":
                    from .mavlink_link import mavlink_text

                    name = mavlink_text(msg.param_id)
                    value = float(msg.param_value)
                    if name in self.params and np.isfinite(value):
                        self.params[name] = value
                        from .autopilot_params import needs_reboot

                        if not needs_reboot(self._ap, name):
                            self._active[name] = value
                        self._param_value(conn, name)
                elif kind == "HEARTBEAT" and msg.get_srcSystem() == 255:
                    self.gcs_heartbeats += 1
                    self._last_gcs = now
                    from .mavlink_peer import pin

                    if pin(conn) is not None:     # a new client: it hears the vehicle at once
                        self._heartbeat(conn)
                elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                    self._position_target(msg, now)
                elif kind == "SET_ATTITUDE_TARGET":
                    self.attitude_targets.append((now, tuple(msg.q), msg.thrust))
                    self._setpoint_times.append(now)
                    if self.mode in ("GUIDED", "OFFBOARD"):
                        self._attitude = (now, np.array(msg.q, float), float(msg.thrust))
                        self._velocity = self._target = None
                elif kind == "SET_GPS_GLOBAL_ORIGIN":
                    self.ekf_origins.append((now, msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000))
                elif kind == "GPS_INPUT":
                    self.gps_inputs.append((now, int(msg.time_usec), msg.lat / 1e7, msg.lon / 1e7,
                                            msg.alt, msg.horiz_accuracy))
                    vel = None
                    if not msg.ignore_flags & m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ:
                        self.gps_velocities.append((now, int(msg.time_usec), msg.vn, msg.ve, msg.vd,
                                                    msg.speed_accuracy))
                        vel = (msg.vn, msg.ve)
                    if self.takes("gps"):
                        self.positions_fused += 1
                        self._fused(now)
                        self._fuse(now, "gps", self._local_ne(msg.lat / 1e7, msg.lon / 1e7),
                                   msg.horiz_accuracy, None, vel, msg.speed_accuracy)
                elif kind == "VISION_SPEED_ESTIMATE":
                    self.velocities.append((now, int(msg.usec), msg.x, msg.y, msg.z))
                    if self._ekf is not None and self._ekf[0] == "vision":
                        cov = tuple(getattr(msg, "covariance", ()))
                        err = np.sqrt(max(cov[0], cov[4])) if len(cov) >= 5 and np.isfinite(cov[0]) else 0.0
                        self._ekf[1].velocity(now, (msg.x, msg.y), err, msg.usec / 1e6)
                elif kind == "MANUAL_CONTROL":
                    self.manual_controls.append((now, msg.x, msg.y, msg.z, msg.r))
                    # x forward, y right, z 0..1000 with 500 neutral (up above it); the protocol's
                    # ranges (-1000..1000, 0..1000) are the stick's ends: beyond them is full stick
                    x, y = np.clip([msg.x, msg.y], -1000, 1000)
                    z = float(np.clip(msg.z, 0, 1000))
                    self._manual = np.array([x, y, -(z - 500) * 2]) / 1000 * MAX_SPEED_M_S
                    if msg.get_srcSystem() == 255:
                        self._last_pilot = self._last_gcs = now
                elif kind == "COMMAND_LONG":
                    if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 > 0.5 and self.internal_errors:
                        self._say(conn, "Arm: Internal errors", now)
                        self._ack(conn, msg.command, m.MAV_RESULT_FAILED)
                    elif msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                        self.armed = msg.param1 > 0.5
                        self._last_pilot = self._last_gcs = now     # the clocks start at arming
                        self._ack(conn, msg.command, m.MAV_RESULT_ACCEPTED)
                    elif msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                        self._ack(conn, msg.command, self._set_message_interval(conn, msg))
                    elif msg.command == m.MAV_CMD_DO_SET_MODE:
                        self._set_mode(conn, msg, now)
                    elif msg.command == m.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and msg.param1 == 1:
                        # a reboot: what was set takes effect, internal errors clear
                        self._ack(conn, msg.command, m.MAV_RESULT_ACCEPTED)
                        self._active = dict(self.params)
                        self.internal_errors = 0
                        self.armed = False
                        self.reboots += 1
                    else:
                        self._ack(conn, msg.command, m.MAV_RESULT_UNSUPPORTED)
