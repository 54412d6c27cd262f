"""Figures of the closed loops: tracking like thesis Figs. 2.5/2.6 (roll, yaw, depth and body
rates over time, and the path), path following like Figs. 2.8-2.11 (the 3-D path, the
cross-track error, the pitch and yaw moments, the roll angle)."""

from __future__ import annotations

import numpy as np

from ..plots import _pyplot, _save
from ..vehicle.attitude import euler_zyx
from ..vehicle.dynamics import POS, QUAT, RATE


def plot_track(res, traj, path) -> None:
    plt = _pyplot()
    t = res.t_s
    eul = np.degrees(euler_zyx(res.states[:, QUAT]))
    ref = traj.position(t)
    fig = plt.figure(figsize=(11, 7))
    ax = fig.add_subplot(2, 2, 1)
    ax.plot(t, eul[:, 0], label="roll")
    ax.plot(t, np.degrees(np.unwrap(np.radians(eul[:, 2]))), label="yaw (unwrapped)")
    ax.set_xlabel("t (s)"), ax.set_ylabel("deg"), ax.legend(), ax.set_title("roll and yaw (Fig. 2.5)")
    ax = fig.add_subplot(2, 2, 2)
    ax.plot(t, res.states[:, 2], label="depth")
    ax.plot(t, ref[:, 2], "--", label="desired")
    ax.invert_yaxis(), ax.set_xlabel("t (s)"), ax.set_ylabel("z (m, down)"), ax.legend(), ax.set_title("depth")
    ax = fig.add_subplot(2, 2, 3)
    for i, name in enumerate("pqr"):
        ax.plot(t, res.states[:, RATE][:, i], label=name)
    ax.set_xlabel("t (s)"), ax.set_ylabel("rad/s"), ax.legend(), ax.set_title("body rates (Fig. 2.6)")
    ax = fig.add_subplot(2, 2, 4)
    ax.plot(ref[:, 0], ref[:, 1], "--", label="desired")
    ax.plot(res.states[:, 0], res.states[:, 1], label="vehicle")
    if res.measured_m is not None and not np.allclose(res.measured_m, res.states[:, POS]):
        ax.plot(res.measured_m[:, 0], res.measured_m[:, 1], ".", ms=1, alpha=0.4, label="seen by the controller")
    ax.set_aspect("equal"), ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.legend(), ax.set_title("path")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_follow(res, wpath, path) -> None:
    plt = _pyplot()
    t = res.t_s
    p = res.states[:, POS]
    fig = plt.figure(figsize=(12, 8))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    w = wpath.waypoints_m
    ax.plot(w[:, 0], w[:, 1], w[:, 2], "k--o", ms=3, label="path")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], label="vehicle")
    ax.invert_zaxis(), ax.set_xlabel("x"), ax.set_ylabel("y"), ax.set_zlabel("z (down)")
    ax.legend(), ax.set_title("path following (Fig. 2.8)")
    ax = fig.add_subplot(2, 2, 2)
    ax.plot(t, wpath.cross_track(p))
    ax.set_xlabel("t (s)"), ax.set_ylabel("m"), ax.set_title("cross-track error (Fig. 2.9)")
    ax = fig.add_subplot(2, 2, 3)
    ax.plot(t, res.inputs[:, 2], label="u3 pitch")
    ax.plot(t, res.inputs[:, 3], label="u4 yaw")
    ax.set_xlabel("t (s)"), ax.set_ylabel("N m"), ax.legend(), ax.set_title("moments (Fig. 2.10)")
    ax = fig.add_subplot(2, 2, 4)
    ax.plot(t, np.degrees(euler_zyx(res.states[:, QUAT])[:, 0]))
    ax.set_xlabel("t (s)"), ax.set_ylabel("deg"), ax.set_title("roll (Fig. 2.11)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
