"""``hippoloc explore run`` and ``hippoloc explore campaign``."""

from __future__ import annotations

import numpy as np

from ..errors import HippolocError
from .fleet import CONTROLLERS
import sys
from pathlib import Path
from ..commandline import EXAMPLES, check_seed, link_options, signing_key


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if not names or bad:
        raise HippolocError(f"--controllers {text!r}: expected a comma-separated list of {', '.join(CONTROLLERS)}")
    return list(dict.fromkeys(names))


def run_explore(args, log=print) -> int:
    from ..atomic import write_json_atomic
    from .plots import plot_run
    from .scenario import load_scenario

    sc = load_scenario(args.scenario)
    if args.mavlink:
        return run_explore_mavlink(args, sc, log)
    if args.duration is not None:
        raise HippolocError("--duration is for --mavlink runs; an in-process run lasts the "
                            "scenario's duration_s")
    if args.sensor:
        raise HippolocError("--sensor is for --mavlink runs (a sensor on the vehicle)")
    if args.controller not in CONTROLLERS:
        raise HippolocError(f"--controller {args.controller!r}: expected one of {', '.join(CONTROLLERS)}")
    if sc.belief == "sparse" and args.controller == "greedy":
        raise HippolocError("--controller greedy needs the dense belief ([grid] belief = \"dense\")")
    res = sc.run(args.controller, args.seed)
    m = res.metrics(sc.crossing_variance)
    log(f"explore {sc.name} with {args.controller} ({sc.vehicles} vehicles, seed {args.seed}):")
    for k, v in m.items():
        log(f"  {k}: {v:.4g}" if np.isfinite(v) else f"  {k}: {'never' if k.startswith('crossing') else 'none'}")
    if args.plot:
        plot_run(res, sc, args.plot)
    if args.summary_json:
        write_json_atomic(args.summary_json, {"controller": args.controller, "seed": args.seed, **m})
    return 0


