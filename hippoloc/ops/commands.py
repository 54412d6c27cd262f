"""``hippoloc vehicle-sim``, ``autopilot``, ``install-service`` and ``doctor``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import HippolocError
from ..commandline import EXAMPLES, check_seed, in_range, link_options, signing_key


def add_vehicle_sim_parser(sub, fmt) -> None:
    vs = sub.add_parser("vehicle-sim", help="a MAVLink vehicle to test against",
                        description="A MAVLink vehicle in pure Python to rehearse against: heartbeats "
                                    "as ArduSub or PX4, the 6-DOF vehicle moved by setpoints, modes and "
                                    "pilot input, the autopilots' default streams, position rules, "
                                    "failsafes and signing (drivers/mavlink_vehicle_sim.py).",
                        epilog=EXAMPLES["vehicle-sim"], formatter_class=fmt)
    vs.add_argument("--listen", action="append", metavar="URL",
                    help="pymavlink URL (default udpin:127.0.0.1:14550); give it again for another "
                         "link to the same vehicle (one per client: localize, command)")
    vs.add_argument("--allow-remote-listen", action="store_true",
                    help="listen beyond this machine (udpin:0.0.0.0:..., tcpin:, udp:); refused otherwise")
    vs.add_argument("--autopilot", choices=("ardusub", "px4"), default="ardusub")
    vs.add_argument("--signing-key", type=Path, help="accept commands only when signed with this key")
    vs.add_argument("--start", type=float, nargs=3, default=(1.0, 1.0, 0.5), metavar=("X", "Y", "Z"),
                    help="where the vehicle starts, tank frame (m; default 1 1 0.5)")
    vs.add_argument("--field", type=Path, metavar="SCENARIO",
                    help="sample the scenario's simulated field at 1 Hz (NAMED_VALUE_FLOAT conc, flow_x, "
                         "flow_y) and drift in its flow")
    vs.add_argument("--seed", type=int, default=0, help="seed of the field samples' noise")
    vs.add_argument("--params", choices=("configured", "stock"), default="configured",
                    help="parameters set up for hippoloc's positions (default), or the firmware's "
                         "stock values, to rehearse `hippoloc autopilot setup`")
    vs.add_argument("--nav", choices=("external", "builtin"), default="external",
                    help="ArduSub's position: only the positions it is sent and fuses, as in a tank "
                         "(default: no position, no GUIDED, dead reckoning after a loss), or a source "
                         "of its own (a DVL and positioning system wired to it)")
    vs.set_defaults(func=_vehicle_sim)


def add_autopilot_parser(sub, fmt) -> None:
    ap = sub.add_parser("autopilot", help="set an autopilot up to take hippoloc's positions",
                        description="Read the autopilot's parameters, show what must change for "
                                    "its EKF to fuse hippoloc's positions, set them on request, "
                                    "read them back and say when a reboot is needed "
                                    "(docs/mavlink.md).",
                        epilog=EXAMPLES["autopilot"], formatter_class=fmt)
    aps = ap.add_subparsers(dest="action", required=True, metavar="ACTION")
    su = aps.add_parser("setup", help="check and set the parameters for external positions",
                        epilog=EXAMPLES["autopilot"], formatter_class=fmt)
    su.add_argument("--autopilot", choices=("ardusub", "px4"), required=True)
    su.add_argument("--route", choices=("vision", "gps"), default="vision",
                    help="VISION_POSITION_ESTIMATE (default) or GPS_INPUT")
    su.add_argument("--mavlink", metavar="URL", required=True, help="the autopilot (pymavlink URL)")
    su.add_argument("--dry-run", action="store_true", help="read and compare only; set nothing")
    su.add_argument("--velocity", action="store_true",
                    help="ArduSub: fuse the velocity `localize --process-model constant-velocity` "
                         "sends (EK3_SRC1_VELXY 6 for vision, 3 for gps)")
    su.add_argument("--reboot", action="store_true", help="reboot the autopilot when a changed "
                         "parameter needs it")
    link_options(su, "set parameters over an unsigned link that is not loopback")
    ap.set_defaults(func=_autopilot)


def add_install_service_parser(sub, fmt) -> None:
    sv = sub.add_parser("install-service", help="a systemd unit running `localize --live` (or `follow --live`) at boot",
                        description="Write a systemd unit that runs `hippoloc localize --live` at "
                                    "boot with these options, restarts it on failure and keeps "
                                    "every recording (docs/raspberry-pi.md); with --follow, `follow PATH --live "
                                    "--wait-armed` instead. Options after -- go "
                                    "to the command as they are.",
                        epilog=("example:\n  sudo .venv/bin/hippoloc install-service --tank /etc/hippoloc/tank.toml "
                                "--user pi --record-root /var/lib/hippoloc/recordings "
                                "--mavlink udpout:192.168.2.2:14550 --signing-key /etc/hippoloc/key -- --em"),
                        formatter_class=fmt)
    sv.add_argument("--tank", type=Path, required=True)
    sv.add_argument("--user", required=True, help="the user it runs as (in plugdev, audio, dialout)")
    sv.add_argument("--record-root", type=Path, help="recordings go to DIR/<UTC start time>")
    sv.add_argument("--mavlink", metavar="URL")
    sv.add_argument("--signing-key", type=Path)
    sv.add_argument("--out", type=Path, help="estimates CSV")
    sv.add_argument("--follow", type=Path, metavar="PATH",
                    help="install the loop on the vehicle instead: `follow PATH --live --wait-armed` (it "
                         "follows once the operator arms the vehicle; needs --mavlink)")
    sv.add_argument("--name", help="unit name (default hippoloc-localize, with --follow hippoloc-follow)")
    sv.add_argument("--unit-dir", type=Path, default=Path("/etc/systemd/system"))
    sv.add_argument("--dry-run", action="store_true", help="print the unit, write nothing")
    sv.add_argument("localize_options", nargs=argparse.REMAINDER,
                    help="-- then further `localize` options (e.g. -- --em --max-sigma 0.3)")
    sv.set_defaults(func=_install_service)


def add_doctor_parser(sub, fmt) -> None:
    dr = sub.add_parser("doctor", help="check every part the configuration needs (dongle, sound "
                                       "card, CAN, autopilot, disk, CPU)",
                        description="One line per part: OK, or what is wrong and how to fix it. "
                                    "Exit 0 only when every part the configuration needs is OK "
                                    "(docs/raspberry-pi.md).",
                        epilog=EXAMPLES["doctor"], formatter_class=fmt)
    dr.add_argument("--tank", type=Path, help="the tank config (which parts are needed)")
    dr.add_argument("--mavlink", metavar="URL", help="the autopilot to check")
    dr.add_argument("--route", choices=("vision", "gps"), default="vision",
                    help="how positions go to the autopilot (default vision)")
    dr.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file")
    dr.add_argument("--allow-unsigned", action="store_true",
                    help="check an autopilot on another machine without signing (loopback and serial need no key)")
    dr.add_argument("--gantry", metavar="CAN_CHANNEL", help="the gantry's CAN channel to check")
    dr.add_argument("--record", type=Path, metavar="DIR", help="where recordings go (free disk)")
    dr.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the autopilot (default 5)")
    dr.add_argument("--cpu-seconds", type=float, default=1.0,
                    help="seconds of signal the CPU check processes (default 1)")
    dr.set_defaults(func=_doctor)


COMMANDS = {"vehicle-sim": add_vehicle_sim_parser, "autopilot": add_autopilot_parser, "install-service": add_install_service_parser, "doctor": add_doctor_parser}


def _vehicle_sim(args) -> int:
    import time

    from ..drivers.mavlink_vehicle_sim import VehicleSim

    check_seed(args)
    key = signing_key(args)
    sample_field, noise = None, (0.3, 0.05)
    if args.field is not None:
        from ..explore.scenario import load_scenario

        sc = load_scenario(args.field)
        sample_field, noise = sc.truth, (sc.concentration_var, sc.flow_var)
    try:
        urls = args.listen or ["udpin:127.0.0.1:14550"]
        sim = VehicleSim(urls[0], args.autopilot, extra_urls=tuple(urls[1:]), signing_key=key,
                         start_position_m=tuple(args.start), sample_field=sample_field,
                         field_noise_var=noise, field_seed=args.seed, params_profile=args.params,
                         allow_remote_listen=args.allow_remote_listen, nav=args.nav).start()
    except HippolocError:
        raise
    except Exception as exc:
        raise HippolocError(f"cannot listen on {' '.join(urls)}: {exc}") from None
    print(f"vehicle-sim ({args.autopilot}) on {', '.join(urls)}; Ctrl-C to stop", file=sys.stderr)
    try:
        while True:
            time.sleep(5)
            print(f"{'armed' if sim.armed else 'disarmed'} {sim.mode} at {sim.p.round(2).tolist()} m; "
                  f"{len(sim.positions)} positions, {sim.gcs_heartbeats} GCS heartbeats", file=sys.stderr)
    finally:
        sim.stop()


def _autopilot(args) -> int:
    from ..ops.autopilot_setup import setup
    from ..drivers.mavlink_link import MavlinkLink, check_commanding

    in_range(args.wait, "--wait", 1e-3, 600, "s")
    key = signing_key(args)
    if not args.dry_run:
        check_commanding(args.mavlink, key, args.allow_unsigned)   # before the link opens
    link = MavlinkLink(args.mavlink, signing_key=key, allow_unsigned_commands=args.allow_unsigned)
    log = lambda m: print(m)  # noqa: E731
    try:
        print(f"autopilot: {link.wait_autopilot(args.wait)} on {args.mavlink}", file=sys.stderr)
        setup(link, args.autopilot, args.route, apply=not args.dry_run, reboot=args.reboot, log=log,
              velocity=args.velocity)
    finally:
        link.close()
    return 0


def _install_service(args) -> int:
    from ..ops.service import ServiceOptions, install

    extra = list(args.localize_options)
    if extra[:1] == ["--"]:
        extra = extra[1:]
    name = args.name or ("hippoloc-follow" if args.follow else "hippoloc-localize")
    opts = ServiceOptions(args.tank, args.user, args.record_root, args.mavlink, args.signing_key,
                          args.out, extra, name, follow=args.follow)
    install(opts, args.unit_dir, args.dry_run)
    return 0


def _doctor(args) -> int:
    from ..config import load_tank_config
    from ..drivers.probe import MachineProbes
    from ..ops.doctor import examine, report

    in_range(args.wait, "--wait", 1e-3, 600, "s")
    in_range(args.cpu_seconds, "--cpu-seconds", 0.05, 60, "s")
    tank = load_tank_config(args.tank) if args.tank else None
    findings = examine(tank, MachineProbes(), mavlink=args.mavlink, gantry=args.gantry,
                       record_dir=args.record, wait_s=args.wait, signing_key=signing_key(args),
                       autopilot_route=args.route, cpu_seconds=args.cpu_seconds,
                       allow_unsigned=args.allow_unsigned)
    return report(findings)
