"""``hippoloc track`` and ``hippoloc follow``: load what the user named, run the closed loop,
print the summary, write the CSV, the figure and the summary JSON (each atomically)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..vehicle.attitude import euler_zyx
from ..vehicle.dynamics import POS, QUAT, RATE, VEL
import sys
from ..commandline import EXAMPLES, check_outputs, check_seed, in_range, link_options, signing_key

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
    if args.live:
        if localization != "autopilot":
            raise HippolocError(f"--live runs hippoloc's live localization; --localization {args.localization} "
                                "is the simulated stand-in for it: give one of the two")
        localization = "live"
    elif localization not in ("autopilot", "em", "acoustic", "fused"):
        raise HippolocError(f"--localization {args.localization}: over MAVLink expected ideal (the "
                            "autopilot's position), em, acoustic or fused")
    tank = load_tank_config(args.tank or example_tank_path())
    live = None
    if args.live:
        r0 = traj.position(0.0)
        live = _live(args, tank, log, float(r0[2]), tuple(r0[:2]))
    return _over_link(args, log, f"track over {args.mavlink} (localization {localization})",
                      lambda link: track_over_mavlink(traj, vehicle, link, tank.tank.size_m, localization,
                                                      tank, seed=args.seed, log=log, live=live,
                                                      wait_armed=args.wait_armed))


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
    if run.summary.get("ended_by", "done") not in ("done", OPERATOR_DISARM):
        log(f"hippoloc: ended by a failsafe: {run.summary['ended_by']}; the path was not completed")
        return FAILSAFE_EXIT
    if run.summary.get("integrity") == "not held":
        from ..localization.commands import INTEGRITY_EXIT   # replay's and localize's status

        log("hippoloc: " + live_integrity_verdict(run.summary))
        return INTEGRITY_EXIT
    return 0


def live_integrity_verdict(summary: dict) -> str:
    """One line for a run whose live localization's integrity did not hold: the path was
    followed on positions the run could not vouch for (how much of it, why)."""
    from ..localization.replay import MAX_DEGRADED

    why = ", ".join(f"{k} ({v})" for k, v in list(summary.get("integrity_reasons", {}).items())[:3]) or "unknown"
    return (f"integrity not held: {100 * (1 - summary['estimates_ok_share']):.0f} % of the live estimates "
            f"degraded or lost (at most {100 * MAX_DEGRADED:.0f} % allowed); why (estimates): {why}; the "
            "path was followed on positions the run could not vouch for; the summary has each state's count")


# A run the failsafe ended is not a path completed: a distinct status, which the boot service
# does not restart on (ops/service.py: RestartPreventExitStatus) and reports as failed; so is
# a completed run whose live localization's integrity did not hold (localization/commands.py
# INTEGRITY_EXIT, replay's and localize's verdict).
FAILSAFE_EXIT = 4
OPERATOR_DISARM = "disarmed by the operator"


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
        box = None
        if getattr(args, "tank", None) is not None:      # the tank's box, when one is named
            from ..config import load_tank_config

            box = load_tank_config(args.tank).tank.size_m
        traj = load_trajectory_csv(args.trajectory, box)
    trajectory_file = None if args.trajectory in ("circle", "figure8") else args.trajectory
    check_outputs(None, (args.out, "--out"), (args.plot, "--plot"), (args.summary_json, "--summary-json"),
                  inputs=(trajectory_file, args.vehicle, getattr(args, "tank", None),
                          getattr(args, "calibration", None)))
    if args.mavlink:
        if args.out or args.plot:
            raise HippolocError("--mavlink: --out and --plot are for the in-process simulator")
        return run_track_mavlink(args, vehicle, traj, log)
    if args.live or args.wait_armed:
        raise HippolocError(f"--{'live' if args.live else 'wait-armed'} commands a vehicle: give it --mavlink URL")
    sensing = Sensing.parse(args.localization)
    res = track(traj, vehicle, sensing, seed=args.seed)
    log(f"track {args.trajectory} ({vehicle.name}, localization {sensing.name}, seed {args.seed}):")
    _print_summary(res.summary, log)
    _outputs(res, args, lambda p: plot_track(res, traj, p))
    return 0


def live_inputs(args, tank, log, plane_depth_m: float | None = None, start_near=None):
    """``follow --live``, ``track --live``: the factory run_outer_loop calls with its link, building hippoloc's
    live localization in this process (live_localization.py) on the tank's EM beacons
    (``args.em``: an RTL-SDR) and/or its acoustic beacons (``args.acoustic``: a microphone);
    with ``args.synthesize``, a rehearsal: the dongle's I/Q and the microphone's audio made from
    the simulator's true position (em/synthesizer.py, acoustic/synthesizer.py). The estimate is
    made in the plane at ``plane_depth_m`` (the path's mean depth; the autopilot's depth sensor
    gives z); ``start_near``: where the vehicle starts, for the acoustic schedule."""
    import time

    from ..localization.commands import start_recorders
    from ..localization.live import default_plane_depth
    from ..localization.live_inputs import LiveAudioRecording, LiveIQRecording, mic_source, sdr_source
    from .live_localization import LiveLocalization

    calibration = None
    if args.calibration is not None:
        from ..calibration.file import load_calibration

        calibration = load_calibration(args.calibration)

    def build(link, truth_of):
        if args.synthesize and truth_of is None:
            raise HippolocError("--synthesize: the signals are made from the simulator's true position "
                                f"(SIM_STATE), which the autopilot on {args.mavlink} does not send "
                                "(or the tank config has no [geodetic] origin to place it)")
        rng = np.random.default_rng(args.seed)
        origin = time.monotonic()
        iq = audio = None
        if args.em:
            factory = None
            if args.synthesize:
                from ..em.synthesizer import SynthesizedRtlSdr

                dongle = SynthesizedRtlSdr(tank, truth_of, rng, calibration)
                factory = dongle.open         # one device: an unplugged one stays unplugged
            iq = LiveIQRecording(sdr_source(tank, origin, log, device_factory=factory))
        if args.acoustic:
            stream = None
            if args.synthesize:
                from ..acoustic.synthesizer import SynthesizedInputStream

                stream = lambda cb, n: SynthesizedInputStream(tank, truth_of, rng, cb, n)  # noqa: E731
            audio = LiveAudioRecording(mic_source(tank, origin, log, stream_factory=stream))
        depth_of = lambda: float(link.position[1][2]) if link.position is not None else None  # noqa: E731
        plane = plane_depth_m if plane_depth_m is not None else default_plane_depth(tank, with_em=iq is not None)
        recorders = start_recorders(getattr(args, "record", None), tank.path, tank, iq, audio, plane)
        return LiveLocalization(tank, link, iq, args.calibration, plane, q_m2_per_s=args.process_noise,
                                depth_of=depth_of, log=log, origin=origin, audio=audio, start_near=start_near,
                                recorders=recorders)
    return build


def _live_kinds(args, tank) -> None:
    """--live's inputs: the tank's EM beacons by default where it has them, else its acoustic
    ones; a kind the tank lacks is refused."""
    if not (args.em or args.acoustic):
        args.em, args.acoustic = tank.em is not None, tank.em is None
    for kind in ("em", "acoustic"):
        if getattr(args, kind) and getattr(tank, kind) is None:
            raise HippolocError(f"{args.command} --live --{kind}: the tank config has no [{kind}] section", tank.path)


def follow_preflight(args) -> None:
    """The checks `follow` makes of its options before it opens a link or a device (the
    options' ranges, the key, the path, commanding unsigned, the tank and its --live inputs,
    the calibration); install-service runs them on the unit's command at install."""
    from ..config import load_tank_config
    from ..drivers.mavlink_link import check_commanding
    from .paths import load_path

    in_range(args.wait, "--wait", 1e-3, 600, "s")
    in_range(args.process_noise, "--process-noise", 1e-6, 1e3, "m^2/s^3")
    check_seed(args)
    args.signing_key_bytes = signing_key(args) if args.mavlink else None
    wpath = load_path(args.path)
    if args.mavlink:
        check_commanding(args.mavlink, args.signing_key_bytes, args.allow_unsigned)
    if args.live:
        tank_file = args.tank or wpath.tank_file
        if tank_file is None:
            raise HippolocError("--live needs the tank's beacons: give --tank, or name the tank in the path "
                                "file's [domain]")
        _live_kinds(args, load_tank_config(tank_file))
        if args.calibration is not None:
            from ..calibration.file import load_calibration

            load_calibration(args.calibration)