def run_explore_mavlink(args, sc, log) -> int:
    """``explore run --mavlink U1,U2,...``: the scenario's fleet is the vehicles on the links."""
    import numpy as np

    from ..atomic import write_json_atomic
    from ..drivers.mavlink_link import MavlinkLink, check_commanding
    from ..localization.live import sigterm_as_interrupt
    from .mavlink_fleet import explore_over_mavlink

    from .mavlink_fleet import MAVLINK_CONTROLLERS

    if args.controller not in MAVLINK_CONTROLLERS:
        raise HippolocError(f"--controller {args.controller!r} runs in process only; over MAVLink: "
                            f"{' or '.join(MAVLINK_CONTROLLERS)}")
    if sc.lattice.ndim == 3:
        raise HippolocError(f"{args.scenario}: a scenario in depth layers runs in process only (over MAVLink "
                            f"each vehicle holds its depth)")
    urls = [u.strip() for u in args.mavlink.split(",") if u.strip()]
    if not urls:
        raise HippolocError("--mavlink: give one URL per vehicle, separated by commas")
    if args.duration is not None and not 1e-3 <= args.duration <= 1e5:    # NaN fails too
        raise HippolocError(f"--duration must be a finite number from 0.001 to 1e+05 s, got {args.duration}")
    if not 0 <= args.sensor_still <= 600:
        raise HippolocError(f"--sensor-still must be a finite number from 0 to 600 s, got {args.sensor_still}")
    if args.sensor_still and not args.sensor:
        raise HippolocError("--sensor-still needs --sensor")
    from .mavlink_fleet import setpoint_box

    setpoint_box(sc)                     # a domain the setpoints' box fits in, before any link opens
    key = args.signing_key_bytes
    for u in urls:                       # every link checked before any opens
        check_commanding(u, key, args.allow_unsigned)
    links, sensor = [], None
    try:
        for u in urls:
            links.append(MavlinkLink(u, signing_key=key, allow_unsigned_commands=args.allow_unsigned))
        if args.sensor:
            from ..drivers.field_sensor import open_field_sensor

            # fake: the scenario's field at the position vehicle 1 reports (a rehearsal with
            # vehicle-sim, whose reported position is its true one)
            sensor = open_field_sensor(args.sensor, lambda: (links[0].position[1] if links[0].position else (0, 0)),
                                       lambda p: float(sc.truth.concentration(p)))
        with sigterm_as_interrupt():
            for i, link in enumerate(links):
                log(f"vehicle {i + 1}: {link.wait_autopilot(args.wait)} on {link.url}")
            run = explore_over_mavlink(sc, links, duration_s=args.duration, log=log,
                                       sensors={0: sensor} if sensor else None, still_s=args.sensor_still,
                                       controller=args.controller)
    except KeyboardInterrupt:
        log("stopped: vehicles left neutral")
        return 130
    finally:
        if sensor is not None:
            sensor.stop()
        for link in links:
            link.close()
    tv = np.asarray(run.total_variance)
    summary = {"vehicles": len(links), "duration_s": float(run.t_s[-1]) if run.t_s else 0.0,
               "total_variance_start": float(tv[0]) if tv.size else float("nan"),
               "total_variance_final": float(tv[-1]) if tv.size else float("nan"),
               "samples_per_vehicle": run.samples, "events": [[round(t, 2), i + 1, w] for t, i, w in run.events],
               "margin_m": run.margin_m, "ended_by": run.ended_by}
    if sensor is not None:
        summary.update({"sensor": args.sensor, "sensor_samples_placed": len(run.placed),
                        "sensor_samples_late": run.late, "sensor_lost": sensor.lost,
                        "sensor_noise_var": run.noise_var})
    log(f"explore {sc.name} over MAVLink: total variance {summary['total_variance_start']:.1f} -> "
        f"{summary['total_variance_final']:.1f} in {summary['duration_s']:.0f} s; samples {run.samples}")
    if args.summary_json:
        write_json_atomic(args.summary_json, summary)
    if run.ended_by != "done":
        # a failsafe ended it (the box, a lost position): not a completed exploration, for a
        # boot service either (follow's status)
        from ..control.commands import FAILSAFE_EXIT

        log(f"hippoloc: ended by a failsafe: {run.ended_by}; the exploration was not completed")
        return FAILSAFE_EXIT
    return 0


def run_campaign_command(args, log=print) -> int:
    from ..atomic import write_json_atomic
    from ..progress import Progress
    from .campaigns import explore_campaign, summarize_campaign
    from .plots import plot_campaign
    from .scenario import load_scenario

    sc = load_scenario(args.scenario)           # checked here, before any worker starts
    controllers = _controllers(args.controllers)
    if sc.belief == "sparse" and "greedy" in controllers:
        raise HippolocError("--controllers: greedy needs the dense belief ([grid] belief = \"dense\")")
    from ..plausible import TABLE

    runs = TABLE["campaign_runs"]
    if not runs.lo <= args.runs <= runs.hi:
        raise HippolocError(f"--runs {args.runs}: expected {runs.lo:g}-{runs.hi:g} ({runs.why})")
    if not args.serial:
        from importlib import import_module

        import_module("dask.distributed")      # not installed: one line naming the extra, before the folder is made
    bar = Progress(f"campaign {sc.name}", args.progress)
    records = explore_campaign(args.scenario, controllers, args.runs, args.out, scheduler=args.dask,
                               serial=args.serial, workers=args.workers, progress=bar)
    bar.close()
    summary = summarize_campaign(records)
    log(f"campaign {sc.name}: {args.runs} runs per controller in {args.out}/runs.jsonl")
    for c, s in summary.items():
        log(f"  {c:10} total variance p25/p50/p75 {s['total_variance_p25']:.2f} / {s['total_variance_p50']:.2f} / "
            f"{s['total_variance_p75']:.2f}, crossing p50 {s['crossing_time_p50_s']:g} s, RMSE p50 {s['rmse_p50']:.3f}")
    write_json_atomic(args.out / "summary.json", summary)
    if args.summary_json:
        write_json_atomic(args.summary_json, summary)
    if args.plot:
        plot_campaign(records, sc.pi.dt_s, sc.crossing_variance, args.plot)
    return 0


