"""``hippoloc calibrate``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ..errors import HippolocError
from ..commandline import EXAMPLES, check_outputs


def add_calibrate_parser(sub, fmt) -> None:
    ca = sub.add_parser("calibrate", help="fit the tank's EM range model from a calibration dataset",
                        description="Fit alpha, Gamma and the noise model sigma(R) of every EM "
                                    "beacon from RSS readings at known positions (a gantry grid or "
                                    "static points with ground truth) and write a calibration file.",
                        epilog=EXAMPLES["calibrate"], formatter_class=fmt)
    ca.add_argument("dataset", type=Path, nargs="?", help="calibration dataset (with ground truth)")
    ca.add_argument("--out", type=Path, required=True,
                    help="calibration file to write (TOML); with --sweep, the dataset directory")
    ca.add_argument("--plot", type=Path, help="fit figure (RSS and residuals against range, bias map)")
    ca.add_argument("--summary-json", type=Path, help="write the fit figures as JSON")
    ca.add_argument("--force", action="store_true",
                    help="replace an existing calibration file (a calibration costs tank time: "
                         "without --force it is never overwritten)")
    ca.add_argument("--method", choices=("robust", "plain"), default="robust",
                    help="robust (default) or plain least squares, for comparison")
    ca.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="show a progress bar (default: on a terminal)")
    sw = ca.add_argument_group("live sweep (docs/calibration-sweep.md)")
    sw.add_argument("--sweep", type=Path, metavar="GRID.toml",
                    help="move the receiver through this grid and record a calibration dataset "
                         "into --out; run again to resume an interrupted sweep")
    sw.add_argument("--gantry", metavar="CAN_CHANNEL",
                    help="CAN channel of the gantry (interface from the tank config); 'sim' runs "
                         "a simulated gantry in-process")
    sw.add_argument("--simulate-rf", action="store_true",
                    help="record from the RF simulator instead of a receiver (a rehearsal)")
    sw.add_argument("--record-iq", action="store_true", help="also keep the raw I/Q of every point")
    sw.add_argument("--seed", type=int, default=0, help="RF simulator seed (default 0)")
    sw.add_argument("--true-model", type=Path, help="RF simulator: true range model (calibration file)")
    ca.set_defaults(func=_calibrate)


COMMANDS = {"calibrate": add_calibrate_parser}


def _calibrate(args) -> int:
    if args.sweep:
        return _sweep(args)
    if args.dataset is None:
        raise HippolocError("calibrate needs a DATASET (or --sweep GRID.toml)")
    from ..atomic import write_json_atomic
    from ..calibration.file import write_calibration
    from ..calibration.run import calibrate, z_scores
    from ..dataset import load_dataset
    from ..progress import Progress

    ds = load_dataset(args.dataset)
    # every output checked before any work: none may be a directory or a file of the dataset,
    # and a figure must have a format matplotlib writes (else the calibration would already be
    # written when the figure fails)
    check_outputs(ds, (args.out, "--out"), (args.plot, "--plot"), (args.summary_json, "--summary-json"))
    if args.out.exists() and not args.force:
        # figures and summaries are replaced (atomically) as products of a run; a calibration
        # is the product of hours at the tank
        raise HippolocError("--out: a calibration file is already there; give --force to replace it",
                            args.out)
    has_em = ds.iq is not None or ds.rss_path is not None
    if not has_em and ds.audio is None:
        raise HippolocError("nothing to calibrate: the dataset has neither EM nor audio recordings",
                            ds.manifest_path)
    summary = {"dataset": ds.name, "method": args.method}
    stats, cal, result = {}, None, None
    if has_em:
        bar = Progress(f"calibrate {ds.name}", args.progress)
        result = calibrate(ds, args.method, progress=bar)
        bar.close()
        stats = result.fit_statistics()
        summary.update({"readings": result.n_readings,
                        "beacons": {f.id: {"alpha_np_per_m": f.alpha_np_per_m, "gamma_db": f.gamma_db,
                                           "noise_sigma0_db": f.noise_sigma0_db,
                                           "noise_slope_db_per_m": f.noise_slope_db_per_m, **stats[f.id]}
                                    for f in result.fits}})
        if ds.true_model_path is not None:
            summary.update(z_scores(result, ds.true_model_path))
        from dataclasses import replace

        # the gain it was made at: a replay at another gain moves Gamma by the tuner steps
        cal = replace(result.range_calibration(ds.name), receiver_gain_db=ds.recording_gain_db())
    if ds.audio is not None:
        from dataclasses import replace

        from ..calibration.file import RangeCalibration
        from ..calibration.run import calibrate_sound_speed

        sp = calibrate_sound_speed(ds)
        summary["acoustic"] = {"sound_speed_m_per_s": sp.sound_speed_m_per_s,
                               "sound_speed_se_m_per_s": sp.se_m_per_s,
                               "formula_sound_speed_m_per_s": sp.formula_m_per_s,
                               "tdoas": sp.tdoas, "residual_rms_s": sp.residual_rms_s}
        stats["acoustic"] = {"formula_sound_speed_m_per_s": sp.formula_m_per_s}
        base = cal or RangeCalibration((), {"source": f"hippoloc calibrate {ds.name}"})
        cal = replace(base, sound_speed_m_per_s=sp.sound_speed_m_per_s,
                      sound_speed_se_m_per_s=sp.se_m_per_s)
    write_calibration(args.out, cal, stats)
    if args.plot and result is not None:
        from ..plots import plot_calibration

        plot_calibration(args.plot, result, ds.tank)
    if args.summary_json:
        write_json_atomic(args.summary_json, summary)
    if result is not None:
        print(f"{'beacon':<7} {'alpha Np/m':>16} {'Gamma dB':>15} {'corr':>6} {'sigma(R) dB':>16} "
              f"{'resid dB':>9} {'CV range m':>10} {'pos':>5} {'flag':>5}")
        for f in result.fits:
            print(f"{f.id:<7} {f.alpha_np_per_m:8.3f} +-{f.alpha_se:6.3f} {f.gamma_db:7.2f} +-{f.gamma_se:5.2f} "
                  f"{f.correlation:6.2f} {f.noise_sigma0_db:5.2f} + {f.noise_slope_db_per_m:4.2f} R "
                  f"{f.residual_rms_db:9.2f} {f.cv_range_error_m:10.3f} {f.n_positions:5d} "
                  f"{len(f.flagged_positions):5d}")
        for key in ("alpha_z", "gamma_z"):
            if key in summary:
                print(f"{key} (error against the true model, in standard errors): "
                      + ", ".join(f"{k} {v:+.2f}" for k, v in summary[key].items()))
    if "acoustic" in summary:
        a = summary["acoustic"]
        print(f"speed of sound from {a['tdoas']} TDOAs: {a['sound_speed_m_per_s']:.2f} +- "
              f"{a['sound_speed_se_m_per_s']:.2f} m/s; from temperature and salinity "
              f"{a['formula_sound_speed_m_per_s']:.2f} m/s "
              f"(difference {a['sound_speed_m_per_s'] - a['formula_sound_speed_m_per_s']:+.2f} m/s)")
    print(f"wrote {args.out}")
    return 0


def _sweep(args) -> int:
    from ..calibration.file import load_calibration
    from ..calibration.sweep import SimulatedRfReceiver, load_sweep_plan, run_sweep
    from ..drivers.can_gantry import CanGantry

    if not args.gantry:
        raise HippolocError("--sweep needs --gantry CAN_CHANNEL (or --gantry sim)")
    plan = load_sweep_plan(args.sweep)
    if not args.simulate_rf:
        raise HippolocError("recording from a live RTL-SDR is not available yet (it comes with live "
                            "localization); use --simulate-rf to rehearse the sweep")
    true_model = load_calibration(args.true_model) if args.true_model else None
    if true_model is not None:
        true_model.for_ids(plan.tank.em.ids, args.true_model)
    receiver = SimulatedRfReceiver(plan.tank, args.seed, true_model)
    sim = None
    cfg = plan.tank.gantry
    channel = args.gantry
    if args.gantry == "sim":
        from dataclasses import replace

        from ..drivers.simulated_gantry import SimulatedGantry

        channel = f"hippoloc-sim-{os.getpid()}"
        cfg = replace(cfg, interface="virtual")
        sim = SimulatedGantry(channel, cfg, start_xy=plan.points_xy[0]).start()
    gantry = CanGantry(channel, cfg)
    try:
        counts = run_sweep(plan, gantry, receiver, args.out, args.gantry, args.record_iq)
    finally:
        gantry.close()
        if sim is not None:
            sim.stop()
    print(f"sweep complete: {counts['points']} points in {args.out} "
          f"({counts['recorded_now']} recorded now, {counts['resumed_from']} before); "
          f"fit it with: hippoloc calibrate {args.out} --out calibration.toml")
    return 0
