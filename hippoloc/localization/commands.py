"""``hippoloc replay`` and ``hippoloc localize``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..errors import HippolocError
from ..localization.replay import MAX_DEGRADED as MAX_DEGRADED_SHARE
from ..commandline import check_start_near, EXAMPLES, READINGS_USED_MIN, check_outputs, counted, failsafe_options, format_value, geodetic, in_range, process_model, signing_key, drift_bound_note, rejection_reasons


def add_replay_parser(sub, fmt) -> None:
    rp = sub.add_parser("replay", help="localize from a dataset and compare with its ground truth",
                        description="Run RSS extraction and estimation on a dataset, write the "
                                    "estimates and print a summary (against ground truth when "
                                    "the dataset has it).",
                        epilog=EXAMPLES["replay"], formatter_class=fmt)
    rp.add_argument("dataset", type=Path, help="dataset directory (with dataset.toml)")
    rp.add_argument("--method", choices=("ekf", "pf"), default="ekf", help="estimator (default ekf)")
    rp.add_argument("--out", type=Path, help="estimates CSV to write")
    rp.add_argument("--plot", type=Path, help="figure of truth and estimates (PNG, PDF, SVG)")
    rp.add_argument("--summary-json", type=Path, help="write the summary figures as JSON")
    rp.add_argument("--calibration", type=Path,
                    help="calibration file (default: the dataset's, else the config prior)")
    rp.add_argument("--dims", type=int, choices=(2, 3), help="estimate in 2-D or 3-D (default: manifest)")
    rp.add_argument("--particles", type=int, default=2000, help="particles for --method pf (default 2000)")
    rp.add_argument("--process-noise", type=float, default=None,
                    help="random-walk intensity q in m^2/s (default 0.01 with EM data alone, ~0.2 m/s "
                         "at 5 Hz; 3e-3 with acoustic data)")
    rp.add_argument("--process-model", choices=("random-walk", "constant-velocity"), default=None,
                    help="the EKF's motion model (default: constant-velocity for an acoustic recording, "
                         "whose 2-sigma coverage the thesis' random walk leaves at 0.4-0.6; random-walk "
                         "otherwise and with --smooth); constant-velocity also estimates the velocity, "
                         "--process-noise is then in m^2/s^3 (default 0.1 with audio, 0.01 with EM alone)")
    rp.add_argument("--tdoa-mode", choices=("known", "xcorr"), default="known",
                    help="acoustic: matched filter with the known burst (default) or the thesis' "
                         "cross-correlation of consecutive slots")
    rp.add_argument("--phat", action="store_true", help="acoustic xcorr: PHAT weighting")
    rp.add_argument("--no-direct-path", action="store_true",
                    help="acoustic: take the highest correlation peak, not the earliest significant one")
    rp.add_argument("--surface-echo", choices=("auto", "on", "off"), default="auto",
                    help="acoustic known mode: fit the surface echo jointly; auto (default): in "
                         "water, where it measured better in three of four cases (docs/acoustic.md)")
    rp.add_argument("--start-near", type=float, nargs=2, metavar=("X", "Y"),
                    help="acoustic without audio.first_beacon: where the receiver starts (m), to tell "
                         "which beacon sends first when the layout is symmetric; it decides only where "
                         "the other assignments put the receiver at least twice as far from it")
    rp.add_argument("--sensors", choices=("all", "em", "acoustic"), default="all",
                    help="which of the dataset's sensors to localize from (default all: fused); "
                         "em or acoustic alone, to compare a fused run with each sensor's own")
    rp.add_argument("--seed", type=int, default=0, help="particle filter seed (default 0)")
    rp.add_argument("--smooth", action="store_true",
                    help="offline Rauch-Tung-Striebel smoothing of the estimates (random-walk "
                         "model; on the PF's mean and covariance); the summary and --out are "
                         "then the smoothed ones, filter_rmse_m the filter's")
    rp.add_argument("--strict", action="store_true",
                    help="fail (exit 2, nothing written) on any warning: fewer than half the "
                         "readings used, a configured burst not found in the recording")
    rp.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="show a progress bar (default: on a terminal)")
    rp.set_defaults(func=_replay)


def add_localize_parser(sub, fmt) -> None:
    lo = sub.add_parser("localize", help="localize live, or play a dataset through the live path",
                        description="Run the localization pipeline as it runs live and stream the "
                                    "estimates (CSV, and VISION_POSITION_ESTIMATE over MAVLink). "
                                    "--source plays a recorded dataset; --live reads an RTL-SDR "
                                    "and/or a microphone (or --fake-sdr / --fake-mic DATASET).",
                        epilog=EXAMPLES["localize"], formatter_class=fmt)
    src = lo.add_mutually_exclusive_group(required=True)
    src.add_argument("--source", type=Path, metavar="DATASET", help="play this dataset")
    src.add_argument("--live", action="store_true", help="live input (needs --tank): EM from an RTL-SDR "
                                                          "and/or TDOAs from a microphone")
    lo.add_argument("--realtime", action="store_true", help="at recording speed (default: as fast as possible)")
    lo.add_argument("--speed", type=float, default=1.0, help="with --realtime: times recording speed (default 1)")
    lo.add_argument("--mavlink", metavar="URL", help="send positions to an autopilot (pymavlink URL, "
                                                      "e.g. udpout:127.0.0.1:14550)")
    lo.add_argument("--out", default="-", help="estimates CSV (default: standard output)")
    lo.add_argument("--method", choices=("ekf", "pf"), default="ekf", help="estimator (default ekf)")
    lo.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file (32 bytes, mode 600)")
    lo.add_argument("--wait", type=float, default=10.0, metavar="S",
                    help="with --mavlink: seconds to wait for the autopilot's heartbeat (default 10)")
    lo.add_argument("--position-message", choices=("vision", "gps"), default="vision",
                    help="VISION_POSITION_ESTIMATE (local frame, default) or GPS_INPUT from the tank "
                         "config's [geodetic] origin, as an underwater GPS sends it")
    lo.add_argument("--process-model", choices=("random-walk", "constant-velocity"), default="random-walk",
                    help="constant-velocity (EKF): also estimates the velocity, sent to the autopilot "
                         "as VISION_SPEED_ESTIMATE or in GPS_INPUT (vn, ve, vd)")
    lo.add_argument("--process-noise", type=float, default=None, metavar="Q",
                    help="random-walk intensity q in m^2/s (default as replay: 0.01 with EM alone, 3e-3 with acoustic)")
    lo.add_argument("--lost-after", type=float, default=0.5, metavar="S",
                    help="failsafe: no estimate for S seconds -> neutral hold (default 0.5)")
    lo.add_argument("--max-sigma", type=float, metavar="M",
                    help="failsafe: position sigma above M metres -> no positions, neutral hold")
    lo.add_argument("--disarm-on-exit", action="store_true",
                    help="disarm the vehicle when localize stops (after the neutral command)")
    lo.add_argument("--allow-unsigned", action="store_true",
                    help="allow commands (neutral hold, disarm) over a network link without signing")
    lo.add_argument("--web", metavar="[ADDR:]PORT",
                    help="serve the live view (docs/raspberry-pi.md): tank, position, 2-sigma ellipse, "
                         "trail, readings, failsafe, link; loopback unless --web-remote")
    lo.add_argument("--web-remote", action="store_true", help="let --web listen beyond this machine")
    lo.add_argument("--tank", type=Path, help="--live: the tank config (receiver settings, beacons)")
    lo.add_argument("--calibration", type=Path, help="--live: calibration file (default: the config prior)")
    lo.add_argument("--fake-sdr", type=Path, metavar="DATASET",
                    help="--live: play this dataset's I/Q through a fake dongle at real-time pace")
    lo.add_argument("--em", action="store_true", help="--live: EM from the RTL-SDR (default when the "
                                                       "config has [em])")
    lo.add_argument("--acoustic", action="store_true", help="--live: TDOAs from the microphone "
                                                             "([acoustic.receiver]; default without [em])")
    lo.add_argument("--fake-mic", type=Path, metavar="DATASET",
                    help="--live: play this dataset's audio through a fake input stream at real-time pace")
    lo.add_argument("--start-near", type=float, nargs=2, metavar=("X", "Y"),
                    help="acoustic without a known first beacon: where the receiver starts (m), to tell "
                         "which beacon sends first when the layout is symmetric (a rectangle); it decides "
                         "only where the other assignments put the receiver at least twice as far from it")
    lo.add_argument("--depth", type=float, metavar="M",
                    help="--live: the receiver's depth for 2-D estimation (default: the beacons' mean depth)")
    lo.add_argument("--duration", type=float, help="--live: stop after this many seconds")
    lo.add_argument("--record", type=Path, metavar="DIR",
                    help="--live: record into DIR while localizing, as a dataset (I/Q as SigMF, audio "
                         "as WAV; readable up to the last flush after a crash); {start} in DIR "
                         "becomes the UTC start time (a new directory at every start)")
    lo.set_defaults(func=_localize)


COMMANDS = {"replay": add_replay_parser, "localize": add_localize_parser}


def replay_warnings(ds, summary: dict, fails: bool) -> list[str]:
    """What a replay's figures show that its user should hear of (each one line): a burst that
    is not in the recording, few readings used (not when the run ``fails`` anyway), a drift
    tracker at its bound, estimates the ground truth does not cover."""
    from ..acoustic.bursts import BURST_MATCH_MIN

    warnings = []
    if summary.get("burst_match", np.inf) < BURST_MATCH_MIN:
        warnings.append(f"{ds.audio.path}: the configured burst does not stand out of the recording "
                        f"(burst_match {summary['burst_match']:.2f} < {BURST_MATCH_MIN}): the beacons "
                        "probably send another one; give it as acoustic.schedule.burst_file, or use "
                        "--tdoa-mode xcorr")
    if summary["readings"] and summary["readings_used_fraction"] < READINGS_USED_MIN and not fails:
        offered = summary["readings"] - summary.get("em_readings_held_back", 0)
        warnings.append(f"only {summary['readings_used']} of {offered} readings used "
                        f"({100 * summary['readings_used_fraction']:.0f} %): {rejection_reasons(summary)}")
    drift = drift_bound_note(summary)
    if drift:
        warnings.append(f"{ds.audio.path}: {drift}")
    if summary.get("estimates_without_truth"):
        n = summary["estimates_without_truth"]
        warnings.append(f"{ds.truth_path}: the ground truth does not cover {n} estimate(s) "
                        + ("(none at all: no error figures)" if "rmse_m" not in summary else
                           "(left out of the error figures)"))
    return warnings


def _replay(args) -> int:
    from ..atomic import write_json_atomic
    from ..csvio import estimate_rows, tank_frame, write_estimates
    from ..dataset import load_dataset
    from ..progress import Progress
    from ..localization.replay import replay, summarize

    in_range(args.particles, "--particles", 1, 1_000_000, "")      # 1e6: ~50 MB of state
    in_range(args.process_noise, "--process-noise", 1e-12, 1e3, "")
    ds = with_sensors(load_dataset(args.dataset), args.sensors)
    check_start_near(args, ds.tank)
    check_outputs(ds, (args.out, "--out"), (args.plot, "--plot"), (args.summary_json, "--summary-json"),
                  inputs=(args.calibration,))
    truth = ds.truth()
    bar = Progress(f"replay {ds.name}", args.progress)
    from ..acoustic.tdoa import TdoaSettings

    tdoa = TdoaSettings(mode=args.tdoa_mode, phat=args.phat, direct_path=not args.no_direct_path)
    process = process_model(args, audio=ds.audio is not None)
    if args.smooth:
        from ..localization.replay import check_smoothable

        check_smoothable(process)
    result = replay(ds, args.method, args.dims, args.calibration, args.process_noise,
                    args.particles, args.seed, progress=bar, tdoa_settings=tdoa,
                    surface_echo=args.surface_echo, start_near=args.start_near, process=process)
    bar.close()
    filtered = summarize(result, truth)
    if args.smooth:
        from ..localization.replay import smoothed

        result = smoothed(result)
    summary = {"dataset": ds.name, "method": args.method, "sensors": args.sensors, "process_model": process.replace("_", "-"),
               "smoothed": bool(args.smooth), **summarize(result, truth)}
    if args.smooth and "rmse_m" in filtered:
        summary["filter_rmse_m"] = filtered["rmse_m"]
    if result.estimates and summary["readings"] and not summary["readings_used"]:
        # estimates that no reading moved are the start guess: figures of nothing
        raise HippolocError(f"none of the {summary['readings']} readings was used "
                            f"({rejection_reasons(summary)}); nothing written", ds.manifest_path)
    # no estimates with outputs asked for is an error (below), one line: no warning before it
    warnings = replay_warnings(ds, summary, fails=not result.estimates and bool(args.out or args.plot))
    for w in warnings:
        print(f"hippoloc: warning: {w}", file=sys.stderr)
    if warnings and args.strict:
        raise HippolocError(f"--strict: {len(warnings)} warning(s), nothing written")
    if args.strict and summary.get("integrity") == "not held":
        raise HippolocError(f"--strict: integrity not held ({100 * (1 - summary['integrity_ok']):.0f} % of the "
                            f"estimates degraded or lost), nothing written")
    if result.estimates:
        t, x, P = result.arrays()
        p3, P3 = tank_frame(x, P, ds.plane_depth_m)
        if args.out:
            write_estimates(args.out, estimate_rows(t, p3, P3), [e.hpl_m for e in result.estimates],
                            [e.state for e in result.estimates])
        if args.plot:
            from ..plots import plot_replay

            beacons = ds.tank.em.positions if result.rss_model is not None else result.tdoa_model.beacons_m
            plot_replay(args.plot, ds.tank.tank.size_m, beacons, t, p3, truth,
                        f"{ds.name}, {args.method.upper()}"
                        + (f", RMSE {summary['rmse_m'] * 100:.1f} cm" if "rmse_m" in summary else ""))
    elif args.out or args.plot:
        if ds.has_em:
            why = counted(summary["em_flagged"]) if summary.get("em_flagged") else "below the SNR threshold or missing"
            raise HippolocError(f"no estimates: no reading had enough valid beacons (beacon readings "
                                f"flagged: {why})", ds.iq.path if ds.iq else ds.rss_path)
        raise HippolocError("no estimates: no TDOA passed the quality and consistency checks",
                            ds.audio.path)
    if args.summary_json:
        write_json_atomic(args.summary_json, summary)
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        print(f"{k:<{width}}  {format_value(v)}")
    return verdict_exit(summary, args.method)


INTEGRITY_EXIT = 3      # the run completed, its outputs are written, its integrity did not hold


def verdict_exit(summary: dict, method: str) -> int:
    """The exit status of a completed run: 0, or INTEGRITY_EXIT with its one line on stderr."""
    verdict = integrity_verdict(summary, method)
    if verdict:
        print(f"hippoloc: {verdict}", file=sys.stderr)
        return INTEGRITY_EXIT
    return 0


def with_sensors(ds, sensors: str):
    """The dataset with only the chosen sensors' recordings (``--sensors``); refused in one
    line when the dataset has no recording of the one asked for."""
    import dataclasses

    if sensors == "em":
        if not ds.has_em:
            raise HippolocError("--sensors em: the dataset has no EM recording ([iq] or rss)", ds.manifest_path)
        return dataclasses.replace(ds, audio=None)
    if sensors == "acoustic":
        if ds.audio is None:
            raise HippolocError("--sensors acoustic: the dataset has no audio recording ([audio])", ds.manifest_path)
        return dataclasses.replace(ds, iq=None, rss_path=None)
    return ds


def integrity_verdict(summary: dict, method: str) -> str | None:
    """One line when a run's integrity did not hold (replay_integrity's verdict): how much of
    the run, from when, why (by stage), and the protection level it could give; None when it
    held."""
    if summary.get("integrity") != "not held":
        return None
    if summary.get("clock_offset_found"):
        off, sig = summary["clock_offset_s"], summary["clock_offset_sigma_s"]
        return (f"integrity not held: the audio's time stamps run {abs(off):.2f} s (+-{sig:.2f}) "
                f"{'late' if off > 0 else 'early'} against the I/Q's (the EM readings fit the acoustic "
                f"track best shifted by that much; a position is off by it times the speed): check the "
                f"manifest's audio.start_s ({'lower' if off > 0 else 'raise'} it by {abs(off):.2f} s) or "
                f"the capture's latency. The outputs are written, with each estimate's state; "
                f"--sensors em and --sensors acoustic run each sensor alone")
    bad = 1 - summary["integrity_ok"]
    reasons = summary.get("integrity_reasons", {})
    why = ", ".join(f"{k} ({v})" for k, v in list(reasons.items())[:3]) or "unknown"
    other = "pf" if method == "ekf" else "ekf"
    return (f"integrity not held: {100 * bad:.0f} % of the estimates degraded or lost (at most "
            f"{100 * MAX_DEGRADED_SHARE:.0f} % allowed), first at {summary['integrity_first_failed_s']:.1f} s; "
            f"why (estimates): {why}; protection level median {summary['hpl_median_m']:.3f} m, p95 "
            f"{summary['hpl_p95_m']:.3f} m. The outputs are written, with each estimate's state; "
            f"--method {other} may hold where {method} did not")


def _localize(args) -> int:
    from ..dataset import load_dataset
    from ..localization.live import localize_dataset

    if args.live:
        return _localize_live(args)         # its checks are live_preflight's
    in_range(args.wait, "--wait", 1e-3, 600, "s")
    in_range(args.speed, "--speed", 1e-3, 1e4, "")
    in_range(args.process_noise, "--process-noise", 1e-12, 1e3, "")
    key = signing_key(args)
    ds = load_dataset(args.source)
    check_start_near(args, ds.tank)
    check_outputs(ds, (args.out, "--out"))
    origin = geodetic(args, ds.tank)
    result, _ = localize_dataset(ds, args.realtime, args.speed, args.mavlink, args.out, args.method,
                                 wait_autopilot_s=args.wait, signing_key=key,
                                 geodetic=origin, q_m2_per_s=args.process_noise, start_near=args.start_near,
                                 process=process_model(args), web=args.web, web_remote=args.web_remote,
                                 **failsafe_options(args))
    # the same verdict as replay's: a run whose integrity did not hold does not exit 0
    if result is not None and result.estimates:
        from ..localization.replay import integrity_summary

        return verdict_exit(integrity_summary(result), args.method)
    return 0


def record_directory(record: Path | None) -> Path | None:
    """``--record DIR`` as it will be written: ``{start}`` replaced by the UTC start time (a
    service restarted after a failure records into a new directory each time); refused where a
    recording already is."""
    import time

    if record is not None and "{start}" in str(record):
        record = Path(str(record).replace("{start}", time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())))
    if record is not None and any((record / name).exists() for name in ("dataset.toml", "em.sigmf-data", "audio.wav")):
        raise HippolocError("a recording is already there; choose another --record directory", record)
    return record


RECORDING_FILES = ("dataset.toml", "tank.toml", "em.sigmf-data", "em.sigmf-meta", "audio.wav")


def _missing_dirs(record: Path | None) -> list:
    """The directories a recording into ``record`` will make (it and its missing parents)."""
    made = []
    d = record
    while d is not None and not d.exists() and d != d.parent:
        made.append(d)
        d = d.parent
    return made


def discard_empty_recording(record: Path | None, made_dirs: list) -> None:
    """A run that failed before its first block recorded nothing: its manifest and empty
    files go, and the directories it made (a failed `--record rec/x` left rec/x/ with an empty
    recording in it)."""
    if record is None:
        return
    for name in RECORDING_FILES:
        try:
            (record / name).unlink(missing_ok=True)
        except OSError:
            pass                      # not there to remove (a file where a folder was asked for)
    for d in made_dirs:
        try:
            d.rmdir()                 # only if empty: nothing of anybody else's goes
        except OSError:
            break


def start_recorders(record: Path | None, tank_path, tank, iq, audio, plane: float, on_fail=None) -> list:
    """``--record DIR``: the inputs recorded as they come (SigMF I/Q, WAV audio) into a
    directory that is a dataset from the start; the recorders, to close at the end. A directory
    that cannot be written ends the run before it starts (``on_fail()``, then one line)."""
    from ..recording.manifest import write_live_manifest

    recorders = []
    if record is not None:
        from ..recording.sigmf import SigmfRecorder
        from ..recording.wav import WavRecorder

        from ..ops.writer_lock import WriterLock

        lock = None
        made = _missing_dirs(record)
        try:
            record.mkdir(parents=True, exist_ok=True)
            # held until the recorders have closed (it is the last of them): a second run
            # recording here at the same time is refused
            lock = WriterLock(record, "a live recording")
            if iq is not None:
                iq.recorder = SigmfRecorder(record / "em", tank.em.receiver.sample_rate_hz)
                recorders.append(iq.recorder)
            if audio is not None:
                audio.recorder = WavRecorder(record / "audio.wav", int(audio.sample_rate_hz))
                recorders.append(audio.recorder)
            write_live_manifest(record, tank_path, tank, iq is not None, audio and audio.sample_rate_hz, plane)
            if iq is not None and audio is not None:
                def with_audio_start(_t0: float) -> None:
                    # replay puts I/Q time 0 at its first sample; the audio started elsewhere on
                    # the shared clock (earlier: the acoustic chain reads first). Written as soon
                    # as both are known, so that a crash leaves it in the manifest.
                    t_iq, t_audio = iq.first_t0_s, audio.source.t0_s
                    if t_iq is not None and t_audio is not None:
                        write_live_manifest(record, tank_path, tank, True, audio.sample_rate_hz, plane,
                                            audio_start_s=t_audio - t_iq)

                iq.on_first_block = audio.on_first_block = with_audio_start
        except BaseException as exc:       # an OSError, or the folder held by another run
            held_elsewhere = isinstance(exc, HippolocError) and lock is None
            if not held_elsewhere:
                # what this start made goes again (a full disk left rec/ with a 0-byte
                # audio.wav, issue 32); a folder another run holds is not touched
                for r in recorders:
                    try:
                        r.close()
                    except OSError:
                        pass
                discard_empty_recording(record, made)
            if lock is not None:
                lock.close()
            if on_fail is not None:
                on_fail()
            if not isinstance(exc, OSError):
                raise
            raise HippolocError(f"cannot record there: {exc.strerror or exc}", record) from None
        recorders.append(lock)
    return recorders


def live_preflight(args):
    """Every check `localize --live` makes of its options before it opens a device, a link or
    a port (install-service runs it on the unit's command at install: a unit that fails at
    every start, restarting every 5 s, is refused instead). Returns (tank, use EM, use
    acoustic, the signing key)."""
    from ..config import load_tank_config

    in_range(args.wait, "--wait", 1e-3, 600, "s")
    if args.tank is None:
        raise HippolocError("--live needs --tank TANK.toml (the receiver settings and the beacons)")
    tank = load_tank_config(args.tank)
    use_em = args.em or args.fake_sdr is not None
    use_ac = args.acoustic or args.fake_mic is not None
    if not (use_em or use_ac):
        use_em, use_ac = tank.em is not None, tank.em is None
    if use_em and tank.em is None:
        raise HippolocError("--live --em: the tank config has no [em] section", args.tank)
    if use_ac and tank.acoustic is None:
        raise HippolocError("--live --acoustic: the tank config has no [acoustic] section", args.tank)
    in_range(args.duration, "--duration", 1e-3, 1e7, "s")
    in_range(args.process_noise, "--process-noise", 1e-12, 1e3, "")
    if args.calibration is not None:
        from ..calibration.file import load_calibration

        load_calibration(args.calibration)          # checked before any device is opened
    # the receiver's plane inside the tank (inf, nan or 1e300 failed later: a traceback)
    in_range(args.depth, "--depth", 0.0, float(tank.tank.size_m[2]), "m")
    check_start_near(args, tank)
    check_fake_inputs(args)
    failsafe_options(args)
    key = signing_key(args)
    if args.web is not None:
        from ..ops.webview import parse_web_address

        parse_web_address(args.web, args.web_remote)
    if args.mavlink:
        from ..drivers.mavlink_link import check_commanding

        check_commanding(args.mavlink, key, args.allow_unsigned,
                         " (localize sends a neutral hold when localization is lost)")
    geodetic(args, tank)
    return tank, use_em, use_ac, key


def check_fake_inputs(args) -> None:
    """--fake-sdr / --fake-mic play a dataset: its files are inputs of the run, which --out
    may not replace (`--fake-sdr ds --out ds/em.sigmf-data` replaced the recording it played:
    the whole file is read before the run, so nothing stopped it, issue 32). A --record into
    the dataset's own folder is refused by record_directory (a recording is there)."""
    from ..commandline import dataset_files, same_file
    from ..dataset import load_dataset

    out = getattr(args, "out", None)
    if out is None or str(out) == "-":
        return
    for flag, folder in (("--fake-sdr", args.fake_sdr), ("--fake-mic", args.fake_mic)):
        if folder is None:
            continue
        files = [Path(f) for f in dataset_files(load_dataset(folder)) if f is not None]
        hit = next((f for f in files if same_file(Path(out), f)), None)
        if hit is not None:
            raise HippolocError(f"--out: would overwrite {hit.name}, a file of the {flag} dataset this run plays", out)


