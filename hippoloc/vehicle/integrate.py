"""A fixed-step classical Runge-Kutta step for one state (13,) or a batch (K, 13) in one
vectorised call: the right-hand side is evaluated on the whole batch at once, so K rollouts cost
four array evaluations, not 4K Python calls."""

from __future__ import annotations

from typing import Callable

import numpy as np


def rk4_step(rhs: Callable[[np.ndarray], np.ndarray], x: np.ndarray, dt: float) -> np.ndarray:
    """x(t + dt) by RK4 for x_dot = rhs(x) (inputs held over the step, zero-order hold)."""
    k1 = rhs(x)
    k2 = rhs(x + 0.5 * dt * k1)
    k3 = rhs(x + 0.5 * dt * k2)
    k4 = rhs(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
