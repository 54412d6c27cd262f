"""The exploring vehicle as the planner should see it (issue 22): what the 6-DOF model of a
vehicle file, under the autopilot's velocity loop at a heading (control/inner_loops.py, as
vehicle-sim flies it), can do, reduced to the planner's unicycle: the highest speed it holds,
the highest turn rate it reaches at the cruise speed, and the first-order time constants of
its speed and heading; and the fleet's vehicles flown on that 6-DOF model (``SixDofPlant``)
instead of moving by eq. 4.44 exactly.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

TICK_S = 0.02          # the inner loop's period (vehicle-sim's)


@dataclass(frozen=True)
class UnicycleLimits:
    max_speed_m_s: float         # the steady speed at the largest demand the loop is given
    max_rate_rad_s: float        # the steady turn rate at the cruise speed, heading demand far ahead
    speed_tau_s: float           # 63 % of a speed step
    heading_tau_s: float         # 63 % of a small heading step at the cruise speed


def _fly(params, v_des_fn, seconds: float, x0=None):
    """(times, states) of the 6-DOF model under the velocity-at-heading loop."""
    from ..control.inner_loops import InnerLoops
    from ..vehicle.dynamics import rest_state
    from ..vehicle.simulator import VehicleSimulator

    sim = VehicleSimulator(params, rest_state((0.0, 0.0, 1.0)) if x0 is None else x0)
    inner = InnerLoops(params)
    ts, xs = [], []
    for k in range(int(round(seconds / TICK_S))):
        x = sim.x[0]
        v, yaw = v_des_fn(k * TICK_S, x)
        sim.step(inner.velocity_at_heading(x, v, yaw), TICK_S)
        ts.append((k + 1) * TICK_S)
        xs.append(sim.x[0].copy())
    return np.array(ts), np.array(xs), sim.x[0].copy()


@functools.lru_cache(maxsize=8)
def derive_limits(params, cruise_m_s: float = 0.5) -> UnicycleLimits:
    """The unicycle the planner should use for this vehicle, from its 6-DOF model's responses."""
    from ..vehicle.attitude import euler_zyx, quat_to_rot
    from ..vehicle.dynamics import QUAT, VEL

    def speed(x):
        return float(np.linalg.norm(quat_to_rot(x[QUAT]) @ x[VEL]))

    # speed: a step to the cruise speed along x from rest, and the steady speed at 3 m/s asked
    t, xs, _ = _fly(params, lambda t, x: (np.array([cruise_m_s, 0.0, 0.0]), 0.0), 20.0)
    s = np.array([speed(x) for x in xs])
    speed_tau = float(t[np.argmax(s >= 0.63 * s[-1])])
    _, xs_fast, _ = _fly(params, lambda t, x: (np.array([3.0, 0.0, 0.0]), 0.0), 30.0)
    max_speed = float(np.mean([speed(x) for x in xs_fast[-50:]]))
    # heading: at cruise, the demand's heading kept 90 degrees ahead of the vehicle's (the
    # fastest turn), and a 10 degree step for the time constant
    _, _, cruising = _fly(params, lambda t, x: (np.array([cruise_m_s, 0.0, 0.0]), 0.0), 20.0)

    def ahead(t, x):
        yaw = euler_zyx(x[QUAT])[2] + np.pi / 2
        return np.array([cruise_m_s * np.cos(yaw), cruise_m_s * np.sin(yaw), 0.0]), yaw

    t, xs, _ = _fly(params, ahead, 10.0, cruising[None])
    yaw = np.unwrap([euler_zyx(x[QUAT])[2] for x in xs])
    max_rate = float(np.mean(np.diff(yaw[len(yaw) // 2:]) / TICK_S))
    step = np.radians(10.0)
    t, xs, _ = _fly(params, lambda t, x: (np.array([cruise_m_s * np.cos(step), cruise_m_s * np.sin(step), 0.0]), step),
                    10.0, cruising[None])
    yaw = np.unwrap([euler_zyx(x[QUAT])[2] for x in xs])
    heading_tau = float(t[np.argmax(yaw >= 0.63 * step)])
    return UnicycleLimits(max_speed, abs(max_rate), speed_tau, heading_tau)


class SixDofPlant:
    """The fleet's vehicles flown on the 6-DOF model: each step of dt, for dt / TICK_S ticks,
    the velocity loop at the heading the planner chose (the vehicle's heading plus the planned
    rate times dt), at the cruise speed along it and a vertical velocity holding the start
    depth; the flow carries the vehicle (as vehicle-sim does). Walls: a vehicle is held inside
    the domain (its position clipped), and turned back as the unicycle is."""

    def __init__(self, params, starts_xy_yaw, depth_m: float, size_m):
        from ..control.inner_loops import InnerLoops
        from ..vehicle.attitude import quat_from_euler
        from ..vehicle.dynamics import rest_state
        from ..vehicle.simulator import VehicleSimulator

        x0 = np.array([rest_state((x, y, depth_m), quat_from_euler(0.0, 0.0, a)) for x, y, a in starts_xy_yaw])
        self.sim = VehicleSimulator(params, x0)
        self.inner = InnerLoops(params)
        self.depth, self.size = depth_m, np.asarray(size_m, float)

    def states(self) -> np.ndarray:
        """(n, 3): x, y, heading."""
        from ..vehicle.attitude import euler_zyx
        from ..vehicle.dynamics import QUAT

        return np.array([[x[0], x[1], euler_zyx(x[QUAT])[2]] for x in self.sim.x])

    def speeds(self) -> np.ndarray:
        """(n,): each vehicle's horizontal speed through the water."""
        from ..vehicle.attitude import quat_to_rot
        from ..vehicle.dynamics import QUAT, VEL

        return np.array([np.linalg.norm((quat_to_rot(x[QUAT]) @ x[VEL])[:2]) for x in self.sim.x])

    def step(self, headings, speed_m_s: float, dt_s: float, flow=None) -> np.ndarray:
        for _ in range(int(round(dt_s / TICK_S))):
            u = []
            for x, yaw in zip(self.sim.x, headings):
                v = np.array([speed_m_s * np.cos(yaw), speed_m_s * np.sin(yaw), 1.0 * (self.depth - x[2])])
                u.append(self.inner.velocity_at_heading(x, v, yaw))
            self.sim.step(np.array(u), TICK_S)
            if flow is not None:
                self.sim.x[:, :2] += flow(self.sim.x[:, :2]) * TICK_S
            self.sim.x[:, :2] = np.clip(self.sim.x[:, :2], 0.0, self.size)
        return self.states()