def _live(args, tank, log, plane_depth_m: float, start_near):
    """--live's inputs after its checks."""
    _live_kinds(args, tank)
    from ..localization.commands import record_directory

    args.record = record_directory(args.record)
    return live_inputs(args, tank, log, plane_depth_m, start_near)


def run_follow_mavlink(args, vehicle, wpath, log) -> int:
    """``follow --mavlink``: hippoloc's outer loop, the vehicle over the link (mavlink_loop.py)."""
    from ..config import load_tank_config
    from .mavlink_loop import follow_over_mavlink

    tank = None
    live = None
    if args.live:
        if args.localization not in (None, "live"):
            raise HippolocError(f"--live runs hippoloc's live localization; --localization {args.localization} "
                                "is the simulated stand-in for it: give one of the two")
        args.localization = "live"
    args.localization = args.localization or "autopilot"
    tank_file = args.tank or wpath.tank_file
    if args.localization != "autopilot" and tank_file is None:
        raise HippolocError(f"--localization {args.localization} needs the tank's beacons: give "
                            "--tank, or name the tank in the path file's [domain]")
    if tank_file is not None:
        # on the autopilot's own position too: the tank's geodetic origin places a simulated
        # autopilot's truth (SIM_STATE), which the summary is then scored against (docs/control.md;
        # without it a SITL run was scored against the autopilot's own estimate)
        tank = load_tank_config(tank_file)
    if args.live:
        live = _live(args, tank, log, float(np.mean(wpath.waypoints_m[:, 2])), tuple(wpath.waypoints_m[0][:2]))
    return _over_link(args, log, f"follow {wpath.name} with {args.controller} over {args.mavlink} "
                                 f"(localization {args.localization})",
                      lambda link: follow_over_mavlink(wpath, vehicle, link, args.controller, args.localization,
                                                       tank, seed=args.seed, margin_m=max(wpath.margin_m, 0.1),
                                                       log=log, live=live, wait_armed=args.wait_armed))


