"""Figures: replay trajectories (like thesis Figs. 3.13/3.14) and CRLB maps (Fig. 3.8).

matplotlib is imported here, on first use, with the non-interactive Agg backend so that plots
work on a headless Raspberry Pi; files are written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=120, bbox_inches="tight")


def plot_replay(path, tank_size_m, beacons_m, t_est, x_est, truth=None, title: str = "") -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 8 * tank_size_m[1] / tank_size_m[0] + 0.8))
    ax.add_patch(plt.Rectangle((0, 0), tank_size_m[0], tank_size_m[1], fill=False, color="0.5"))
    ax.plot(beacons_m[:, 0], beacons_m[:, 1], "k^", ms=9, label="beacons")
    if truth is not None:
        ax.plot(truth["x_m"], truth["y_m"], "r-", lw=1.5, label="ground truth")
    ax.plot(x_est[:, 0], x_est[:, 1], "b.", ms=3, label="estimates")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_xlim(-0.1, tank_size_m[0] + 0.1)
    ax.set_ylim(-0.1, tank_size_m[1] + 0.1)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    _save(fig, path)
    plt.close(fig)


def plot_crlb_map(path, tank_size_m, beacons_m, xs, ys, root_trace_m, title: str = "") -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 8 * tank_size_m[1] / tank_size_m[0] + 0.8))
    mesh = ax.pcolormesh(xs, ys, root_trace_m.T, shading="auto", cmap="viridis",
                         vmax=np.percentile(root_trace_m, 95))
    fig.colorbar(mesh, ax=ax, label="sqrt(trace CRLB) [m]")
    ax.contour(xs, ys, root_trace_m.T, colors="w", linewidths=0.6,
               levels=np.percentile(root_trace_m, [10, 30, 50, 70]))
    ax.plot(beacons_m[:, 0], beacons_m[:, 1], "k^", ms=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(title)
    _save(fig, path)
    plt.close(fig)
