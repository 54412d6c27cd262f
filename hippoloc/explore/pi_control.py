"""Path-integral control for exploration (thesis eqs. 4.9-4.30), the discrete receding-horizon
scheme of 4.2.2, vectorised over the K rollouts.

The controller's model is the self-propelled particle of eq. 4.44: position and heading,
constant speed v relative to the water, the heading rate u the only input, the flow belief's
mean as drift. Each of ``updates`` iterations samples K noisy control sequences u + eps
(eps ~ N(0, sigma^2) per step, the exploration noise on the heading rate), rolls them out over
N steps of dt, costs each step with the state cost q (the field term and the cooperation term
of eq. 4.8 against the other vehicles' intended paths) and the control cost
1/2 R (u_m + eps_m)^2 (eq. 4.28, with g_m unit vectors so that M_m eps_m = eps_m), weights the
rollouts per step by exp(-S_m / lambda) of their cost-to-go S_m from that step (eq. 4.27),
lambda = R sigma^2 (from lambda R^-1 = Sigma_eps), and adds the weighted noise to the sequence
(eq. 4.26; per step, the diagonal of the thesis' N x N correction). The first control is
applied, the rest warm-starts the next step.

Sign of the field term: the thesis writes q_field = Var (eq. 4.7) and asks for paths that
reduce the belief's variance; a path reduces it by measuring where the variance is high, so
the cost hippoloc minimises is q_field = -Var at the rollout points (the exploration
reward). The static-belief case (eq. 4.45) passes its own cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class PISettings:
    horizon: int = 15                 # N steps of dt (thesis: 15 s at dt = 1 s)
    dt_s: float = 1.0
    rollouts: int = 15                # K
    updates: int = 10                 # n_updated
    noise_sigma: float = np.pi / 16   # exploration noise on the heading rate (rad/s)
    R: float = 5.0                    # control cost weight
    b_coop: float = 4.0               # thesis 0.2 on its cost scale; 0.2-16 tried on seeds 0-7: 4 best
    speed_m_s: float = 0.5
    max_rate_rad_s: float = 1.0       # heading rates are clipped to this (a real vehicle's limit)
    min_distance_m: float = 0.5       # closer than this to another's intended path: a cost of 1000
    # constant heading-rate sequences across +-max_rate added to every update's rollouts (0:
    # none, the thesis): the turns greedy's candidates make, which noise of sigma rarely reaches
    seeded_rates: int = 0
    # what the last update leaves as the plan: the path-integral average of the rollouts (eq.
    # 4.26, the thesis) or, with best_rollout, the cheapest rollout of all updates (an average
    # of two good turns, one left and one right, is a straight line that may be neither)
    best_rollout: bool = False
    # a step m ahead counts discount^m: the rollout's model (the flow belief's mean as drift)
    # is wrong by up to the flow's speed per step early in a mission, so far steps mislead
    discount: float = 1.0
    # the rollouts drift with the flow belief's mean (eq. 4.44); False: through still water
    drift: bool = True
    # in depth layers (issue 22) the vertical speed is a second control (z positive down),
    # within +-max_vertical_m_s (0: no depth control, a plane), explored with noise of
    # vertical_noise_m_s; its control cost weight follows from lambda R^-1 = Sigma_eps per
    # channel (R_v = R noise_sigma^2 / vertical_noise^2), so the PI weighting stays the thesis'
    max_vertical_m_s: float = 0.0
    vertical_noise_m_s: float = 0.05
    # the field gain counts only the vehicle's own territory: the inner vertices nearer to it
    # than to the others' intended positions (fleet.py; the variance-reduction costs only)
    territories: bool = False


def unicycle_rollout(state, U, speed, dt, drift=None) -> tuple[np.ndarray, np.ndarray]:
    """Positions (K, N, 2) and headings (K, N) of eq. 4.44 under heading-rate sequences U
    (K, N) from state (x, y, alpha); ``drift(points (K, 2)) -> (K, 2)`` is the flow."""
    K, N = U.shape
    p = np.broadcast_to(np.asarray(state[:2], float), (K, 2)).copy()
    a = np.full(K, float(state[2]))
    pos = np.empty((K, N, 2))
    head = np.empty((K, N))
    for m in range(N):
        a = a + U[:, m] * dt
        v = speed * np.column_stack([np.cos(a), np.sin(a)])
        if drift is not None:
            v = v + drift(p)
        p = p + v * dt
        pos[:, m] = p
        head[:, m] = a
    return pos, head


class PIController:
    def __init__(self, settings: PISettings = PISettings(), rng: np.random.Generator | None = None):
        self.s = settings
        self.rng = rng or np.random.default_rng(0)
        self.depth = settings.max_vertical_m_s > 0
        # the control sequence (N, channels): the heading rate, and the vertical speed in depth
        self.u = np.zeros((settings.horizon, 2 if self.depth else 1))
        self.lam = settings.R * settings.noise_sigma ** 2
        self.limit = np.array([settings.max_rate_rad_s] + ([settings.max_vertical_m_s] if self.depth else []))

    def _seeded(self) -> np.ndarray:
        """Constant control sequences (seeded, N, channels): seeded_rates heading rates
        across +-max_rate, in depth each with the vertical speed down, level and up."""
        s = self.s
        rates = np.linspace(-s.max_rate_rad_s, s.max_rate_rad_s, s.seeded_rates)
        if self.depth:
            vz = np.array([-s.max_vertical_m_s, 0.0, s.max_vertical_m_s])
            const = np.array([(r, v) for r in rates for v in vz]).reshape(-1, 2)
        else:
            const = rates[:, None]
        return np.repeat(const[:, None, :], s.horizon, axis=1)

    def plan(self, state, field_cost: Callable, drift=None, others=(), rollout=None):
        """One control step: (the control to apply, the intended path (N, 2 or 3) to share).
        The control is the heading rate (a float) or, in depth, (heading rate, vertical
        speed). ``field_cost(pos (K, N, 2)) -> (K, N)``; or ``rollout(U (K, N, channels)) ->
        (pos, field cost)`` doing both at once (the compiled GMRF rollout, fleet.py)."""
        s = self.s
        K, N = s.rollouts, s.horizon
        if rollout is None and self.depth:
            raise ValueError("depth control needs a rollout (the numpy unicycle is a plane)")
        others = [np.asarray(o, float) for o in others]
        best_cost, best_u = np.inf, None
        seeded = self._seeded()
        R_vertical = s.R * (s.noise_sigma / s.vertical_noise_m_s) ** 2
        for _ in range(s.updates):
            eps = self.rng.normal(0.0, s.noise_sigma, (K, N))[..., None]
            if self.depth:
                eps = np.concatenate([eps, self.rng.normal(0.0, s.vertical_noise_m_s, (K, N, 1))], axis=-1)
            U = np.clip(self.u + eps, -self.limit, self.limit)
            if s.seeded_rates:
                U = np.concatenate([U, seeded])
            eps = U - self.u
            if rollout is not None:
                pos, q = rollout(U)
            else:
                pos, _ = unicycle_rollout(state, U[..., 0], s.speed_m_s, s.dt_s, drift)
                q = field_cost(pos)                                      # (K, N)
            for o in others:
                d = np.linalg.norm(pos - o[None, : N], axis=-1)
                q = q + s.b_coop / np.maximum(d, 0.1) + np.where(d < s.min_distance_m, 1000.0, 0.0)   # eq. 4.8
            control = 0.5 * s.R * U[..., 0] ** 2
            if self.depth:
                control = control + 0.5 * R_vertical * U[..., 1] ** 2
            step = (q + control) * s.dt_s
            if s.discount != 1.0:
                step = step * s.discount ** np.arange(N)
            S = np.cumsum(step[:, ::-1], axis=1)[:, ::-1]                # cost-to-go from each step
            if s.best_rollout and S[:, 0].min() < best_cost:
                best_cost, best_u = float(S[:, 0].min()), U[int(np.argmin(S[:, 0]))].copy()
            W = np.exp(-(S - S.min(axis=0)) / self.lam)
            P = W / W.sum(axis=0)                                        # eq. 4.27, per step
            self.u = np.clip(self.u + np.sum(P[..., None] * eps, axis=0), -self.limit, self.limit)
        if best_u is not None:
            self.u = best_u
        path = rollout(self.u[None])[0] if rollout is not None else \
            unicycle_rollout(state, self.u[None, :, 0], s.speed_m_s, s.dt_s, drift)[0]
        u0 = self.u[0].copy() if self.depth else float(self.u[0, 0])
        self.u = np.concatenate([self.u[1:], self.u[-1:]])               # warm start
        return u0, path[0]