def _localize_live(args) -> int:
    """EM from an RTL-SDR and/or TDOAs from a microphone (or fakes playing a dataset's I/Q and
    audio), through replay's pipeline; estimates to CSV and MAVLink as they come."""
    import time

    from ..localization.live import (default_plane_depth, ekf_origin_of, localize_live, open_view, sigterm_as_interrupt,
                       sinks_with_view)
    from ..localization.live_inputs import LiveAudioRecording, LiveIQRecording, mic_source, sdr_source

    tank, use_em, use_ac, key = live_preflight(args)
    args.record = record_directory(args.record)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    origin = time.monotonic()          # t = 0 of every source's time stamps
    wall0 = time.time()
    iq = audio = None
    if use_em:
        iq = LiveIQRecording(sdr_source(tank, origin, log, args.fake_sdr), stop_after_s=args.duration)
    if use_ac:
        audio = LiveAudioRecording(mic_source(tank, origin, log, args.fake_mic), stop_after_s=args.duration)
    plane = args.depth if args.depth is not None else default_plane_depth(tank, with_em=use_em)
    # the autopilot first: if it is not there, nothing has been recorded or written
    sinks = sinks_with_view(open_view(args.web, tank, None, args.web_remote, log),
                            args.out, args.mavlink, lambda t: wall0 + t, plane, signing_key=key, log=log,
                            wait_autopilot_s=args.wait, geodetic=geodetic(args, tank),
                            ekf_origin=ekf_origin_of(tank), **failsafe_options(args))
    view = sinks.view
    made_dirs = _missing_dirs(args.record)
    recorders = start_recorders(args.record, args.tank, tank, iq, audio, plane,
                                lambda: sinks.close(complete=False))
    complete = False
    try:
        with sigterm_as_interrupt():
            localize_live(tank, iq, audio, args.calibration, plane, args.method, on_estimate=sinks,
                          start_near=args.start_near, q_m2_per_s=args.process_noise,
                          process=process_model(args),
                          on_measurement=view.measurement if view is not None else None)
        complete = True
    except KeyboardInterrupt:
        log("stopped")
        complete = True
    finally:
        for rec in (iq, audio):
            if rec is not None:
                rec.source.stop()
        sinks.close(complete)
        for r in recorders:
            r.close()
        if not complete and not any(rec is not None and rec.source.stats.blocks for rec in (iq, audio)):
            discard_empty_recording(args.record, made_dirs)
        if iq is not None and iq.source.stats.blocks:
            st = iq.source.stats
            log(f"RTL-SDR: {st.blocks} blocks, {st.dropped_blocks} dropped, {st.reconnects} reconnects")
        if audio is not None and audio.source.stats.blocks:
            st = audio.source.stats
            log(f"audio: {st.blocks} blocks, {st.overflows} overflows, "
                f"{st.lost_frames / audio.sample_rate_hz:.3f} s lost (filled with silence)")
    return 0


def localize_parser() -> argparse.ArgumentParser:
    """A parser of `hippoloc localize ...` alone, as the command line reads it (install-service
    checks the options it writes into a unit with it)."""
    from ..commandline import single_command_parser

    return single_command_parser(add_localize_parser)
