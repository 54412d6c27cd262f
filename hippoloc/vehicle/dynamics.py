"""6-DOF rigid-body dynamics of the vehicle, batched over states (thesis eqs. 2.2-2.10, in
Fossen's form M nu_dot + C_RB(nu) nu + C_A(nu) nu + D(nu) nu + g(eta) = tau).

State xi (13,) or (K, 13), as eq. 2.26: position r (tank frame, z down), unit quaternion q
(scalar first, body to tank), body velocities v = (u, v, w), body rates omega = (p, q, r).
Input: the body wrench tau = (X, Y, Z, K, M, N); the thrusters give X, K, M, N (eq. 2.1,
thrusters.py).

With the CG at the body origin and diagonal M (three planes of symmetry):
    C_RB nu = [m omega x v ;  omega x (J omega)]
    C_A nu  = [omega x (A_t v) ;  v x (A_t v) + omega x (A_r omega)]
Both are skew-symmetric in nu, so without thrust the kinetic energy 1/2 nu^T M nu can only
decay through damping (tested). The thesis' eq. 2.3-2.4 keep only parts of these terms; the
full Coriolis terms are what makes the energy argument hold, and they reduce to the thesis'
when the vehicle moves along its axis.
"""

from __future__ import annotations

import numpy as np

from .attitude import quat_rate, quat_to_rot
from .kernel import pack, rhs_batch
from .params import GRAVITY_M_S2, VehicleParams

POS, QUAT, VEL, RATE = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)
STATE_SIZE = 13


def rest_state(position_m=(0.0, 0.0, 0.0), q_wxyz=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(STATE_SIZE)
    x[POS] = position_m
    x[QUAT] = q_wxyz
    return x


class Dynamics:
    """xi_dot = f(xi, tau) of one parameter set, vectorised over a batch of states."""

    def __init__(self, params: VehicleParams):
        self.params = params
        p = params
        self.m = p.mass_kg
        self.J = np.asarray(p.inertia_kg_m2, float)
        self.A_t = np.asarray(p.added_mass_translation_kg, float)
        self.A_r = np.asarray(p.added_mass_rotation_kg_m2, float)
        self.M_t = self.m + self.A_t              # diagonal of the translational mass
        self.M_r = self.J + self.A_r
        self.dl_t = np.asarray(p.damping_linear_translation, float)
        self.dl_r = np.asarray(p.damping_linear_rotation, float)
        self.dq_t = np.asarray(p.damping_quadratic_translation, float)
        self.dq_r = np.asarray(p.damping_quadratic_rotation, float)
        self.coriolis_a = p.added_mass_coriolis
        # net weight minus buoyancy along the tank's z (down): W - B
        self.net_weight_n = -p.buoyancy_offset * p.mass_kg * GRAVITY_M_S2
        self._packed = pack(self)

    def damping_force(self, v: np.ndarray) -> np.ndarray:
        """D_v(v) v, translational (..., 3)."""
        return (self.dl_t + self.dq_t * np.abs(v)) * v

    def damping_moment(self, w: np.ndarray) -> np.ndarray:
        """D_omega(omega) omega (..., 3)."""
        return (self.dl_r + self.dq_r * np.abs(w)) * w

    def rhs(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """xi_dot (same shape as x) for states x (..., 13) and body wrenches tau (..., 6):
        the compiled kernel (vehicle/kernel.py)."""
        x = np.asarray(x, float)
        shape = x.shape
        x2 = np.ascontiguousarray(x.reshape(-1, STATE_SIZE))
        t2 = np.ascontiguousarray(np.broadcast_to(tau, shape[:-1] + (6,)).reshape(-1, 6), dtype=float)
        out = np.empty_like(x2)
        rhs_batch(x2, t2, self._packed, out)
        return out.reshape(shape)

    def rhs_reference(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The same right-hand side in matrix form (kept as the readable reference that the
        tests compare ``rhs`` against)."""
        q = x[..., QUAT]
        v = x[..., VEL]
        w = x[..., RATE]
        R = quat_to_rot(q)
        xdot = np.empty_like(x)
        xdot[..., POS] = np.einsum("...ij,...j->...i", R, v)
        xdot[..., QUAT] = quat_rate(q, w)
        g_body = self.net_weight_n * R[..., 2, :]
        Atv = self.A_t * v
        force = tau[..., :3] - self.m * np.cross(w, v) - self.damping_force(v) + g_body
        moment = tau[..., 3:] - np.cross(w, self.J * w) - self.damping_moment(w)
        if self.coriolis_a:
            force = force - np.cross(w, Atv)
            moment = moment - np.cross(v, Atv) - np.cross(w, self.A_r * w)
        xdot[..., VEL] = force / self.M_t
        xdot[..., RATE] = moment / self.M_r
        return xdot

    def kinetic_energy(self, x: np.ndarray) -> np.ndarray:
        """1/2 nu^T M nu (J), with M = M_RB + M_A."""
        v, w = x[..., VEL], x[..., RATE]
        return 0.5 * (np.sum(self.M_t * v * v, -1) + np.sum(self.M_r * w * w, -1))


def normalize_quaternion(x: np.ndarray) -> np.ndarray:
    """Back onto the unit sphere after an integration step (RK4 drifts off it slowly)."""
    x = np.array(x, float, copy=True)
    x[..., QUAT] /= np.linalg.norm(x[..., QUAT], axis=-1, keepdims=True)
    return x