def add_explore_parser(sub, fmt) -> None:
    ex = sub.add_parser("explore", help="explore a field with a fleet: one run, or a Monte Carlo campaign",
                        description="PI-GMRF field exploration (thesis chapter 4, docs/explore.md) on "
                                    "the in-process fleet, against the random-walk, lawnmower and "
                                    "greedy baselines.", epilog=EXAMPLES["explore"], formatter_class=fmt)
    exsub = ex.add_subparsers(dest="explore_command", required=True, metavar="run|campaign")
    er = exsub.add_parser("run", help="one run of a scenario", epilog=EXAMPLES["explore"], formatter_class=fmt)
    er.add_argument("scenario", type=Path, help="scenario file (TOML)")
    er.add_argument("--controller", default="pi-lookahead",
                    help="pi-lookahead (default: hippoloc's planner), pi (the thesis' form), random, lawnmower or greedy")
    er.add_argument("--seed", type=int, default=0)
    er.add_argument("--plot", type=Path, help="figure: the truth with the paths, total variance over time")
    er.add_argument("--summary-json", type=Path)
    er.add_argument("--mavlink", metavar="URL1,URL2,...", help="the fleet over MAVLink, one link per vehicle "
                                                                "(field samples as NAMED_VALUE_FLOAT, docs/explore.md)")
    er.add_argument("--duration", type=float, help="with --mavlink: seconds (default: the scenario's)")
    er.add_argument("--sensor", metavar="SPEC", help="with --mavlink: a field sensor on vehicle 1 (this machine): "
                                                     "serial:PORT[@BAUD], tsys01[:BUS] or fake:SIGMA; its samples "
                                                     "replace the vehicle's NAMED_VALUE_FLOAT conc")
    er.add_argument("--sensor-still", type=float, default=0.0, metavar="S",
                    help="with --sensor: first S seconds still, disarmed: the sensor's noise variance")
    link_options(er, wait_for="each autopilot")
    ec = exsub.add_parser("campaign", help="many seeded runs per controller, on Dask",
                          epilog=EXAMPLES["explore"], formatter_class=fmt)
    ec.add_argument("scenario", type=Path, help="scenario file (TOML)")
    ec.add_argument("--runs", type=int, default=100, help="seeds 0..runs-1 per controller (default 100)")
    ec.add_argument("--controllers", default="pi-lookahead,pi,random,lawnmower,greedy")
    ec.add_argument("--out", type=Path, required=True, help="folder for runs.jsonl (resumable) and summary.json")
    ec.add_argument("--dask", metavar="ADDRESS", help="an existing Dask scheduler (default: a LocalCluster)")
    ec.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core)")
    ec.add_argument("--serial", action="store_true", help="no Dask: one run after another in this process")
    ec.add_argument("--summary-json", type=Path)
    ec.add_argument("--plot", type=Path, help="median and IQR of the total variance over time (Fig. 4.7)")
    ec.add_argument("--progress", action="store_true", default=None, help="show a progress bar")
    ex.set_defaults(func=_explore)


COMMANDS = {"explore": add_explore_parser}


def _explore(args) -> int:
    if args.explore_command == "run":
        check_seed(args)
        if args.duration is not None and not 0 < args.duration < np.inf:
            raise HippolocError(f"--duration must be finite and > 0, got {args.duration}")
        args.signing_key_bytes = signing_key(args) if args.mavlink else None
        return run_explore(args, log=(lambda m: print(m, file=sys.stderr)) if args.mavlink else print)
    if args.workers is not None and args.workers < 1:
        raise HippolocError(f"--workers must be >= 1, got {args.workers}")
    return run_campaign_command(args)
