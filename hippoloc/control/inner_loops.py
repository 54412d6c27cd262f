"""The autopilot's inner loops on the 6-DOF model, as the test vehicle (``hippoloc
vehicle-sim``) runs them: what a PX4 or ArduSub on a HippoCampus does with the setpoints
hippoloc sends.

- attitude target (SET_ATTITUDE_TARGET): the geometric attitude law (eq. 2.24) tracks the
  quaternion; PX4's normalised thrust t in [0, 1] is u1 = t * FULL_THRUST (all four thrusters
  at full speed). ArduSub reads the thrust field as a climb rate (0.5 = hold), so a HippoCampus
  on ArduSub gets no forward thrust from an attitude target: hippoloc sends velocities there.
- velocity target (SET_POSITION_TARGET_LOCAL_NED with velocity, and the velocities the
  autopilot's own position controller asks for): the force c = (m + m_A) k_vel (v_des - v) +
  d_v(v_des) v_des is turned into an attitude (the body x axis along c, roll zero, eq. 2.14)
  and a thrust along the body x axis (eq. 2.23); at a demand below HOVER_SPEED the vehicle
  keeps its heading level and brakes or creeps along its own axis (it cannot push sideways).
- velocity target at a heading (``velocity_at_heading``): ArduSub's GUIDED velocity control
  points the vehicle at the heading the autopilot decides (the setpoint's yaw, or the heading it
  holds when the setpoint ignores yaw) and its position controller splits the force into
  forward and lateral outputs (ArduSub mode_guided.cpp, guided_vel_control_run and
  translate_pos_control_rp). A vectored frame strafes with the lateral part; the HippoCampus
  has no lateral thrust, so only the forward part (and the pitch for depth) acts.
"""

from __future__ import annotations

import numpy as np

from ..vehicle.attitude import quat_from_euler, quat_to_rot, euler_zyx
from ..vehicle.dynamics import QUAT, VEL
from ..vehicle.params import VehicleParams
from .flatness import attitude_from_force
from .geometric import GeometricController

HOVER_SPEED_M_S = 0.03
K_VEL = 2.0                  # 1/s


class InnerLoops:
    def __init__(self, params: VehicleParams):
        self.ctrl = GeometricController(params)
        self.model = self.ctrl.model
        self.full_thrust_n = 4 * params.max_thrust_n

    def attitude(self, x: np.ndarray, q_des, thrust_n: float) -> np.ndarray:
        R_des = quat_to_rot(np.asarray(q_des, float))
        return np.r_[thrust_n, self.ctrl.attitude_torque(x, R_des, np.zeros(3))]

    def velocity(self, x: np.ndarray, v_des) -> np.ndarray:
        v_des = np.asarray(v_des, float)
        R = quat_to_rot(x[QUAT])
        v = R @ x[VEL]
        c = self.model.mass * K_VEL * (v_des - v) + self.model.force(v_des, np.zeros(3))
        if np.linalg.norm(v_des) < HOVER_SPEED_M_S:
            yaw = euler_zyx(x[QUAT])[2]
            R_des = quat_to_rot(quat_from_euler(0.0, 0.0, yaw))
        else:
            R_des = attitude_from_force(c, np.array(0.0))
        return np.r_[float(c @ R[:, 0]), self.ctrl.attitude_torque(x, R_des, np.zeros(3))]

    def velocity_at_heading(self, x: np.ndarray, v_des, yaw_rad: float) -> np.ndarray:
        """The velocity loop's force held at heading ``yaw_rad``: the attitude is that heading
        with the pitch the force's vertical part asks for (at most 45 degrees), the thrust is
        the force along the body x axis; the lateral part is lost."""
        v_des = np.asarray(v_des, float)
        R = quat_to_rot(x[QUAT])
        v = R @ x[VEL]
        c = self.model.mass * K_VEL * (v_des - v) + self.model.force(v_des, np.zeros(3))
        along = c[0] * np.cos(yaw_rad) + c[1] * np.sin(yaw_rad)
        pitch = float(np.clip(np.arctan2(-c[2], abs(along) + 1e-9), -np.pi / 4, np.pi / 4))
        R_des = quat_to_rot(quat_from_euler(0.0, pitch, yaw_rad))
        return np.r_[float(c @ R[:, 0]), self.ctrl.attitude_torque(x, R_des, np.zeros(3))]