def run_follow(args, log=print) -> int:
    from .closed_loop import Scenario, follow
    from .paths import load_path
    from .plots import plot_follow

    vehicle = _vehicle(args.vehicle)
    wpath = load_path(args.path)
    check_outputs(None, (args.out, "--out"), (args.plot, "--plot"), (args.summary_json, "--summary-json"),
                  inputs=(args.path, wpath.tank_file, args.vehicle, args.tank, getattr(args, "calibration", None)))
    if args.mavlink:
        if args.scenario != "ideal" or args.out or args.plot:
            raise HippolocError("--mavlink: --scenario, --out and --plot are for the in-process "
                                "simulator (the vehicle is real, or vehicle-sim)")
        return run_follow_mavlink(args, vehicle, wpath, log)
    if args.live or args.wait_armed:
        raise HippolocError(f"--{'live' if args.live else 'wait-armed'} commands a vehicle: give it --mavlink "
                            "URL (for the in-process simulator, --localization em|acoustic|fused)")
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


def loop_options(sp) -> None:
    """The options track and follow share."""
    sp.add_argument("--vehicle", type=Path, help="vehicle file (TOML, docs/vehicle.md; default: "
                                                 "the bundled HippoCampus)")
    sp.add_argument("--seed", type=int, default=0, help="seed of the position noise (default 0)")
    sp.add_argument("--mavlink", metavar="URL", help="command a vehicle over MAVLink (follow; "
                                                     "docs/control.md says what each autopilot gets)")
    sp.add_argument("--out", type=Path, help="time series CSV (state, what the controller saw, inputs)")
    sp.add_argument("--plot", type=Path, help="figure (PNG/PDF/SVG)")
    sp.add_argument("--summary-json", type=Path, help="the summary as JSON (docs/control.md)")
    sp.add_argument("--wait-armed", action="store_true",
                    help="with --mavlink: arm nothing; localize and wait for the operator to arm the "
                         "vehicle, then start (a disarm ends the run): the gate of a boot-time service")
    link_options(sp)


