"""Receding horizon sliding control for path following (thesis eqs. 2.26-2.38).

At every Ts the controller predicts N steps of its model (Euler, eq. 2.33) with the surge and
roll laws inside (eq. 2.32), and chooses the pitch and yaw torques U = (u3, u4)_{k..k+N-1}
within [u_lb, u_ub] that minimise ||S||^2 (eq. 2.38), S the sliding variables
s_j = e_{j+1} - rho e_j (eq. 2.34) over the horizon. The first torques are applied, the
solution shifted by one step warm-starts the next problem.

hippoloc's choices where the thesis is silent:
- e is the cross-track error *vector* (point minus its closest point on the active segment or
  the next one, paths.py); its norm is eq. 2.28. The vector form is smooth where e = 0, the
  norm is not, and a least-squares solver needs the smoothness.
- A progress term: the shortfall of each step's advance along the active segment against
  u_des Ts, weighted by ``progress_weight``. The thesis' cost has only S; with it alone a
  vehicle that spins in place next to the line (yaw rate ~4 rad/s, the HippoCampus' yaw damping
  is small) is a local minimum the warm-started solver does not leave (seen in simulation:
  stuck at waypoint A for the whole run). The surge law still sets the speed; this term only
  makes pointing along the path cheaper than turning away from it.
- A small penalty ``input_weight`` on U: torques applied at the horizon's end do not reach the
  position within the horizon (relative degree 3), so without it they are undetermined.
- Solver (``solver='gn'``): the problem is a bounded nonlinear least-squares problem with 2N
  variables, so it is solved by projected Gauss-Newton with Levenberg damping. The Jacobian
  comes from forward differences, and all 2N + 1 perturbed rollouts are predicted in one batch
  call of the dynamics (vehicle/dynamics.py is vectorised over states), so one Jacobian costs N
  batched model evaluations instead of 2N(N+1) scalar ones. ``solver='slsqp'`` is scipy's
  SLSQP on the same cost, the plain baseline (bench/bench_rhsc.py compares them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..vehicle.dynamics import POS, Dynamics
from ..vehicle.kernel import rhs_one
from ..vehicle.params import VehicleParams
from ..vehicle.thrusters import Thrusters
from .auxiliary import AuxiliaryGains, SurgeRollLaws, aux_one
from .paths import WaypointPath


@dataclass(frozen=True)
class RHSCSettings:
    Ts_s: float = 0.1
    N: int = 8
    rho: float = 0.6
    torque_limit_nm: float | None = None      # |u3|, |u4| <= this; None: unbounded (ideal)
    input_weight: float = 2e-3                # on (u3, u4) in N m, against e in m
    progress_weight: float = 1.0              # on the along-path advance's shortfall, m
    max_iterations: int = 4
    solver: str = "gn"                        # or "slsqp"
    fd_step_nm: float = 1e-5
    substeps: int = 1                         # Euler steps per Ts in the prediction (thesis: 1)


class RHSC:
    def __init__(self, model: VehicleParams, path: WaypointPath, settings: RHSCSettings = RHSCSettings(),
                 aux_gains: AuxiliaryGains = AuxiliaryGains()):
        self.model = model
        self.path = path
        self.cfg = settings
        self.dyn = Dynamics(model)
        self.thrusters = Thrusters(model)
        self.aux = SurgeRollLaws(model, path.speed_m_s, aux_gains)
        self.segment = 0
        n = settings.N
        self.U = np.zeros((n, 2))
        lim = settings.torque_limit_nm
        self.lb = -np.inf if lim is None else -float(lim)
        self.ub = np.inf if lim is None else float(lim)
        self.solve_times_s: list[float] = []
        self.plan = self.U
        self.iterations: list[int] = []

    # -- the prediction -------------------------------------------------------------------
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Start points, unit tangents and lengths of the active segment and the next."""
        i = self.segment
        has_next = i + 1 < self.path.segments
        rows = [self.path.segment(i), self.path.segment(i + 1 if has_next else i)]
        return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                np.array([r[2] for r in rows]), has_next)

    def rollout_residuals(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Residuals (K, 3N + N + 2N) of the cost for input sequences U (K, N, 2) from x0:
        sliding variables s_{k+1..k+N} (eq. 2.34), the progress shortfalls and the input
        penalty, predicted by the compiled kernel below (Euler, eq. 2.33)."""
        U = np.ascontiguousarray(U, dtype=float)
        K, N = U.shape[0], self.cfg.N
        a, t, L, has_next = self._segments()
        out = np.empty((K, 6 * N))
        _rollout(np.ascontiguousarray(x0, dtype=float), U, self.dyn._packed, self.aux.packed, a, t, L, has_next,
                 self.cfg.Ts_s, self.cfg.substeps, self.cfg.rho, self.path.speed_m_s, np.sqrt(self.cfg.progress_weight),
                 np.sqrt(self.cfg.input_weight), out)
        return out

    def predict(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The model's states (N + 1, 13) under the plan U (N, 2) from x0: the same Euler
        prediction as the cost, for what the MAVLink outer loop sends (the attitude and the
        velocity the plan leads to)."""
        h = self.cfg.Ts_s / self.cfg.substeps
        xs = [np.asarray(x0, float).copy()]
        x = xs[0].copy()
        for j in range(self.cfg.N):
            for _ in range(self.cfg.substeps):
                a = self.aux.inputs(x)
                tau = np.array([a[0], 0.0, 0.0, a[1], U[j, 0] + a[2], U[j, 1] + a[3]])
                x = x + h * self.dyn.rhs(x, tau)
                x[3:7] /= np.linalg.norm(x[3:7])
            xs.append(x.copy())
        return np.array(xs)

    # -- the solvers ----------------------------------------------------------------------
    def _gauss_newton(self, x0: np.ndarray, U0: np.ndarray) -> tuple[np.ndarray, int]:
        n = U0.size
        h = self.cfg.fd_step_nm
        U = U0.ravel().copy()
        mu = 1e-3
        its = 0
        for its in range(1, self.cfg.max_iterations + 1):
            batch = np.vstack([U, U + h * np.eye(n)]).reshape(n + 1, -1, 2)
            R = self.rollout_residuals(x0, batch)
            r0 = R[0]
            Jac = (R[1:] - r0).T / h                            # (m, n)
            cost = r0 @ r0
            g = Jac.T @ r0
            H = Jac.T @ Jac
            free = ~(((U <= self.lb) & (g > 0)) | ((U >= self.ub) & (g < 0)))
            improved = False
            for _ in range(6):
                step = np.zeros(n)
                Hf = H[np.ix_(free, free)] + mu * (np.diag(np.diag(H[np.ix_(free, free)])) + 1e-9 * np.eye(free.sum()))
                step[free] = -np.linalg.solve(Hf, g[free])
                U_new = np.clip(U + step, self.lb, self.ub)
                r_new = self.rollout_residuals(x0, U_new.reshape(1, -1, 2))[0]
                c_new = r_new @ r_new
                if c_new < cost:
                    improved = True
                    mu = max(mu / 3, 1e-6)
                    break
                mu *= 8
            if not improved:
                break
            rel = (cost - c_new) / max(cost, 1e-300)
            U = U_new
            if rel < 1e-4:
                break
        return U.reshape(-1, 2), its

    def _slsqp(self, x0: np.ndarray, U0: np.ndarray) -> tuple[np.ndarray, int]:
        from scipy.optimize import minimize

        def cost(u):
            r = self.rollout_residuals(x0, u.reshape(1, -1, 2))[0]
            return float(r @ r)

        bounds = None if not np.isfinite(self.ub) else [(self.lb, self.ub)] * U0.size
        res = minimize(cost, U0.ravel(), method="SLSQP", bounds=bounds,
                       options={"maxiter": 50, "ftol": 1e-10})
        return res.x.reshape(-1, 2), int(res.nit)

    def solve(self, x0: np.ndarray, U0: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """The torque plan (N, 2) for the measured state x0 (13,)."""
        U0 = self.U if U0 is None else U0
        if self.cfg.solver == "slsqp":
            return self._slsqp(x0, U0)
        return self._gauss_newton(x0, U0)

    def control(self, x_meas: np.ndarray) -> np.ndarray:
        """The torques (u3, u4) to apply for the next Ts; the surge and roll laws run in the
        vehicle's inner loop (SurgeRollLaws) at the simulation rate."""
        self.segment = self.path.next_segment(x_meas[POS], self.segment)
        t0 = time.perf_counter()
        U, its = self.solve(x_meas)
        self.solve_times_s.append(time.perf_counter() - t0)
        self.iterations.append(its)
        self.U = np.vstack([U[1:], U[-1:]])                      # shifted warm start
        self.plan = U
        return U[0]


@njit(cache=True)
def _line_error(p, a, t, out):
    """p minus its projection on the line through a along t (eq. 2.28 as a vector)."""
    s = (p[0] - a[0]) * t[0] + (p[1] - a[1]) * t[1] + (p[2] - a[2]) * t[2]
    for i in range(3):
        out[i] = p[i] - a[i] - s * t[i]


@njit(cache=True)
def _segment_distance2(p, a, t, L):
    s = (p[0] - a[0]) * t[0] + (p[1] - a[1]) * t[1] + (p[2] - a[2]) * t[2]
    s = min(max(s, 0.0), L)
    d = 0.0
    for i in range(3):
        c = p[i] - a[i] - s * t[i]
        d += c * c
    return d


@njit(cache=True)
def _errors(p, a, t, L, has_next, out):
    """Cross-track error vector to the active segment's line, or the next one's once the
    vehicle is nearer the next segment than the active one."""
    if has_next and _segment_distance2(p, a[1], t[1], L[1]) < _segment_distance2(p, a[0], t[0], L[0]):
        _line_error(p, a[1], t[1], out)
    else:
        _line_error(p, a[0], t[0], out)


@njit(cache=True)
def _rollout(x0, U, P, A, a, t, L, has_next, Ts, substeps, rho, u_des, wp, wu, out):
    K, N = U.shape[0], U.shape[1]
    x = np.empty(13)
    xdot = np.empty(13)
    tau = np.zeros(6)
    aux = np.empty(4)
    e_prev = np.empty(3)
    e = np.empty(3)
    for k in range(K):
        x[:] = x0
        _errors(x[:3], a, t, L, has_next, e_prev)
        s_prev = x[0] * t[0, 0] + x[1] * t[0, 1] + x[2] * t[0, 2]
        h = Ts / substeps
        for j in range(N):
            for _ in range(substeps):
                aux_one(x, A, aux)                           # eqs. 2.29-2.30 inside (2.32)
                tau[0] = aux[0]
                tau[3] = aux[1]
                tau[4] = U[k, j, 0] + aux[2]
                tau[5] = U[k, j, 1] + aux[3]
                rhs_one(x, tau, P, xdot)
                for i in range(13):
                    x[i] += h * xdot[i]                      # eq. 2.33
                nq = np.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6])
                for i in range(3, 7):
                    x[i] /= nq
            _errors(x[:3], a, t, L, has_next, e)
            for i in range(3):
                out[k, 3 * j + i] = e[i] - rho * e_prev[i]   # eq. 2.34
                e_prev[i] = e[i]
            s_now = x[0] * t[0, 0] + x[1] * t[0, 1] + x[2] * t[0, 2]
            out[k, 3 * N + j] = wp * (s_now - s_prev - u_des * Ts)
            s_prev = s_now
            out[k, 4 * N + 2 * j] = wu * U[k, j, 0]
            out[k, 4 * N + 2 * j + 1] = wu * U[k, j, 1]
