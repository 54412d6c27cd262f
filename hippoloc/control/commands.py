"""``hippoloc track`` and ``hippoloc follow``: load what the user named, run the closed loop,
print the summary, write the CSV, the figure and the summary JSON (each atomically)."""

from __future__ import annotations

import math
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
    from ..atomic import write_json_atomic

    if args.out:
        write_run_csv(res, args.out)
    if args.plot:
        plot(args.plot)
    if args.summary_json:
        write_json_atomic(args.summary_json, res.summary)


def _print_summary(summary: dict, log) -> None:
    """One figure a line; a figure that does not exist for this run (ALOS has no solver time)
    says so rather than printing nan (the JSON has null)."""
    for k, v in summary.items():
        if isinstance(v, float):
            log(f"  {k}: {v:.4g}" if math.isfinite(v) else f"  {k}: none")
        else:
            log(f"  {k}: {v}")


def _connect(args, log):
    """The link for --mavlink, refused before it opens when commanding would be unsigned."""
    from ..drivers.mavlink_link import MavlinkLink, check_commanding

    key = getattr(args, "signing_key_bytes", None)
    check_commanding(args.mavlink, key, args.allow_unsigned)
    return MavlinkLink(args.mavlink, signing_key=key, allow_unsigned_commands=args.allow_unsigned)


def run_track_mavlink(args, vehicle, traj, log) -> int:
    from ..config import load_tank_config
    from ..config import example_tank_path
    from .mavlink_loop import track_over_mavlink

    localization = "autopilot" if args.localization == "ideal" else args.localization
    if localization not in ("autopilot", "em", "acoustic", "fused"):
        raise HippolocError(f"--localization {args.localization}: over MAVLink expected ideal (the "
                            "autopilot's position), em, acoustic or fused")
    tank = load_tank_config(args.tank or example_tank_path())
    return _over_link(args, log, f"track over {args.mavlink} (localization {localization})",
                      lambda link: track_over_mavlink(traj, vehicle, link, tank.tank.size_m, localization,
                                                      tank, seed=args.seed, log=log))


def _over_link(args, log, title: str, run_on) -> int:
    """Connect, run ``run_on(link)`` with SIGTERM taken as Ctrl-C (the loop leaves the vehicle
    neutral either way), print and write the summary."""
    from ..localization.live import sigterm_as_interrupt

    link = _connect(args, log)
    try:
        with sigterm_as_interrupt():
            log(f"autopilot: {link.wait_autopilot(args.wait)} on {args.mavlink}")
            run = run_on(link)
    except KeyboardInterrupt:
        log("stopped: vehicle left neutral")
        return 130
    finally:
        link.close()
    log(title + ":")
    _print_summary(run.summary, log)
    if args.summary_json:
        from ..atomic import write_json_atomic

        write_json_atomic(args.summary_json, run.summary)
    return 0


def run_track(args, log=print) -> int:
    from .closed_loop import Sensing, track
    from .plots import plot_track
    from .trajectories import Circle, FigureEight, load_trajectory_csv

    vehicle = _vehicle(args.vehicle)
    if args.trajectory == "circle":
        traj = Circle(radius_m=args.radius, revolutions=args.revolutions)
    elif args.trajectory == "figure8":
        traj = FigureEight()
    else:
        traj = load_trajectory_csv(args.trajectory)
    if args.mavlink:
        if args.out or args.plot:
            raise HippolocError("--mavlink: --out and --plot are for the in-process simulator")
        return run_track_mavlink(args, vehicle, traj, log)
    sensing = Sensing.parse(args.localization)
    res = track(traj, vehicle, sensing, seed=args.seed)
    log(f"track {args.trajectory} ({vehicle.name}, localization {sensing.name}, seed {args.seed}):")
    _print_summary(res.summary, log)
    _outputs(res, args, lambda p: plot_track(res, traj, p))
    return 0


def run_follow_mavlink(args, vehicle, wpath, log) -> int:
    """``follow --mavlink``: hippoloc's outer loop, the vehicle over the link (mavlink_loop.py)."""
    from ..config import load_tank_config
    from .mavlink_loop import follow_over_mavlink

    tank = None
    args.localization = args.localization or "autopilot"
    if args.localization != "autopilot":
        tank_file = args.tank or wpath.tank_file
        if tank_file is None:
            raise HippolocError(f"--localization {args.localization} needs the tank's beacons: give "
                                "--tank, or name the tank in the path file's [domain]")
        tank = load_tank_config(tank_file)
    return _over_link(args, log, f"follow {wpath.name} with {args.controller} over {args.mavlink} "
                                 f"(localization {args.localization})",
                      lambda link: follow_over_mavlink(wpath, vehicle, link, args.controller, args.localization,
                                                       tank, seed=args.seed, margin_m=max(wpath.margin_m, 0.1),
                                                       log=log))


def run_follow(args, log=print) -> int:
    from .closed_loop import Scenario, follow
    from .paths import load_path
    from .plots import plot_follow

    vehicle = _vehicle(args.vehicle)
    wpath = load_path(args.path)
    if args.mavlink:
        if args.scenario != "ideal" or args.out or args.plot:
            raise HippolocError("--mavlink: --scenario, --out and --plot are for the in-process "
                                "simulator (the vehicle is real, or vehicle-sim)")
        return run_follow_mavlink(args, vehicle, wpath, log)
    tank, localization = None, None
    if args.localization == "autopilot":
        raise HippolocError("--localization autopilot is for --mavlink runs (in process there is no autopilot)")
    if args.localization is not None:
        from ..config import load_tank_config

        localization = args.localization
        tank_file = args.tank or wpath.tank_file
        if tank_file is None:
            raise HippolocError(f"--localization {localization} needs the tank's beacons: give "
                                "--tank, or name the tank in the path file's [domain]")
        tank = load_tank_config(tank_file)
    scenario = Scenario.named(args.scenario)
    res = follow(wpath, vehicle, args.controller, scenario, seed=args.seed, localization=localization, tank=tank)
    log(f"follow {wpath.name} with {args.controller} ({args.scenario}, {vehicle.name}, seed {args.seed}):")
    _print_summary(res.summary, log)
    _outputs(res, args, lambda p: plot_follow(res, wpath, p))
    if not res.summary["reached_end"]:
        log("warning: the vehicle did not reach the end of the path within the time limit")
    return 0
