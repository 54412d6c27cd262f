"""What the commands share (the command-line's helpers, its examples, the output policy's
checks) and the `check` command, which validates the root's formats (tank config, dataset)."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from .errors import HippolocError


def add_check_parser(sub, fmt) -> None:
    ck = sub.add_parser("check", help="validate a tank config or a dataset",
                        description="Load and validate a tank config (TOML) or a dataset "
                                    "directory and print what it holds.",
                        epilog=EXAMPLES["check"], formatter_class=fmt)
    ck.add_argument("path", type=Path, help="tank config file or dataset directory")
    ck.set_defaults(func=_check)


COMMANDS = {"check": add_check_parser}


class OneLineParser(argparse.ArgumentParser):
    """Command-line mistakes in one line, like every other error (argparse prints its usage
    first; --help still shows it)."""

    def error(self, message):
        self.exit(2, f"hippoloc: error: {self.prog}: {message} (see {self.prog} --help)\n")


EXAMPLES = {
    "doctor": ("example:\n  hippoloc doctor --tank tank.toml --mavlink udpout:192.168.2.2:14550 "
               "--signing-key ~/.hippoloc/key --record /var/lib/hippoloc"),
    "simulate": "example:\n  hippoloc simulate em out/rect --scenario rectangle-inside --seed 1",
    "replay": ("example:\n  hippoloc replay datasets/em-rectangle-inside --method pf "
               "--out estimates.csv --plot replay.png --summary-json summary.json"),
    "crlb": "example:\n  hippoloc crlb datasets/em-rectangle-inside/tank.toml --plot crlb.png",
    "calibrate": ("example:\n  hippoloc simulate em cal --scenario calibration-grid\n"
                  "  hippoloc calibrate cal --out calibration.toml --plot fit.png"),
    "burst": "example:\n  hippoloc burst --fs 117000\n  hippoloc burst --design thesis --fs 50000 --duration 0.075\n"
             "  hippoloc burst --design thesis --fs 117000 --duration 0.075 --write burst.wav",
    "acoustic": ("example:\n  hippoloc simulate acoustic out/tank --reverb --seed 1 --duration 20\n"
                 "  hippoloc simulate acoustic out/air --medium air --burst thesis"),
    "localize": ("example:\n  hippoloc vehicle-sim --listen udpin:127.0.0.1:14550 &\n"
                 "  hippoloc localize --source datasets/em-rectangle-inside --realtime "
                 "--mavlink udpout:127.0.0.1:14550 --out estimates.csv\n"
                 "  hippoloc localize --live --tank datasets/acoustic-reverb-water/tank.toml "
                 "--fake-mic datasets/acoustic-reverb-water --start-near 1.85 1.11 --depth 0.5 --record rec"),
    "vehicle-sim": "example:\n  hippoloc vehicle-sim --listen udpin:127.0.0.1:14550 --autopilot ardusub",
    "command": ("example:\n  hippoloc vehicle-sim --listen udpin:127.0.0.1:14550 --nav builtin &\n"
                "  hippoloc command hippoloc/examples/mission.toml --mavlink udpout:127.0.0.1:14550"),
    "check": "example:\n  hippoloc check my-tank.toml\n  hippoloc check datasets/em-rectangle-inside",
    "rss": "example:\n  hippoloc rss datasets/em-rectangle-inside --out rss.csv",
    "autopilot": ("example:\n  hippoloc autopilot setup --autopilot ardusub --route vision "
                  "--mavlink udpout:192.168.2.2:14550 --dry-run\n"
                  "  hippoloc autopilot setup --autopilot ardusub --mavlink udpout:127.0.0.1:14550 --reboot"),
    "spectrum": "example:\n  hippoloc spectrum datasets/em-rectangle-inside --plot waterfall.png",
    "explore": ("example:\n  hippoloc explore run hippoloc/examples/scenarios/thesis-table-4.1.toml --plot run.png\n"
                "  hippoloc explore campaign hippoloc/examples/scenarios/thesis-table-4.1.toml --runs 100 "
                "--controllers pi-lookahead,pi,random,lawnmower,greedy --out campaign --plot fig4.7.png"),
    "track": ("example:\n  hippoloc track circle --plot circle.png --summary-json circle.json\n"
              "  hippoloc track my-trajectory.csv --vehicle hippoloc/examples/vehicle-hippo3.toml "
              "--localization noise:0.05 --out run.csv"),
    "follow": ("example:\n  hippoloc follow hippoloc/examples/paths/thesis-table-2.1.toml "
               "--controller rhsc --scenario realistic --seed 1 --plot follow.png\n"
               "  hippoloc follow hippoloc/examples/paths/tank-loop.toml --controller alos\n"
               "  hippoloc vehicle-sim --autopilot px4 --start 0.8 0.6 0.5 &\n"
               "  hippoloc follow hippoloc/examples/paths/tank-loop.toml --mavlink udpout:127.0.0.1:14550 "
               "--localization acoustic"),
}


@contextlib.contextmanager
def numeric_warnings_held():
    """Floating-point warnings (numpy's RuntimeWarnings: overflow, invalid value) held back
    while a command runs: a command that then fails says so in its one error line and they are
    dropped (issue 21: 1e300 beacon positions printed numpy's warning and its source line
    before the error); a command that ends normally prints each once, as one line, with its
    count. Other warnings pass as they come."""
    held: dict = {}
    original = warnings.showwarning

    def hold(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, RuntimeWarning):
            key = (str(message), Path(filename).name, lineno)
            held[key] = held.get(key, 0) + 1
        else:
            original(message, category, filename, lineno, file, line)

    warnings.showwarning = hold
    try:
        yield held
    except BaseException:
        held.clear()
        raise
    finally:
        warnings.showwarning = original
        for (message, name, lineno), n in held.items():
            times = f", {n} times" if n > 1 else ""
            print(f"hippoloc: warning: numeric: {message} ({name}:{lineno}{times})", file=sys.stderr)


def link_options(p, allow_help: str = "allow commanding over a network link without signing",
                  wait_for: str = "the autopilot") -> None:
    """--signing-key, --allow-unsigned and --wait of the commands that command a vehicle."""
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file (32 bytes, mode 600)")
    p.add_argument("--allow-unsigned", action="store_true", help=allow_help)
    p.add_argument("--wait", type=float, default=10.0, help=f"seconds to wait for {wait_for} (default 10)")


RECOMMENDED_BURST_S = 0.03      # docs/acoustic.md: the wide-band burst, 30 ms in a 75 ms slot


RECOMMENDED_BURST_SEED = 7      # hippoloc/examples/tank.toml's burst_seed


def in_range(value, flag: str, lo: float, hi: float, unit: str) -> None:
    """A number from the command line: finite and within [lo, hi], else one line (None passes)."""
    if value is None:
        return
    if not np.isfinite(value) or not lo <= value <= hi:
        u = f" {unit}" if unit else ""
        raise HippolocError(f"{flag} must be a finite number from {lo:g} to {hi:g}{u}, got {value}")


def check_seed(args) -> None:
    if args.seed < 0:
        raise HippolocError(f"--seed must be >= 0, got {args.seed}")


def signing_key(args) -> bytes | None:
    if not args.signing_key:
        return None
    from .drivers.mavlink_link import load_signing_key

    return load_signing_key(args.signing_key)


PLOT_FORMATS = (".png", ".pdf", ".svg")


def single_command_parser(add_parser) -> argparse.ArgumentParser:
    """A parser of one command alone, as the command line reads it (``add_parser`` is the
    command's add_*_parser): install-service checks the options it writes into a unit with it."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = OneLineParser(prog="hippoloc", formatter_class=fmt)
    add_parser(p.add_subparsers(dest="command", required=True, metavar="COMMAND"), fmt)
    return p


def same_file(a: Path, b: Path) -> bool:
    """One file under two names: the same resolved path, or (both there) the same inode,
    through symbolic and hard links."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(ds, *outputs, inputs=()) -> None:
    """(path or None, flag) pairs: each a new or replaceable file, not one of the dataset's
    (``ds``, or None) nor any of ``inputs`` (the other files the run reads: a calibration, a
    path, a trajectory, a vehicle or tank file), by path and by inode."""
    from .atomic import check_special_output

    paths = []
    for path, flag in outputs:
        if path is None:
            continue
        path = Path(path)
        if check_special_output(path):
            continue                      # a device or FIFO: written in place, never replaced
        if ds is not None:
            dataset_output(ds, path, flag)
        elif path.is_dir():
            raise HippolocError(f"{flag}: is a directory, give a file name", path)
        for given in inputs:
            if given is not None and same_file(path, Path(given)):
                raise HippolocError(f"{flag}: would overwrite {Path(given).name}, an input of this run", path)
        if flag == "--plot" and path.suffix.lower() not in PLOT_FORMATS:
            raise HippolocError(f"--plot: give a {', '.join(PLOT_FORMATS[:-1])} or {PLOT_FORMATS[-1]} file", path)
        if any(same_file(path, other) for other in paths):
            raise HippolocError(f"{flag}: the same file as another output", path)
        paths.append(path)


def dataset_output(ds, out: Path, flag: str) -> None:
    """An output may not be a directory, nor a file of the dataset it is made from."""
    if out.is_dir():
        raise HippolocError(f"{flag}: is a directory, give a file name", out)
    # the files the manifest and its tank config name, not every file beside them: a previous
    # run's output in the dataset's folder is no file of the dataset, and a re-run replaces it
    if any(same_file(out, Path(p)) for p in dataset_files(ds)):
        raise HippolocError(f"{flag}: would overwrite a file of the dataset itself", out)


def dataset_files(ds):
    """Every file a dataset reads: manifest, tank, calibration, recordings, truth, depth."""
    files = [ds.manifest_path, ds.tank.path, ds.calibration_path,
             ds.rss_path, ds.truth_path, ds.depth_path, ds.true_model_path]
    if ds.iq is not None:
        files.append(ds.iq.path)
        if ds.iq.format == "sigmf":
            # a SigMF recording is two files: its metadata and the samples beside it (the
            # fuzzer's --out through a link to em.sigmf-data was taken)
            from .iq.readers import sigmf_meta_path

            meta = sigmf_meta_path(ds.iq.path)
            files += [meta, meta.with_suffix(".sigmf-data")]
    if ds.audio is not None:
        files.append(ds.audio.path)
    acoustic = getattr(ds.tank, "acoustic", None)
    if acoustic is not None and acoustic.schedule.burst_file is not None:
        files.append(acoustic.schedule.burst_file)
    return [f for f in files if f is not None]


def process_model(args, audio: bool = False) -> str:
    """--process-model as the pipeline names it; the constant-velocity model is the EKF's. Not
    given: constant-velocity for an acoustic recording with the EKF (2-sigma coverage 0.80-0.93
    on the pyroomacoustics family in known mode, against 0.4-0.75 with the random walk, and
    lower errors for a moving receiver: studies/room_family.py), else the random walk."""
    if args.process_model is None:
        smooth = getattr(args, "smooth", False)
        return "constant_velocity" if audio and args.method == "ekf" and not smooth else "random_walk"
    process = args.process_model.replace("-", "_")
    if process == "constant_velocity" and args.method != "ekf":
        raise HippolocError("--process-model constant-velocity works with --method ekf only")
    return process


READINGS_USED_MIN = 0.5      # below: replay warns (and --strict fails)


def drift_bound_note(summary: dict) -> str:
    """One clause when the clock-drift tracker spent more than a fifth of its cycles at its
    bound or refusing closures (acoustic.tdoa.drift_implausible)."""
    from .acoustic.tdoa import MAX_DRIFT_PPM, drift_implausible

    closures = summary.get("clock_closures", 0)
    refused, at_bound = summary.get("clock_closures_implausible", 0), summary.get("clock_closures_at_bound", 0)
    if not drift_implausible(closures, refused, at_bound):
        return ""
    bad = refused + at_bound
    return (f"the clock-drift tracker was at its +-{MAX_DRIFT_PPM:g} ppm bound or refused the cycle in "
            f"{bad} of {closures} schedule cycles: a drift no pair of crystals has, so the TDOAs are "
            "biased (reverberation, a reflection taken for the direct path) or the slot length is wrong")


def counted(counts: dict) -> str:
    """{"wide": 3, "low snr": 5} as "wide 3, low snr 5"."""
    return ", ".join(f"{why} {n}" for why, n in counts.items())


def rejection_reasons(summary: dict) -> str:
    """Where the readings a replay did not use went, by the stage that rejected them (the
    counts, not a guess at the cause)."""
    parts = []
    if summary.get("tdoas") is not None:
        parts.append(f"of {summary['tdoas']} TDOAs the extractor flagged {summary.get('tdoas_poor', 0)} "
                     f"as too poor a peak and {summary.get('tdoas_outlier', 0)} as outliers"
                     + (f" ({summary['slots_clipped']} slots clipped, {summary['slots_silent']} silent)"
                        if summary.get("slots_clipped") or summary.get("slots_silent") else ""))
    elif summary.get("em_flagged"):
        parts.append(f"{sum(summary['em_flagged'].values())} beacon readings flagged by the extractor "
                     f"({counted(summary['em_flagged'])})")
    elif summary.get("rejected_missing"):
        parts.append(f"{summary['rejected_missing']} beacon readings missing in the RSS file")
    if summary.get("rejected_gated"):
        parts.append(f"{summary['rejected_gated']} rejected by the filter's innovation gate (they disagree "
                     "with the estimate: a calibration or tank config that does not fit the recording)")
    if summary.get("clipped_readings"):
        parts.append(f"{summary['clipped_readings']} readings clipped")
    return "; ".join(parts) if parts else "the readings were incomplete"


def format_value(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def failsafe_options(args) -> dict:
    in_range(args.lost_after, "--lost-after", 1e-3, 3600.0, "s")
    in_range(args.max_sigma, "--max-sigma", 1e-4, 100.0, "m")
    return {"lost_after_s": args.lost_after, "max_sigma_m": args.max_sigma,
            "disarm_on_exit": args.disarm_on_exit, "allow_unsigned_commands": args.allow_unsigned}


def geodetic(args, tank):
    if args.position_message != "gps":
        return None
    if tank.geodetic is None:
        raise HippolocError("--position-message gps needs a [geodetic] origin in the tank config "
                            "(docs/tank-config.md)", tank.path)
    return tank.geodetic


def _check(args) -> int:
    from .config import load_tank_config
    from .dataset import load_dataset

    if args.path.is_dir():
        ds = load_dataset(args.path)
        truth = ds.truth()
        ds.depth()
        if ds.calibration_path:
            ds.calibration().for_ids(ds.tank.em.ids, ds.calibration_path)
        parts = []
        if ds.iq is not None:
            rec = ds.iq.open()
            parts.append(f"{len(rec.captures)} capture(s), {rec.n_samples} samples at "
                         f"{rec.sample_rate_hz / 1e6:g} MS/s over {rec.duration_s:.1f} s")
        if ds.rss_path is not None:
            parts.append(f"{ds.rss()[0].size} RSS readings")
        if ds.audio is not None:
            rec = ds.audio.open(ds.tank.acoustic.channel)
            parts.append(f"audio: {rec.duration_s:.1f} s at {rec.sample_rate_hz / 1e3:g} kHz ({ds.audio.medium})")
        if truth:
            parts.append(f"{truth['t_s'].size} ground-truth rows")
        print(f"dataset {ds.name}: " + ", ".join(parts))
        return 0
    cfg = load_tank_config(args.path)
    parts = [f"tank {cfg.tank.name or args.path.name} {cfg.tank.size_m} m"]
    if cfg.em:
        parts.append(f"{len(cfg.em.beacons)} EM beacons")
    if cfg.acoustic:
        parts.append(f"{len(cfg.acoustic.beacons)} acoustic beacons")
    print(f"{args.path}: ok: " + ", ".join(parts))
    return 0


# The output policy by construction (issue 21). Every option that names a file or a directory
# is an output or an input, by its dest; the walk below classifies every command's options when
# the parser is built, and main() checks each output given against every input given (by path
# and by inode, through links) and against the other outputs, and refuses a socket, before the
# command runs. A new command gets it without a line of its own; tests/test_output_policy.py
# walks the parser and fails on a path option this table does not classify. What a command
# knows beyond its options (a dataset's own files, a path's tank) it still checks itself
# (check_outputs).
OUTPUT_DESTS = frozenset({"out", "plot", "summary_json", "record", "record_root", "unit_dir", "dir", "write"})
INPUT_DESTS = frozenset({"tank", "true_model", "dataset", "calibration", "sweep", "source", "signing_key",
                         "fake_sdr", "fake_mic", "field", "mission", "vehicle", "trajectory", "path", "scenario",
                         "follow"})


def path_options(sp) -> tuple[list, list]:
    """(outputs, inputs) of one command's parser: (dest, the flag to name it by) each."""
    outputs, inputs = [], []
    for a in sp._actions:
        if isinstance(a, argparse._SubParsersAction) or a.dest in ("help", "version") or a.choices or a.nargs == 0:
            continue                      # a flag, or one of a few words: no file
        flag = a.option_strings[0] if a.option_strings else a.dest.upper()
        if a.dest in OUTPUT_DESTS:
            outputs.append((a.dest, flag))
        elif a.dest in INPUT_DESTS:
            inputs.append((a.dest, flag))
    return outputs, inputs


def classify_path_options(parser) -> None:
    """Stamp every leaf command's parser with its outputs and inputs (``_path_options``)."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for child in a.choices.values():
                if any(isinstance(b, argparse._SubParsersAction) for b in child._actions):
                    classify_path_options(child)
                else:
                    child.set_defaults(_path_options=path_options(child))


def check_declared_outputs(args) -> None:
    """Before a command runs: no output is one of its inputs or another output, none a
    socket (atomic.check_special_output); one line naming the output's option."""
    from .atomic import check_special_output

    outputs, inputs = getattr(args, "_path_options", ((), ()))
    given_inputs = []
    for dest, flag in inputs:
        value = getattr(args, dest, None)
        if isinstance(value, (str, Path)) and str(value) not in ("", "-"):
            given_inputs.append((Path(value), flag))
    seen = []
    for dest, flag in outputs:
        value = getattr(args, dest, None)
        if not isinstance(value, (str, Path)) or str(value) in ("", "-") or "{start}" in str(value):
            continue
        path = Path(value)
        if not check_special_output(path) and path.is_file() and not path.stat().st_mode & 0o222:
            # a file nobody may write: its owner made it read-only, and the rename of a finished
            # output would replace it all the same (as root, or in a writable directory)
            raise HippolocError(f"{flag}: is read-only; remove it or make it writable to replace it", path)
        for given, in_flag in given_inputs:
            if same_file(path, given):
                raise HippolocError(f"{flag}: would overwrite {given.name} ({in_flag}), an input of this run", path)
        for other, other_flag in seen:
            if same_file(path, other):
                raise HippolocError(f"{flag}: the same file as {other_flag}, another output", path)
        seen.append((path, flag))


def check_start_near(args, tank) -> None:
    """--start-near X Y: a point of the tank's floor plan (nan was taken and made the first
    beacon's search meaningless)."""
    near = getattr(args, "start_near", None)
    if near is None:
        return
    size = tank.tank.size_m
    if not all(math.isfinite(v) for v in near) or not (0 <= near[0] <= size[0] and 0 <= near[1] <= size[1]):
        raise HippolocError(f"--start-near {near[0]:g} {near[1]:g}: expected a point in the tank's "
                            f"{size[0]:g} x {size[1]:g} m floor plan")
