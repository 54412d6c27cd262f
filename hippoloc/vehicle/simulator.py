"""The in-process vehicle simulator: thrusters (allocation, saturation, lag) and the 6-DOF
dynamics, stepped by RK4 for one vehicle or a batch of K in one call."""

from __future__ import annotations

import numpy as np

from ..errors import HippolocError
from .dynamics import POS, STATE_SIZE, VEL, Dynamics, normalize_quaternion
from .integrate import rk4_step
from .params import VehicleParams
from .thrusters import Thrusters

MAX_SPEED_M_S = 20.0      # far beyond anything a 12.9 N thruster can reach: a diverged run


class SimulationDiverged(HippolocError):
    """The state left the physical range or became non-finite."""


class VehicleSimulator:
    """x (K, 13) states and thruster forces f (K, 4); ``step(u, dt)`` with demands
    u = (u1 thrust N, u2 roll N m, u3 pitch N m, u4 yaw N m) per vehicle."""

    def __init__(self, params: VehicleParams, x0: np.ndarray):
        self.params = params
        self.dynamics = Dynamics(params)
        self.thrusters = Thrusters(params)
        x0 = np.atleast_2d(np.asarray(x0, float))
        if x0.shape[-1] != STATE_SIZE:
            raise ValueError(f"a state has {STATE_SIZE} values, got {x0.shape[-1]}")
        self.x = normalize_quaternion(x0)
        self.f = np.zeros((self.x.shape[0], 4))
        self.t = 0.0
        self.saturated = np.zeros(self.x.shape[0], bool)

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        f_cmd, self.saturated = self.thrusters.allocate(np.broadcast_to(u, self.f.shape))
        self.f = self.thrusters.lag(self.f, f_cmd, dt)
        tau = self.thrusters.wrench(self.f)
        self.x = normalize_quaternion(rk4_step(lambda x: self.dynamics.rhs(x, tau), self.x, dt))
        self.t += dt
        self.check()
        return self.x

    def check(self) -> None:
        """A NaN or a runaway state stops the run with one clear message."""
        bad = ~np.all(np.isfinite(self.x), axis=-1)
        speed = np.linalg.norm(self.x[:, VEL], axis=-1)
        if bad.any() or (speed > MAX_SPEED_M_S).any():
            k = int(np.argmax(bad | (speed > MAX_SPEED_M_S)))
            what = "a non-finite state" if bad[k] else f"speed {speed[k]:.3g} m/s"
            raise SimulationDiverged(f"simulation diverged at t = {self.t:.2f} s: {what} "
                                     f"(vehicle {k}, position {np.round(self.x[k, POS], 2).tolist()}); "
                                     "check the vehicle file's masses and damping and the controller gains")
