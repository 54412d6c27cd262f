"""``hippoloc track`` and ``hippoloc follow``: load what the user named, run the closed loop,
print the summary, write the CSV, the figure and the summary JSON (each atomically)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..vehicle.attitude import euler_zyx
from ..vehicle.dynamics import POS, QUAT, RATE, VEL

CSV_HEADER = "t,x,y,z,qw,qx,qy,qz,u,v,w,p,q,r,roll_deg,pitch_deg,yaw_deg,x_seen,y_seen,z_seen,u1,u2,u3,u4,saturated"


def _vehicle(path):
    from ..vehicle import default_vehicle, load_vehicle

    return default_vehicle() if path is None else load_vehicle(path)


def write_run_csv(res, out: Path) -> None:
    from ..atomic import atomic_path

    eul = np.degrees(euler_zyx(res.states[:, QUAT]))
    table = np.column_stack([res.t_s, res.states[:, POS], res.states[:, QUAT], res.states[:, VEL],
                             res.states[:, RATE], eul, res.measured_m, res.inputs, res.saturated.astype(float)])
    with atomic_path(out) as tmp:
        np.savetxt(tmp, table, delimiter=",", header=CSV_HEADER, comments="", fmt="%.6g")


def _outputs(res, args, plot) -> None:
    from ..atomic import write_text_atomic

    if args.out:
        write_run_csv(res, args.out)
    if args.plot:
        plot(args.plot)
    if args.summary_json:
        write_text_atomic(args.summary_json, json.dumps(res.summary, indent=2) + "\n")


def _print_summary(summary: dict, log) -> None:
    for k, v in summary.items():
        log(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")


def _check_mavlink(args) -> None:
    if getattr(args, "mavlink", None):
        raise HippolocError("--mavlink: commanding a vehicle from track/follow is not built yet; "
                            "run without it to use the in-process simulator")


def run_track(args, log=print) -> int:
    from .closed_loop import Sensing, track
    from .plots import plot_track
    from .trajectories import Circle, FigureEight, load_trajectory_csv

    _check_mavlink(args)
    vehicle = _vehicle(args.vehicle)
    sensing = Sensing.parse(args.localization)
    if args.trajectory == "circle":
        traj = Circle(radius_m=args.radius, revolutions=args.revolutions)
    elif args.trajectory == "figure8":
        traj = FigureEight()
    else:
        traj = load_trajectory_csv(args.trajectory)
    res = track(traj, vehicle, sensing, seed=args.seed)
    log(f"track {args.trajectory} ({vehicle.name}, localization {sensing.name}, seed {args.seed}):")
    _print_summary(res.summary, log)
    _outputs(res, args, lambda p: plot_track(res, traj, p))
    return 0


def run_follow(args, log=print) -> int:
    from .closed_loop import Scenario, follow
    from .paths import load_path
    from .plots import plot_follow

    _check_mavlink(args)
    vehicle = _vehicle(args.vehicle)
    wpath = load_path(args.path)
    scenario = Scenario.named(args.scenario)
    res = follow(wpath, vehicle, args.controller, scenario, seed=args.seed)
    log(f"follow {wpath.name} with {args.controller} ({args.scenario}, {vehicle.name}, seed {args.seed}):")
    _print_summary(res.summary, log)
    _outputs(res, args, lambda p: plot_follow(res, wpath, p))
    if not res.summary["reached_end"]:
        log("warning: the vehicle did not reach the end of the path within the time limit")
    return 0
