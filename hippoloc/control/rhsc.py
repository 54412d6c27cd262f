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

from ..vehicle.dynamics import POS, QUAT, Dynamics
from ..vehicle.params import VehicleParams
from ..vehicle.thrusters import Thrusters
from .auxiliary import AuxiliaryGains, SurgeRollLaws
from .paths import WaypointPath


@dataclass(frozen=True)
class RHSCSettings:
    Ts_s: float = 0.1
    N: int = 8
    rho: float = 0.8
    torque_limit_nm: float | None = None      # |u3|, |u4| <= this; None: unbounded (ideal)
    input_weight: float = 1e-2                # on (u3, u4) in N m, against e in m
    progress_weight: float = 1.0              # on the along-path advance's shortfall, m
    max_iterations: int = 4
    solver: str = "gn"                        # or "slsqp"
    fd_step_nm: float = 1e-5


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
        self.iterations: list[int] = []

    # -- the prediction -------------------------------------------------------------------
    def _errors(self, p: np.ndarray) -> np.ndarray:
        """Cross-track error vectors (..., 3) to the active segment's line (eq. 2.28: its
        Jacobian is constant along it), or to the next one's once closer to that."""
        e = self.path.error_to_line(p, self.segment)
        if self.segment + 1 < self.path.segments:
            e2 = self.path.error_to_line(p, self.segment + 1)
            nearer = (np.linalg.norm(self.path.error_to_segment(p, self.segment + 1), axis=-1)
                      < np.linalg.norm(self.path.error_to_segment(p, self.segment), axis=-1))
            e = np.where(nearer[..., None], e2, e)
        return e

    def rollout_residuals(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Residuals (K, 3N + 2N) of the sliding cost for input sequences U (K, N, 2) from x0:
        sliding variables s_{k+1..k+N} (eq. 2.34) and the input penalty."""
        K, N = U.shape[0], self.cfg.N
        Ts, rho = self.cfg.Ts_s, self.cfg.rho
        X = np.broadcast_to(x0, (K, x0.size)).copy()
        e_prev = self._errors(X[:, POS])
        _, tangent, _ = self.path.segment(self.segment)
        s_prev = X[:, POS] @ tangent
        S = np.empty((K, N, 3))
        P = np.empty((K, N))
        tau = np.zeros((K, 6))
        for j in range(N):
            u1, u2 = self.aux(X)
            tau[:, 0] = u1
            tau[:, 3] = u2
            tau[:, 4:] = U[:, j] + self.aux.rate_damping(X)
            X = X + Ts * self.dyn.rhs(X, tau)                   # eq. 2.33
            X[:, QUAT] /= np.linalg.norm(X[:, QUAT], axis=1, keepdims=True)
            e = self._errors(X[:, POS])
            S[:, j] = e - rho * e_prev                          # eq. 2.34
            e_prev = e
            s_now = X[:, POS] @ tangent
            P[:, j] = s_now - s_prev - self.path.speed_m_s * Ts
            s_prev = s_now
        w = np.sqrt(self.cfg.input_weight)
        wp = np.sqrt(self.cfg.progress_weight)
        return np.concatenate([S.reshape(K, -1), wp * P, w * U.reshape(K, -1)], axis=1)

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
        return U[0]