def add_command_parser(sub, fmt) -> None:
    cm = sub.add_parser("command", help="run a scripted mission (arm, waypoints, hold, surface)",
                        description="Run a mission file (docs/mission.md) over MAVLink: arm, go "
                                    "through waypoints, hold, surface. Progress comes from the "
                                    "autopilot's LOCAL_POSITION_NED. Whatever ends it, the vehicle "
                                    "is left neutral, then disarmed if the mission says so.",
                        epilog=EXAMPLES["command"], formatter_class=fmt)
    cm.add_argument("mission", type=Path, help="mission file (TOML)")
    cm.add_argument("--mavlink", metavar="URL", help="the autopilot (pymavlink URL); required unless --dry-run")
    link_options(cm)
    cm.add_argument("--dry-run", action="store_true", help="check the mission and list its steps")

    cm.set_defaults(func=_command)


def add_track_parser(sub, fmt) -> None:
    tr = sub.add_parser("track", help="track a trajectory with the geometric controller (simulated)",
                        description="Geometric tracking on SO(3) (thesis 2.3) with flatness "
                                    "feed-forward, on the in-process 6-DOF simulator: the circle of "
                                    "eq. 2.25, a figure eight, or a trajectory CSV (t,x,y,z[,roll]).",
                        epilog=EXAMPLES["track"], formatter_class=fmt)
    tr.add_argument("trajectory", help="circle, figure8, or a CSV file")
    tr.add_argument("--localization", default="ideal", metavar="ideal|noise:SIGMA|em|acoustic|fused",
                    help="the controller's position: in process the true one (ideal) or 10 Hz fixes "
                         "with SIGMA m noise; with --mavlink the autopilot's own (ideal) or hippoloc's "
                         "em, acoustic or fused localization made from the simulator's truth")
    tr.add_argument("--radius", type=float, default=0.8, help="circle radius (m; default 0.8, fits the example tank)")
    tr.add_argument("--revolutions", type=float, default=2.0, help="circle revolutions (default 2)")
    tr.add_argument("--tank", type=Path, help="the tank: a trajectory CSV must lie in its box; with --mavlink its beacons too (default the example tank)")
    loop_options(tr)
    live_options(tr)
    tr.set_defaults(func=_track)


def add_follow_parser(sub, fmt) -> None:
    fo = sub.add_parser("follow", help="follow a waypoint path with RHSC or ALOS (simulated)",
                        description="Path following (thesis 2.4) on the in-process 6-DOF simulator: "
                                    "receding horizon sliding control, or the 3-D ALOS baseline. "
                                    "Scenarios: ideal (exact model, no limits) and realistic (C_A "
                                    "dropped and damping 50 %% off in the controller, 0.2 m position "
                                    "noise, |u3|, |u4| <= 0.5 N m).",
                        epilog=EXAMPLES["follow"], formatter_class=fmt)
    fo.add_argument("path", type=Path, help="path file (TOML, docs/control.md)")
    fo.add_argument("--controller", choices=("rhsc", "alos"), default="rhsc")
    fo.add_argument("--scenario", choices=("ideal", "realistic"), default="ideal")
    loop_options(fo)
    fo.add_argument("--localization", choices=("autopilot", "em", "acoustic", "fused"), default=None,
                    help="hippoloc's own localization on the tank's beacons (measurements made from "
                         "the true position; in process it replaces the scenario's noisy fixes), or "
                         "with --mavlink the autopilot's LOCAL_POSITION_NED (the default there)")
    fo.add_argument("--tank", type=Path, help="with --localization or --live: the tank config (default: the "
                                              "path's domain)")
    live_options(fo)
    fo.set_defaults(func=_follow)


