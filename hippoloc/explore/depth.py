"""Exploration in depth layers (issue 22): a stratified truth and the vertical parts of the
baselines. The belief is the same GMRF on a three-axis lattice (gmrf.Lattice), the planner the
same PI controller with the vertical speed as a second control (pi_control.PISettings
max_vertical_m_s); this module holds only what a plane does not have.

Frames: z positive down from the water's surface (DESIGN.md's tank frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StratifiedTruth:
    """A field a diving vehicle meets in a basin: a thermocline, warm water over cold, whose
    depth tilts across the basin, and plumes at depth (a warm outflow, a cold inflow).

        c(x, y, z) = top + (bottom - top) (1 + tanh((z - z_tc(x)) / width)) / 2
                     + sum_i a_i exp(-|p - c_i|^2 / s_i),   z_tc(x) = z_tc + tilt (x - Lx / 2)

    and the flow: the thesis' y-directed jet, weakening with depth as exp(-z / decay_m)
    (a wind-driven surface layer). Units: the concentration's (a temperature in degC, say)."""

    top: float = 2.0                  # above the thermocline
    bottom: float = -1.0              # below it
    thermocline_m: float = 1.5        # its depth at the basin's middle
    thermocline_width_m: float = 0.4
    tilt: float = 0.08                # m of thermocline depth per m along x
    plumes: tuple = ((1.5, 3.0, 6.0, 2.8, 2.0), (-1.0, 7.0, 3.0, 0.6, 1.5))   # (a, x, y, z, s)
    size_x_m: float = 10.0
    flow_peak_m_s: float = 0.3
    flow_centre_y_m: float = 5.0
    flow_width_m: float = 1.5
    flow_decay_m: float = 1.5

    def concentration(self, p) -> np.ndarray:
        p = np.asarray(p, float)
        x, z = p[..., 0], p[..., 2]
        ztc = self.thermocline_m + self.tilt * (x - self.size_x_m / 2)
        c = self.top + (self.bottom - self.top) * 0.5 * (1 + np.tanh((z - ztc) / self.thermocline_width_m))
        for a, px, py, pz, s in self.plumes:
            c = c + a * np.exp(-((x - px) ** 2 + (p[..., 1] - py) ** 2 + (z - pz) ** 2) / s)
        return c

    def flow(self, p) -> np.ndarray:
        """Horizontal flow (..., 2) at points (..., 3)."""
        p = np.asarray(p, float)
        out = np.zeros(p.shape[:-1] + (2,))
        out[..., 1] = (self.flow_peak_m_s * np.exp(-((p[..., 1] - self.flow_centre_y_m) / self.flow_width_m) ** 2)
                       * np.exp(-p[..., 2] / self.flow_decay_m))
        return out


def yoyo_vertical_speed(z: float, going_down: bool, depth_m: float, speed_m_s: float,
                        margin_m: float = 0.25) -> tuple[float, bool]:
    """The lawnmower's vertical part: a saw-tooth between margin_m below the surface and
    margin_m above the bottom at full vertical speed (a glider's or an AUV's yo-yo survey).
    Returns the vertical speed (z down) and whether it is going down afterwards."""
    if going_down and z >= depth_m - margin_m:
        going_down = False
    elif not going_down and z <= margin_m:
        going_down = True
    return (speed_m_s if going_down else -speed_m_s), going_down
