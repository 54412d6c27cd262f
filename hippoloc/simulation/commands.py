"""``hippoloc simulate``."""

from __future__ import annotations

from pathlib import Path

from ..commandline import EXAMPLES, check_seed, in_range
from ..errors import HippolocError


def add_simulate_parser(sub, fmt) -> None:
    sim = sub.add_parser("simulate", help="write a simulated dataset",
                         description="Write a simulated dataset (recording, ground truth, depth, "
                                     "manifest) into a new directory.",
                         epilog=EXAMPLES["simulate"], formatter_class=fmt)
    simsub = sim.add_subparsers(dest="sensor", required=True, metavar="SENSOR")
    em = simsub.add_parser("em", help="EM beacons: RSS turned into RTL-SDR cu8 I/Q (SigMF)",
                           description="Simulate EM beacons received by an RTL-SDR: RSS from the "
                                       "URSM with range-dependent noise, as 8-bit I/Q bursts.",
                           epilog=EXAMPLES["simulate"], formatter_class=fmt)
    from ..em.simulate import SCENARIOS, EMSimSettings
    d = EMSimSettings()
    em.add_argument("dir", type=Path, help="output directory (must not exist or be empty)")
    em.add_argument("--seed", type=int, default=d.seed, help="random seed (default %(default)s)")
    em.add_argument("--scenario", choices=SCENARIOS, default=d.scenario,
                    help="receiver path (default %(default)s)")
    em.add_argument("--tank", type=Path, help="tank config (default: the bundled example tank)")
    em.add_argument("--rate-hz", type=float, default=d.reading_rate_hz,
                    help="bursts per second (default %(default)s)")
    em.add_argument("--burst-samples", type=int, default=d.burst_samples,
                    help="samples per burst (default %(default)s)")
    em.add_argument("--ppm", type=float, default=d.ppm_error,
                    help="tuner crystal error in ppm (default %(default)s)")
    em.add_argument("--wall-bias-db", type=float, default=d.wall_bias_db,
                    help="RSS bias from wall reflections at a wall, dB (default %(default)s)")
    em.add_argument("--noise-dbfs", type=float, default=d.noise_dbfs,
                    help="receiver noise over the band, dB full scale (default %(default)s)")
    em.add_argument("--reflection-fraction", type=float, default=d.reflection_fraction,
                    help="share of the path's waypoints biased by a reflection (default %(default)s)")
    em.add_argument("--reflection-bias-db", type=float, default=d.reflection_bias_db,
                    help="RSS bias at those waypoints, dB (default %(default)s)")
    em.add_argument("--true-model", type=Path,
                    help="calibration file to use as the true range model (default: drawn from the seed)")

    from ..acoustic.simulate import SCENARIOS as AC_SCENARIOS, AcousticSimSettings
    a = AcousticSimSettings()
    ac = simsub.add_parser("acoustic", help="acoustic beacons: bursts in their schedule, recorded as WAV",
                           description="Simulate acoustic beacons sending bursts in their schedule to a "
                                       "moving receiver: fractional delays, spreading, noise at an SNR, "
                                       "clock drift, and with --reverb the tank's walls, floor and surface.",
                           epilog=EXAMPLES["acoustic"], formatter_class=fmt)
    ac.add_argument("dir", type=Path, help="output directory (must not exist or be empty)")
    ac.add_argument("--seed", type=int, default=a.seed, help="random seed (default %(default)s)")
    ac.add_argument("--scenario", choices=AC_SCENARIOS, default=a.scenario,
                    help="receiver path (default %(default)s)")
    ac.add_argument("--tank", type=Path, help="tank config (default: the bundled example tank)")
    ac.add_argument("--medium", choices=("water", "air"), default=a.medium, help="default %(default)s")
    ac.add_argument("--reverb", action="store_true", help="reflections from walls, floor and surface")
    ac.add_argument("--burst", choices=("thesis", "wideband"),
                    help="burst design (default: the tank config's, the recommended wideband)")
    ac.add_argument("--fs", type=float, help="sample rate in Hz (default 117000 in water, 47000 in air)")
    ac.add_argument("--snr-db", type=float, default=a.snr_db, help="default %(default)s")
    ac.add_argument("--drift-ppm", type=float, default=a.drift_ppm,
                    help="beacon clock against receiver clock (default %(default)s)")
    ac.add_argument("--duration", type=float, help="seconds (default: one lap of the path)")
    sim.set_defaults(func=_simulate)


COMMANDS = {"simulate": add_simulate_parser}


def _writing(out_dir, make):
    """``make()``, a failure to write (a full disk: no file name in the error, or the
    temporary's) named after the dataset being made, not after whatever was open then."""
    try:
        return make()
    except OSError as exc:
        raise HippolocError(f"cannot write the dataset: {exc.strerror or exc}", out_dir) from None


def _simulate(args) -> int:
    from ..em.simulate import EMSimSettings, simulate_em
    from ..progress import Progress

    if args.sensor == "acoustic":
        from ..acoustic.simulate import AcousticSimSettings, simulate_acoustic

        check_seed(args)
        in_range(args.fs, "--fs", 8e3, 1e6, "Hz")
        in_range(args.duration, "--duration", 1e-3, 3600, "s")
        in_range(args.snr_db, "--snr-db", -40.0, 100.0, "dB")
        in_range(args.drift_ppm, "--drift-ppm", -1000.0, 1000.0, "ppm")
        settings = AcousticSimSettings(scenario=args.scenario, seed=args.seed, medium=args.medium,
                                       reverb=args.reverb, burst=args.burst, sample_rate_hz=args.fs,
                                       snr_db=args.snr_db, drift_ppm=args.drift_ppm,
                                       duration_s=args.duration)
        bar = Progress("simulate")
        out = _writing(args.dir, lambda: simulate_acoustic(args.dir, settings, args.tank, progress=bar))
        bar.close()
        print(f"wrote {out} (acoustic, {args.medium}, scenario {args.scenario}, seed {args.seed})")
        return 0

    check_seed(args)
    # ranges a tank, a dongle and a beacon can have (docs/dataset-format.md: simulate)
    for value, flag, lo, hi, unit in ((args.rate_hz, "--rate-hz", 0.1, 100.0, "Hz"),
                                      (args.burst_samples, "--burst-samples", 256, 2 ** 20, "samples"),
                                      (args.ppm, "--ppm", -500.0, 500.0, "ppm"),
                                      (args.noise_dbfs, "--noise-dbfs", -150.0, 0.0, "dBFS"),
                                      (args.wall_bias_db, "--wall-bias-db", -30.0, 30.0, "dB"),
                                      (args.reflection_fraction, "--reflection-fraction", 0.0, 1.0, ""),
                                      (args.reflection_bias_db, "--reflection-bias-db", -30.0, 30.0, "dB")):
        in_range(value, flag, lo, hi, unit)
    settings = EMSimSettings(scenario=args.scenario, seed=args.seed, reading_rate_hz=args.rate_hz,
                             burst_samples=args.burst_samples, ppm_error=args.ppm,
                             noise_dbfs=args.noise_dbfs, wall_bias_db=args.wall_bias_db,
                             reflection_fraction=args.reflection_fraction,
                             reflection_bias_db=args.reflection_bias_db,
                             true_model_path=str(args.true_model) if args.true_model else None)
    bar = Progress("simulate")
    out = _writing(args.dir, lambda: simulate_em(args.dir, settings, args.tank, progress=bar))
    bar.close()
    print(f"wrote {out} (scenario {args.scenario}, seed {args.seed})")
    return 0
