"""The batched dynamics step: one RK4 step of K = 1000 vehicle states in one vectorised call
(the compiled right-hand side) against a per-state scipy.integrate.solve_ivp loop over the same
step (RK45 with its default tolerances, the plain way to integrate an ODE in Python), and
against the numpy matrix form of the same right-hand side, in the same process.

Target: the batch step far faster than the loop (the PI-GMRF rollouts step K states at once).
Run: python bench/bench_dynamics.py
"""

import sys
from pathlib import Path

import _common  # noqa: F401
from _common import best_time

import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.vehicle import default_vehicle  # noqa: E402
from hippoloc.vehicle.dynamics import Dynamics  # noqa: E402
from hippoloc.vehicle.integrate import rk4_step  # noqa: E402

K, DT = 1000, 0.01


def main():
    rng = np.random.default_rng(0)
    d = Dynamics(default_vehicle())
    x = rng.standard_normal((K, 13)) * 0.3
    x[:, 3:7] = rng.standard_normal((K, 4))
    x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)
    tau = rng.standard_normal((K, 6)) * 0.1

    def batch():
        return rk4_step(lambda s: d.rhs(s, tau), x, DT)

    def batch_numpy():
        return rk4_step(lambda s: d.rhs_reference(s, tau), x, DT)

    def loop_solve_ivp():
        out = np.empty_like(x)
        for k in range(K):
            sol = solve_ivp(lambda t, s: d.rhs_reference(s, tau[k]), (0.0, DT), x[k])
            out[k] = sol.y[:, -1]
        return out

    batch()
    t_batch = best_time(batch, repeat=7, number=20)
    t_numpy = best_time(batch_numpy, repeat=5, number=5)
    t_loop = best_time(loop_solve_ivp, repeat=2, number=1)
    err = np.abs(batch() - loop_solve_ivp()).max()
    print(f"K = {K} states, one {DT * 1e3:.0f} ms step (single-threaded)")
    print(f"  batched RK4, compiled rhs:   {t_batch * 1e3:8.3f} ms")
    print(f"  batched RK4, numpy rhs:      {t_numpy * 1e3:8.3f} ms   ({t_numpy / t_batch:5.1f}x slower)")
    print(f"  solve_ivp per state (RK45):  {t_loop * 1e3:8.1f} ms   ({t_loop / t_batch:5.0f}x slower)")
    print(f"  largest difference batch vs solve_ivp: {err:.2e}")


if __name__ == "__main__":
    main()