def live_options(sp) -> None:
    """The options of hippoloc's live localization in the loop's process (follow, track)."""
    sp.add_argument("--live", action="store_true",
                    help="with --mavlink: hippoloc's live localization in this process, on the same link "
                         "(an RTL-SDR on the tank's EM beacons; docs/control.md)")
    sp.add_argument("--em", action="store_true", help="with --live: the EM beacons (an RTL-SDR; the default "
                                                     "where the tank has them)")
    sp.add_argument("--acoustic", action="store_true", help="with --live: the acoustic beacons (a microphone)")
    sp.add_argument("--synthesize", action="store_true",
                    help="with --live: a rehearsal; the dongle's I/Q and the microphone's audio made from "
                         "the simulator's true position")
    sp.add_argument("--calibration", type=Path, help="with --live: the tank's EM calibration")
    sp.add_argument("--process-noise", type=float, default=1.0,
                    help="with --live: the filter's white acceleration, m^2/s^3 (default 1: tuned for control)")
    sp.add_argument("--record", type=Path, metavar="DIR",
                    help="with --live: record the inputs as they come (a dataset: SigMF I/Q, WAV audio); "
                         "{start} in DIR becomes the UTC start time")


def follow_parser() -> argparse.ArgumentParser:
    """A parser of `hippoloc follow ...` alone (install-service checks the options it writes
    into a unit with it)."""
    from ..commandline import single_command_parser

    return single_command_parser(add_follow_parser)


COMMANDS = {"command": add_command_parser, "track": add_track_parser, "follow": add_follow_parser}


def _command(args) -> int:
    from ..control.mission import MissionRunner, load_mission

    in_range(args.wait, "--wait", 1e-3, 600, "s")         # inf waited for ever
    mission = load_mission(args.mission)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if args.dry_run:
        for k, step in enumerate(mission.steps):
            print(f"step {k + 1}/{len(mission.steps)}: {step.describe()}")
        return 0
    if not args.mavlink:
        raise HippolocError("--mavlink URL is required (or --dry-run)")
    key = signing_key(args)
    from ..drivers.mavlink_link import MavlinkLink, check_commanding

    check_commanding(args.mavlink, key, args.allow_unsigned)   # before the link opens
    from ..localization.live import sigterm_as_interrupt

    link = MavlinkLink(args.mavlink, signing_key=key, allow_unsigned_commands=args.allow_unsigned)
    try:
        with sigterm_as_interrupt():
            log(f"autopilot: {link.wait_autopilot(args.wait)} on {args.mavlink}")
            MissionRunner(link, mission, log).run()
    except KeyboardInterrupt:
        log("stopped: vehicle left neutral")
        return 130
    finally:
        link.close()
    return 0


def _track(args) -> int:
    in_range(args.wait, "--wait", 1e-3, 600, "s")
    in_range(args.radius, "--radius", 1e-2, 100.0, "m")
    in_range(args.revolutions, "--revolutions", 1e-3, 1000.0, "")
    in_range(args.process_noise, "--process-noise", 1e-6, 1e3, "m^2/s^3")
    check_seed(args)
    args.signing_key_bytes = signing_key(args) if args.mavlink else None
    return run_track(args, log=lambda m: print(m, file=sys.stderr) if args.mavlink else print(m))


def _follow(args) -> int:
    follow_preflight(args)
    return run_follow(args, log=lambda m: print(m, file=sys.stderr) if args.mavlink else print(m))
