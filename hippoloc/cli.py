"""The ``hippoloc`` command."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .errors import HippolocError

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
                 "--fake-mic datasets/acoustic-reverb-water --start-near 1.2 0.9 --depth 0.5 --record rec"),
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
                "--controllers pi,random,lawnmower,greedy --out campaign --plot fig4.7.png"),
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


class _OneLineParser(argparse.ArgumentParser):
    """Command-line mistakes in one line, like every other error (argparse prints its usage
    first; --help still shows it)."""

    def error(self, message):
        self.exit(2, f"hippoloc: error: {self.prog}: {message} (see {self.prog} --help)\n")


def _link_options(p, allow_help: str = "allow commanding over a network link without signing",
                  wait_for: str = "the autopilot") -> None:
    """--signing-key, --allow-unsigned and --wait of the commands that command a vehicle."""
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file (32 bytes, mode 600)")
    p.add_argument("--allow-unsigned", action="store_true", help=allow_help)
    p.add_argument("--wait", type=float, default=10.0, help=f"seconds to wait for {wait_for} (default 10)")


RECOMMENDED_BURST_S = 0.03      # docs/acoustic.md: the wide-band burst, 30 ms in a 75 ms slot
RECOMMENDED_BURST_SEED = 7      # hippoloc/examples/tank.toml's burst_seed


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = _OneLineParser(
        prog="hippoloc", formatter_class=fmt,
        description="Localization toolkit for micro underwater vehicles: simulate, replay and "
                    "bound EM (RSS) localization in a tank.",
        epilog="quickstart:\n  hippoloc replay datasets/em-rectangle-inside --plot replay.png\n\n"
               "Run 'hippoloc COMMAND --help' for each command. Formats: docs/.")
    p.add_argument("--version", action="version", version=f"hippoloc {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser("simulate", help="write a simulated dataset",
                         description="Write a simulated dataset (recording, ground truth, depth, "
                                     "manifest) into a new directory.",
                         epilog=EXAMPLES["simulate"], formatter_class=fmt)
    simsub = sim.add_subparsers(dest="sensor", required=True, metavar="SENSOR")
    em = simsub.add_parser("em", help="EM beacons: RSS turned into RTL-SDR cu8 I/Q (SigMF)",
                           description="Simulate EM beacons received by an RTL-SDR: RSS from the "
                                       "URSM with range-dependent noise, as 8-bit I/Q bursts.",
                           epilog=EXAMPLES["simulate"], formatter_class=fmt)
    from .em.simulate import SCENARIOS, EMSimSettings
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

    from .acoustic.simulate import SCENARIOS as AC_SCENARIOS, AcousticSimSettings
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

    bu = sub.add_parser("burst", help="autocorrelation width and sidelobes of the burst designs",
                        description="Report the autocorrelation main-lobe width (as time and as path "
                                    "length), peak sidelobe and bandwidth of each burst design, the "
                                    "figures that decide whether a surface echo can be told from the "
                                    "direct path (docs/acoustic.md).",
                        epilog=EXAMPLES["burst"], formatter_class=fmt)
    bu.add_argument("--design", choices=("thesis", "wideband"), help="one design (default: both)")
    bu.add_argument("--fs", type=float, default=117e3, help="sample rate in Hz (default 117000)")
    # the defaults are the recommended design (docs/acoustic.md, the example tank): wide-band,
    # 30 ms in a 75 ms slot, seed 7
    bu.add_argument("--duration", type=float, default=RECOMMENDED_BURST_S,
                    help=f"burst length in s (default {RECOMMENDED_BURST_S:g}, the recommended design's)")
    bu.add_argument("--seed", type=int, default=RECOMMENDED_BURST_SEED,
                    help=f"burst seed (default {RECOMMENDED_BURST_SEED}, the example tank's)")
    bu.add_argument("--sound-speed", type=float, default=1482.0, help="m/s, for the path length (default 1482)")
    bu.add_argument("--write", metavar="WAV", help="write the burst (one --design, default wideband) as a "
                         "32-bit float WAV for programming beacons; give it back as "
                         "acoustic.schedule.burst_file")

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
                    help="acoustic without audio.first_beacon: roughly where the receiver starts (m), "
                         "to tell which beacon sends first when the layout is symmetric")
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

    cr = sub.add_parser("crlb", help="map the Cramer-Rao bound of EM localization over the tank",
                        description="Cramer-Rao lower bound of one RSS reading (eq. 3.21) over "
                                    "the horizontal plane of the tank, like thesis Fig. 3.8.",
                        epilog=EXAMPLES["crlb"], formatter_class=fmt)
    cr.add_argument("tank", type=Path, help="tank config (TOML)")
    cr.add_argument("--calibration", type=Path, help="calibration file (default: the config prior)")
    cr.add_argument("--depth", type=float, help="plane depth in m (default: mean beacon depth)")
    cr.add_argument("--resolution", type=float, default=0.05, help="grid step in m (default 0.05)")
    cr.add_argument("--plot", type=Path, help="map figure to write")
    cr.add_argument("--sensor", choices=("em", "acoustic"), default="em",
                    help="em: one RSS reading; acoustic: one schedule cycle of TDOAs (default em)")
    cr.add_argument("--tdoa-sigma-us", type=float, default=2.0,
                    help="acoustic: TDOA noise in microseconds (default 2)")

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
                    help="acoustic without a known first beacon: roughly where the receiver starts (m), "
                         "to tell which beacon sends first when the layout is symmetric (a rectangle)")
    lo.add_argument("--depth", type=float, metavar="M",
                    help="--live: the receiver's depth for 2-D estimation (default: the beacons' mean depth)")
    lo.add_argument("--duration", type=float, help="--live: stop after this many seconds")
    lo.add_argument("--record", type=Path, metavar="DIR",
                    help="--live: record into DIR while localizing, as a dataset (I/Q as SigMF, audio "
                         "as WAV; readable up to the last flush after a crash); {start} in DIR "
                         "becomes the UTC start time (a new directory at every start)")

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
    _link_options(su, "set parameters over an unsigned link that is not loopback")
    cm = sub.add_parser("command", help="run a scripted mission (arm, waypoints, hold, surface)",
                        description="Run a mission file (docs/mission.md) over MAVLink: arm, go "
                                    "through waypoints, hold, surface. Progress comes from the "
                                    "autopilot's LOCAL_POSITION_NED. Whatever ends it, the vehicle "
                                    "is left neutral, then disarmed if the mission says so.",
                        epilog=EXAMPLES["command"], formatter_class=fmt)
    cm.add_argument("mission", type=Path, help="mission file (TOML)")
    cm.add_argument("--mavlink", metavar="URL", help="the autopilot (pymavlink URL); required unless --dry-run")
    _link_options(cm)
    cm.add_argument("--dry-run", action="store_true", help="check the mission and list its steps")

    def loop_options(sp):
        sp.add_argument("--vehicle", type=Path, help="vehicle file (TOML, docs/vehicle.md; default: "
                                                     "the bundled HippoCampus)")
        sp.add_argument("--seed", type=int, default=0, help="seed of the position noise (default 0)")
        sp.add_argument("--mavlink", metavar="URL", help="command a vehicle over MAVLink (follow; "
                                                         "docs/control.md says what each autopilot gets)")
        sp.add_argument("--out", type=Path, help="time series CSV (state, what the controller saw, inputs)")
        sp.add_argument("--plot", type=Path, help="figure (PNG/PDF/SVG)")
        sp.add_argument("--summary-json", type=Path, help="the summary as JSON (docs/control.md)")
        _link_options(sp)

    tr = sub.add_parser("track", help="track a trajectory with the geometric controller (simulated)",
                        description="Geometric tracking on SO(3) (thesis 2.3) with flatness "
                                    "feed-forward, on the in-process 6-DOF simulator: the circle of "
                                    "eq. 2.25, a figure eight, or a trajectory CSV (t,x,y,z[,roll]).",
                        epilog=EXAMPLES["track"], formatter_class=fmt)
    tr.add_argument("trajectory", help="circle, figure8, or a CSV file")
    tr.add_argument("--localization", default="ideal", metavar="ideal|noise:SIGMA",
                    help="the controller's position: the true one, or 10 Hz fixes with SIGMA m noise")
    tr.add_argument("--radius", type=float, default=0.8, help="circle radius (m; default 0.8, fits the example tank)")
    tr.add_argument("--revolutions", type=float, default=2.0, help="circle revolutions (default 2)")
    tr.add_argument("--tank", type=Path, help="with --mavlink: the tank (box, beacons; default the example tank)")
    loop_options(tr)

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
    fo.add_argument("--tank", type=Path, help="with --localization: the tank config (default: the path's domain)")

    ex = sub.add_parser("explore", help="explore a field with a fleet: one run, or a Monte Carlo campaign",
                        description="PI-GMRF field exploration (thesis chapter 4, docs/explore.md) on "
                                    "the in-process fleet, against the random-walk, lawnmower and "
                                    "greedy baselines.", epilog=EXAMPLES["explore"], formatter_class=fmt)
    exsub = ex.add_subparsers(dest="explore_command", required=True, metavar="run|campaign")
    er = exsub.add_parser("run", help="one run of a scenario", epilog=EXAMPLES["explore"], formatter_class=fmt)
    er.add_argument("scenario", type=Path, help="scenario file (TOML)")
    er.add_argument("--controller", default="pi", help="pi (default), random, lawnmower or greedy")
    er.add_argument("--seed", type=int, default=0)
    er.add_argument("--plot", type=Path, help="figure: the truth with the paths, total variance over time")
    er.add_argument("--summary-json", type=Path)
    er.add_argument("--mavlink", metavar="URL1,URL2,...", help="the fleet over MAVLink, one link per vehicle "
                                                                "(field samples as NAMED_VALUE_FLOAT, docs/explore.md)")
    er.add_argument("--duration", type=float, help="with --mavlink: seconds (default: the scenario's)")
    _link_options(er, wait_for="each autopilot")
    ec = exsub.add_parser("campaign", help="many seeded runs per controller, on Dask",
                          epilog=EXAMPLES["explore"], formatter_class=fmt)
    ec.add_argument("scenario", type=Path, help="scenario file (TOML)")
    ec.add_argument("--runs", type=int, default=100, help="seeds 0..runs-1 per controller (default 100)")
    ec.add_argument("--controllers", default="pi,random,lawnmower,greedy")
    ec.add_argument("--out", type=Path, required=True, help="folder for runs.jsonl (resumable) and summary.json")
    ec.add_argument("--dask", metavar="ADDRESS", help="an existing Dask scheduler (default: a LocalCluster)")
    ec.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core)")
    ec.add_argument("--serial", action="store_true", help="no Dask: one run after another in this process")
    ec.add_argument("--summary-json", type=Path)
    ec.add_argument("--plot", type=Path, help="median and IQR of the total variance over time (Fig. 4.7)")
    ec.add_argument("--progress", action="store_true", default=None, help="show a progress bar")

    rs = sub.add_parser("rss", help="RSS per reading and beacon, with why each is valid or not",
                        description="Read a dataset's I/Q as replay does and write one row per "
                                    "reading and beacon: t_s, beacon, rss_db, snr_db, offset_hz, "
                                    "valid, reason (ok, low snr, wide, two tones, unstable, "
                                    "clipped; docs/em-signal-chain.md).",
                        epilog=EXAMPLES["rss"], formatter_class=fmt)
    rs.add_argument("dataset", type=Path, help="dataset directory with [iq]")
    rs.add_argument("--out", type=Path, required=True, help="CSV to write")
    sp = sub.add_parser("spectrum", help="waterfall and mean spectrum of the band, beacons marked",
                        description="The band over time (one row per reading) and its mean, with "
                                    "each beacon's search window shaded and channel marked.",
                        epilog=EXAMPLES["spectrum"], formatter_class=fmt)
    sp.add_argument("dataset", type=Path, help="dataset directory with [iq]")
    sp.add_argument("--plot", type=Path, required=True, help="figure to write (.png, .pdf, .svg)")
    sp.add_argument("--fft-size", type=int, default=1024, help="bins across the band (default 1024)")
    ck = sub.add_parser("check", help="validate a tank config or a dataset",
                        description="Load and validate a tank config (TOML) or a dataset "
                                    "directory and print what it holds.",
                        epilog=EXAMPLES["check"], formatter_class=fmt)
    ck.add_argument("path", type=Path, help="tank config file or dataset directory")
    sv = sub.add_parser("install-service", help="a systemd unit running `localize --live` at boot",
                        description="Write a systemd unit that runs `hippoloc localize --live` at "
                                    "boot with these options, restarts it on failure and keeps "
                                    "every recording (docs/raspberry-pi.md). Options after -- go "
                                    "to localize as they are.",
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
    sv.add_argument("--name", default="hippoloc-localize", help="unit name (default hippoloc-localize)")
    sv.add_argument("--unit-dir", type=Path, default=Path("/etc/systemd/system"))
    sv.add_argument("--dry-run", action="store_true", help="print the unit, write nothing")
    sv.add_argument("localize_options", nargs=argparse.REMAINDER,
                    help="-- then further `localize` options (e.g. -- --em --max-sigma 0.3)")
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
    dr.add_argument("--gantry", metavar="CAN_CHANNEL", help="the gantry's CAN channel to check")
    dr.add_argument("--record", type=Path, metavar="DIR", help="where recordings go (free disk)")
    dr.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the autopilot (default 5)")
    dr.add_argument("--cpu-seconds", type=float, default=1.0,
                    help="seconds of signal the CPU check processes (default 1)")
    return p


def main(argv: list[str] | None = None) -> int:
    from .localization.live import sigterm_as_interrupt

    args = _parser().parse_args(argv)
    try:
        # SIGTERM (a service manager, `kill`) takes Ctrl-C's way out: outputs finished or
        # removed, the vehicle left neutral
        with sigterm_as_interrupt():
            return {"simulate": _simulate, "replay": _replay, "crlb": _crlb, "check": _check,
                    "rss": _rss, "spectrum": _spectrum, "autopilot": _autopilot,
                    "calibrate": _calibrate, "burst": _burst, "localize": _localize,
                    "vehicle-sim": _vehicle_sim, "command": _command, "track": _track,
                    "follow": _follow, "explore": _explore, "doctor": _doctor,
                    "install-service": _install_service}[args.command](args)
    except HippolocError as exc:
        print(f"hippoloc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hippoloc: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        # what the system refused wherever it was not caught nearer: a full disk (ENOSPC), a
        # permission, a directory where a file belongs, a name too long
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"hippoloc: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print("hippoloc: error: out of memory (a request far larger than this machine holds)",
              file=sys.stderr)
        return 2


def _in_range(value, flag: str, lo: float, hi: float, unit: str) -> None:
    """A number from the command line: finite and within [lo, hi], else one line (None passes)."""
    if value is None:
        return
    if not np.isfinite(value) or not lo <= value <= hi:
        u = f" {unit}" if unit else ""
        raise HippolocError(f"{flag} must be a finite number from {lo:g} to {hi:g}{u}, got {value}")


def _check_seed(args) -> None:
    if args.seed < 0:
        raise HippolocError(f"--seed must be >= 0, got {args.seed}")


def _track(args) -> int:
    from .control.commands import run_track

    _in_range(args.radius, "--radius", 1e-2, 100.0, "m")
    _in_range(args.revolutions, "--revolutions", 1e-3, 1000.0, "")
    _check_seed(args)
    args.signing_key_bytes = _signing_key(args) if args.mavlink else None
    return run_track(args, log=lambda m: print(m, file=sys.stderr) if args.mavlink else print(m))


def _follow(args) -> int:
    from .control.commands import run_follow

    _check_seed(args)
    args.signing_key_bytes = _signing_key(args) if args.mavlink else None
    return run_follow(args, log=lambda m: print(m, file=sys.stderr) if args.mavlink else print(m))


def _explore(args) -> int:
    from .explore.commands import run_campaign_command, run_explore

    if args.explore_command == "run":
        _check_seed(args)
        if args.duration is not None and not 0 < args.duration < np.inf:
            raise HippolocError(f"--duration must be finite and > 0, got {args.duration}")
        args.signing_key_bytes = _signing_key(args) if args.mavlink else None
        return run_explore(args, log=(lambda m: print(m, file=sys.stderr)) if args.mavlink else print)
    if args.workers is not None and args.workers < 1:
        raise HippolocError(f"--workers must be >= 1, got {args.workers}")
    return run_campaign_command(args)


def _simulate(args) -> int:
    from .em.simulate import EMSimSettings, simulate_em
    from .progress import Progress

    if args.sensor == "acoustic":
        from .acoustic.simulate import AcousticSimSettings, simulate_acoustic

        _check_seed(args)
        _in_range(args.fs, "--fs", 8e3, 1e6, "Hz")
        _in_range(args.duration, "--duration", 1e-3, 3600, "s")
        _in_range(args.snr_db, "--snr-db", -40.0, 100.0, "dB")
        _in_range(args.drift_ppm, "--drift-ppm", -1000.0, 1000.0, "ppm")
        settings = AcousticSimSettings(scenario=args.scenario, seed=args.seed, medium=args.medium,
                                       reverb=args.reverb, burst=args.burst, sample_rate_hz=args.fs,
                                       snr_db=args.snr_db, drift_ppm=args.drift_ppm,
                                       duration_s=args.duration)
        bar = Progress("simulate")
        out = simulate_acoustic(args.dir, settings, args.tank, progress=bar)
        bar.close()
        print(f"wrote {out} (acoustic, {args.medium}, scenario {args.scenario}, seed {args.seed})")
        return 0

    _check_seed(args)
    # ranges a tank, a dongle and a beacon can have (docs/dataset-format.md: simulate)
    for value, flag, lo, hi, unit in ((args.rate_hz, "--rate-hz", 0.1, 100.0, "Hz"),
                                      (args.burst_samples, "--burst-samples", 256, 2 ** 20, "samples"),
                                      (args.ppm, "--ppm", -500.0, 500.0, "ppm"),
                                      (args.noise_dbfs, "--noise-dbfs", -150.0, 0.0, "dBFS"),
                                      (args.wall_bias_db, "--wall-bias-db", -30.0, 30.0, "dB"),
                                      (args.reflection_fraction, "--reflection-fraction", 0.0, 1.0, ""),
                                      (args.reflection_bias_db, "--reflection-bias-db", -30.0, 30.0, "dB")):
        _in_range(value, flag, lo, hi, unit)
    settings = EMSimSettings(scenario=args.scenario, seed=args.seed, reading_rate_hz=args.rate_hz,
                             burst_samples=args.burst_samples, ppm_error=args.ppm,
                             noise_dbfs=args.noise_dbfs, wall_bias_db=args.wall_bias_db,
                             reflection_fraction=args.reflection_fraction,
                             reflection_bias_db=args.reflection_bias_db,
                             true_model_path=str(args.true_model) if args.true_model else None)
    bar = Progress("simulate")
    out = simulate_em(args.dir, settings, args.tank, progress=bar)
    bar.close()
    print(f"wrote {out} (scenario {args.scenario}, seed {args.seed})")
    return 0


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


def _counted(counts: dict) -> str:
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
                     f"({_counted(summary['em_flagged'])})")
    elif summary.get("rejected_missing"):
        parts.append(f"{summary['rejected_missing']} beacon readings missing in the RSS file")
    if summary.get("rejected_gated"):
        parts.append(f"{summary['rejected_gated']} rejected by the filter's innovation gate (they disagree "
                     "with the estimate: a calibration or tank config that does not fit the recording)")
    if summary.get("clipped_readings"):
        parts.append(f"{summary['clipped_readings']} readings clipped")
    return "; ".join(parts) if parts else "the readings were incomplete"


def _fmt(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _replay(args) -> int:
    from .atomic import write_json_atomic
    from .csvio import estimate_rows, tank_frame, write_estimates
    from .dataset import load_dataset
    from .progress import Progress
    from .localization.replay import replay, summarize

    _in_range(args.particles, "--particles", 1, 1_000_000, "")      # 1e6: ~50 MB of state
    _in_range(args.process_noise, "--process-noise", 1e-12, 1e3, "")
    ds = load_dataset(args.dataset)
    _check_outputs(ds, (args.out, "--out"), (args.plot, "--plot"), (args.summary_json, "--summary-json"))
    truth = ds.truth()
    bar = Progress(f"replay {ds.name}", args.progress)
    from .acoustic.tdoa import TdoaSettings

    tdoa = TdoaSettings(mode=args.tdoa_mode, phat=args.phat, direct_path=not args.no_direct_path)
    process = _process_model(args, audio=ds.audio is not None)
    if args.smooth:
        from .localization.replay import check_smoothable

        check_smoothable(process)
    result = replay(ds, args.method, args.dims, args.calibration, args.process_noise,
                    args.particles, args.seed, progress=bar, tdoa_settings=tdoa,
                    surface_echo=args.surface_echo, start_near=args.start_near, process=process)
    bar.close()
    filtered = summarize(result, truth)
    if args.smooth:
        from .localization.replay import smoothed

        result = smoothed(result)
    summary = {"dataset": ds.name, "method": args.method, "process_model": process.replace("_", "-"),
               "smoothed": bool(args.smooth), **summarize(result, truth)}
    if args.smooth and "rmse_m" in filtered:
        summary["filter_rmse_m"] = filtered["rmse_m"]
    from .acoustic.bursts import BURST_MATCH_MIN

    warnings = []
    if summary.get("burst_match", np.inf) < BURST_MATCH_MIN:
        warnings.append(f"{ds.audio.path}: the configured burst does not stand out of the recording "
                        f"(burst_match {summary['burst_match']:.2f} < {BURST_MATCH_MIN}): the beacons "
                        "probably send another one; give it as acoustic.schedule.burst_file, or use "
                        "--tdoa-mode xcorr")
    if result.estimates and summary["readings"] and not summary["readings_used"]:
        # estimates that no reading moved are the start guess: figures of nothing
        raise HippolocError(f"none of the {summary['readings']} readings was used "
                            f"({rejection_reasons(summary)}); nothing written", ds.manifest_path)
    # no estimates with outputs asked for is an error (below), one line: no warning before it
    fails = not result.estimates and (args.out or args.plot)
    if summary["readings"] and summary["readings_used_fraction"] < READINGS_USED_MIN and not fails:
        warnings.append(f"only {summary['readings_used']} of {summary['readings']} readings used "
                        f"({100 * summary['readings_used_fraction']:.0f} %): {rejection_reasons(summary)}")
    drift = drift_bound_note(summary)
    if drift:
        warnings.append(f"{ds.audio.path}: {drift}")
    if summary.get("estimates_without_truth"):
        n = summary["estimates_without_truth"]
        warnings.append(f"{ds.truth_path}: the ground truth does not cover {n} estimate(s) "
                        + ("(none at all: no error figures)" if "rmse_m" not in summary else
                           "(left out of the error figures)"))
    for w in warnings:
        print(f"hippoloc: warning: {w}", file=sys.stderr)
    if warnings and args.strict:
        raise HippolocError(f"--strict: {len(warnings)} warning(s), nothing written")
    if result.estimates:
        t, x, P = result.arrays()
        p3, P3 = tank_frame(x, P, ds.plane_depth_m)
        if args.out:
            write_estimates(args.out, estimate_rows(t, p3, P3))
        if args.plot:
            from .plots import plot_replay

            beacons = ds.tank.em.positions if result.rss_model is not None else result.tdoa_model.beacons_m
            plot_replay(args.plot, ds.tank.tank.size_m, beacons, t, p3, truth,
                        f"{ds.name}, {args.method.upper()}"
                        + (f", RMSE {summary['rmse_m'] * 100:.1f} cm" if "rmse_m" in summary else ""))
    elif args.out or args.plot:
        if ds.iq or ds.rss_path:
            why = _counted(summary["em_flagged"]) if summary.get("em_flagged") else "below the SNR threshold or missing"
            raise HippolocError(f"no estimates: no reading had enough valid beacons (beacon readings "
                                f"flagged: {why})", ds.iq.path if ds.iq else ds.rss_path)
        raise HippolocError("no estimates: no TDOA passed the quality and consistency checks",
                            ds.audio.path)
    if args.summary_json:
        write_json_atomic(args.summary_json, summary)
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        print(f"{k:<{width}}  {_fmt(v)}")
    return 0


def _sweep(args) -> int:
    from .calibration.file import load_calibration
    from .calibration.sweep import SimulatedRfReceiver, load_sweep_plan, run_sweep
    from .drivers.can_gantry import CanGantry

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

        from .drivers.simulated_gantry import SimulatedGantry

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


def _calibrate(args) -> int:
    if args.sweep:
        return _sweep(args)
    if args.dataset is None:
        raise HippolocError("calibrate needs a DATASET (or --sweep GRID.toml)")
    from .atomic import write_json_atomic
    from .calibration.file import write_calibration
    from .calibration.run import calibrate, z_scores
    from .dataset import load_dataset
    from .progress import Progress

    ds = load_dataset(args.dataset)
    # every output checked before any work: none may be a directory or a file of the dataset,
    # and a figure must have a format matplotlib writes (else the calibration would already be
    # written when the figure fails)
    _check_outputs(ds, (args.out, "--out"), (args.plot, "--plot"), (args.summary_json, "--summary-json"))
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

        from .calibration.file import RangeCalibration
        from .calibration.run import calibrate_sound_speed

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
        from .plots import plot_calibration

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


def _burst(args) -> int:
    from .acoustic.bursts import DESIGNS, autocorrelation_stats, make_burst

    if not (np.isfinite(args.fs) and np.isfinite(args.duration)) or args.fs <= 0 or args.duration <= 0:
        raise HippolocError("--fs and --duration must be finite and > 0")
    if args.fs > 10e6 or args.duration > 10:
        raise HippolocError("--fs above 10 MHz or --duration above 10 s is no beacon burst")
    if args.write:
        from pathlib import Path

        from .acoustic.bursts import write_burst_file

        out = Path(args.write)
        if out.is_dir():
            raise HippolocError("--write: is a directory, give a file name", out)
        if out.suffix.lower() != ".wav":
            raise HippolocError("--write: the burst is written as WAV; give a name ending in .wav", out)
        design = args.design or "wideband"
        write_burst_file(out, make_burst(design, args.fs, args.duration, args.seed), args.fs)
        print(f"wrote {out}: {design} burst, {args.duration * 1e3:g} ms at {args.fs:g} Hz, seed {args.seed}")
        return 0
    print(f"bursts of {args.duration * 1e3:g} ms at {args.fs / 1e3:g} kHz (path lengths at {args.sound_speed:g} m/s)")
    print(f"{'design':<9} {'main lobe':>10} {'as path':>9} {'sidelobe':>9} {'RMS bandwidth':>14}")
    for d in ([args.design] if args.design else DESIGNS):
        st = autocorrelation_stats(make_burst(d, args.fs, args.duration, args.seed), args.fs)
        print(f"{d:<9} {st.mainlobe_s * 1e3:8.3f} ms {st.mainlobe_s * args.sound_speed:7.3f} m "
              f"{st.sidelobe_db:6.1f} dB {st.bandwidth_hz / 1e3:11.2f} kHz")
    return 0


def _process_model(args, audio: bool = False) -> str:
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


def _localize(args) -> int:
    from .dataset import load_dataset
    from .localization.live import localize_dataset

    _in_range(args.wait, "--wait", 1e-3, 600, "s")
    if args.live:
        return _localize_live(args)
    _in_range(args.speed, "--speed", 1e-3, 1e4, "")
    _in_range(args.process_noise, "--process-noise", 1e-12, 1e3, "")
    key = _signing_key(args)
    ds = load_dataset(args.source)
    geodetic = _geodetic(args, ds.tank)
    localize_dataset(ds, args.realtime, args.speed, args.mavlink, args.out, args.method,
                     wait_autopilot_s=args.wait, signing_key=key,
                     geodetic=geodetic, q_m2_per_s=args.process_noise, start_near=args.start_near,
                     process=_process_model(args), web=args.web, web_remote=args.web_remote,
                     **_failsafe_options(args))
    return 0


def _failsafe_options(args) -> dict:
    _in_range(args.lost_after, "--lost-after", 1e-3, 3600.0, "s")
    _in_range(args.max_sigma, "--max-sigma", 1e-4, 100.0, "m")
    return {"lost_after_s": args.lost_after, "max_sigma_m": args.max_sigma,
            "disarm_on_exit": args.disarm_on_exit, "allow_unsigned_commands": args.allow_unsigned}


def _signing_key(args) -> bytes | None:
    if not args.signing_key:
        return None
    from .drivers.mavlink_link import load_signing_key

    return load_signing_key(args.signing_key)


def _geodetic(args, tank):
    if args.position_message != "gps":
        return None
    if tank.geodetic is None:
        raise HippolocError("--position-message gps needs a [geodetic] origin in the tank config "
                            "(docs/tank-config.md)", tank.path)
    return tank.geodetic


def _localize_live(args) -> int:
    """EM from an RTL-SDR and/or TDOAs from a microphone (or fakes playing a dataset's I/Q and
    audio), through replay's pipeline; estimates to CSV and MAVLink as they come."""
    import time

    from .config import load_tank_config
    from .localization.live import (default_plane_depth, ekf_origin_of, localize_live, open_view, sigterm_as_interrupt,
                       sinks_with_view)
    from .localization.live_inputs import LiveAudioRecording, LiveIQRecording, mic_source, sdr_source
    from .recording.manifest import write_live_manifest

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
    _in_range(args.duration, "--duration", 1e-3, 1e7, "s")
    _in_range(args.process_noise, "--process-noise", 1e-12, 1e3, "")
    if args.calibration is not None:
        from .calibration.file import load_calibration

        load_calibration(args.calibration)          # checked before any device is opened
    if args.record is not None and "{start}" in str(args.record):
        # a service restarted after a failure records into a new directory each time
        args.record = Path(str(args.record).replace(
            "{start}", time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())))
    if args.record is not None and any((args.record / name).exists()
                                       for name in ("dataset.toml", "em.sigmf-data", "audio.wav")):
        raise HippolocError("a recording is already there; choose another --record directory", args.record)
    key = _signing_key(args)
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
                            wait_autopilot_s=args.wait, geodetic=_geodetic(args, tank),
                            ekf_origin=ekf_origin_of(tank), **_failsafe_options(args))
    view = sinks.view
    recorders = []
    if args.record is not None:
        from .recording.sigmf import SigmfRecorder
        from .recording.wav import WavRecorder

        try:
            args.record.mkdir(parents=True, exist_ok=True)
            if iq is not None:
                iq.recorder = SigmfRecorder(args.record / "em", tank.em.receiver.sample_rate_hz)
                recorders.append(iq.recorder)
            if audio is not None:
                audio.recorder = WavRecorder(args.record / "audio.wav", int(audio.sample_rate_hz))
                recorders.append(audio.recorder)
            write_live_manifest(args.record, args.tank, tank, iq is not None, audio and audio.sample_rate_hz, plane)
            if iq is not None and audio is not None:
                def with_audio_start(_t0: float) -> None:
                    # replay puts I/Q time 0 at its first sample; the audio started elsewhere on
                    # the shared clock (earlier: the acoustic chain reads first). Written as soon
                    # as both are known, so that a crash leaves it in the manifest.
                    t_iq, t_audio = iq.first_t0_s, audio.source.t0_s
                    if t_iq is not None and t_audio is not None:
                        write_live_manifest(args.record, args.tank, tank, True, audio.sample_rate_hz, plane,
                                            audio_start_s=t_audio - t_iq)

                iq.on_first_block = audio.on_first_block = with_audio_start
        except OSError as exc:
            sinks.close(complete=False)
            raise HippolocError(f"cannot record there: {exc.strerror or exc}", args.record) from None
    complete = False
    try:
        with sigterm_as_interrupt():
            localize_live(tank, iq, audio, args.calibration, plane, args.method, on_estimate=sinks,
                          start_near=args.start_near, q_m2_per_s=args.process_noise,
                          process=_process_model(args),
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
        if iq is not None and iq.source.stats.blocks:
            st = iq.source.stats
            log(f"RTL-SDR: {st.blocks} blocks, {st.dropped_blocks} dropped, {st.reconnects} reconnects")
        if audio is not None and audio.source.stats.blocks:
            st = audio.source.stats
            log(f"audio: {st.blocks} blocks, {st.overflows} overflows, "
                f"{st.lost_frames / audio.sample_rate_hz:.3f} s lost (filled with silence)")
    return 0


def _command(args) -> int:
    from .control.mission import MissionRunner, load_mission

    mission = load_mission(args.mission)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if args.dry_run:
        for k, step in enumerate(mission.steps):
            print(f"step {k + 1}/{len(mission.steps)}: {step.describe()}")
        return 0
    if not args.mavlink:
        raise HippolocError("--mavlink URL is required (or --dry-run)")
    key = _signing_key(args)
    from .drivers.mavlink_link import MavlinkLink, check_commanding

    check_commanding(args.mavlink, key, args.allow_unsigned)   # before the link opens
    from .localization.live import sigterm_as_interrupt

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


def _autopilot(args) -> int:
    from .ops.autopilot_setup import setup
    from .drivers.mavlink_link import MavlinkLink, check_commanding

    _in_range(args.wait, "--wait", 1e-3, 600, "s")
    key = _signing_key(args)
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


def _vehicle_sim(args) -> int:
    import time

    from .drivers.mavlink_vehicle_sim import VehicleSim

    _check_seed(args)
    key = _signing_key(args)
    sample_field, noise = None, (0.3, 0.05)
    if args.field is not None:
        from .explore.scenario import load_scenario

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


def _crlb(args) -> int:
    from .calibration.file import load_calibration
    from .config import load_tank_config
    from .em.model import RssModel
    from .estimation.crlb import crlb_map

    tank = load_tank_config(args.tank)
    _in_range(args.resolution, "--resolution", 1e-3, 10.0, "m")
    _in_range(args.tdoa_sigma_us, "--tdoa-sigma-us", 1e-3, 1e4, "us")    # 0 would bound at 0 cm
    _in_range(args.depth, "--depth", 0.0, float(tank.tank.size_m[2]), "m (the tank's depth)")
    cells = np.prod(np.ceil(np.asarray(tank.tank.size_m[:2]) / args.resolution) + 1)
    if cells > 4e6:
        raise HippolocError(f"--resolution {args.resolution} m makes {cells:.3g} grid points over the "
                            "tank; give 1 mm or more per 2 m of tank")
    cal = load_calibration(args.calibration) if args.calibration else None
    if args.sensor == "acoustic":
        from .acoustic.model import TdoaModel
        from .acoustic.simulate import sound_speed_for
        from .estimation.crlb import root_trace

        if tank.acoustic is None:
            raise HippolocError("no [acoustic] section to map the TDOA bound for", args.tank)
        ids = [b.id for b in tank.acoustic.beacons]
        beacons = np.array([b.position_m for b in tank.acoustic.beacons])
        z = args.depth if args.depth is not None else float(beacons[:, 2].mean()) + 0.2
        c = cal.sound_speed_m_per_s if (cal and cal.sound_speed_m_per_s) else sound_speed_for(tank, "water", z)
        model = TdoaModel(beacons, c, 2, z)
        order = [ids.index(b) for b in tank.acoustic.schedule.order]
        pairs = list(zip(order, order[1:] + order[:1]))
        xs = np.arange(args.resolution / 2, tank.tank.size_m[0], args.resolution)
        ys = np.arange(args.resolution / 2, tank.tank.size_m[1], args.resolution)
        g = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
        m = root_trace(np.linalg.pinv(model.fisher(g, pairs, args.tdoa_sigma_us * 1e-6)))
        hull = beacons[:, :2]
        what = f"one cycle of TDOAs at {args.tdoa_sigma_us:g} us"
    else:
        if tank.em is None:
            raise HippolocError("no [em] section: the CRLB map is for EM beacons", args.tank)
        z = args.depth if args.depth is not None else float(tank.em.positions[:, 2].mean())
        model = RssModel.from_config(tank.em, tank.water, cal, dims=2, plane_z_m=z,
                                     calibration_path=args.calibration)
        xs, ys, m = crlb_map(model, tank.tank.size_m[:2], args.resolution)
        hull = model.beacons_m[:, :2]
        what = "one RSS reading"
    inside = ((xs[:, None] >= hull[:, 0].min()) & (xs[:, None] <= hull[:, 0].max())
              & (ys[None, :] >= hull[:, 1].min()) & (ys[None, :] <= hull[:, 1].max()))
    print(f"sqrt(trace CRLB) of {what} at depth {z:g} m, grid {args.resolution:g} m")
    print(f"  minimum {m.min() * 100:.2f} cm, median {np.median(m) * 100:.2f} cm, "
          f"maximum {m.max() * 100:.2f} cm")
    print(f"  median inside the beacons' bounding box {np.median(m[inside]) * 100:.2f} cm, "
          f"outside {np.median(m[~inside]) * 100:.2f} cm")
    if args.plot:
        from .plots import plot_crlb_map

        plot_crlb_map(args.plot, tank.tank.size_m, np.column_stack([hull, np.zeros(len(hull))]), xs, ys, m,
                      f"CRLB of {what}, depth {z:g} m")
        print(f"wrote {args.plot}")
    return 0


PLOT_FORMATS = (".png", ".pdf", ".svg")


def _check_outputs(ds, *outputs) -> None:
    """(path or None, flag) pairs: each a new or replaceable file, not one of the dataset's."""
    paths = []
    for path, flag in outputs:
        if path is None:
            continue
        path = Path(path)
        _dataset_output(ds, path, flag)
        if flag == "--plot" and path.suffix.lower() not in PLOT_FORMATS:
            raise HippolocError(f"--plot: give a {', '.join(PLOT_FORMATS[:-1])} or {PLOT_FORMATS[-1]} file", path)
        if any(path.resolve() == other for other in paths):
            raise HippolocError(f"{flag}: the same file as another output", path)
        paths.append(path.resolve())


def _dataset_output(ds, out: Path, flag: str) -> None:
    """An output may not be a directory, nor a file of the dataset it is made from."""
    if out.is_dir():
        raise HippolocError(f"{flag}: is a directory, give a file name", out)
    # the files the manifest and its tank config name, not every file beside them: a previous
    # run's output in the dataset's folder is no file of the dataset, and a re-run replaces it
    inputs = {Path(p).resolve() for p in _dataset_files(ds)}
    if out.resolve() in inputs:
        raise HippolocError(f"{flag}: would overwrite a file of the dataset itself", out)


def _dataset_files(ds):
    """Every file a dataset reads: manifest, tank, calibration, recordings, truth, depth."""
    files = [ds.manifest_path, ds.tank.path, ds.calibration_path,
             ds.rss_path, ds.truth_path, ds.depth_path, ds.true_model_path]
    if ds.iq is not None:
        files.append(ds.iq.path)
    if ds.audio is not None:
        files.append(ds.audio.path)
    acoustic = getattr(ds.tank, "acoustic", None)
    if acoustic is not None and acoustic.schedule.burst_file is not None:
        files.append(acoustic.schedule.burst_file)
    return [f for f in files if f is not None]


def _rss(args) -> int:
    from .dataset import load_dataset
    from .em.survey import rss_rows, write_rss_csv
    from .progress import Progress

    ds = load_dataset(args.dataset)
    _check_outputs(ds, (args.out, "--out"))
    bar = Progress(f"rss {ds.name}")
    counts = write_rss_csv(args.out, rss_rows(ds, bar))
    bar.close()
    print(f"wrote {args.out}")
    for bid in ds.tank.em.ids:
        mine = {r: n for (b, r), n in counts.items() if b == bid}
        total = sum(mine.values())
        parts = ", ".join(f"{r} {n}" for r, n in sorted(mine.items(), key=lambda kv: -kv[1]))
        print(f"{bid}: {mine.get('ok', 0)} of {total} readings valid ({parts})")
    return 0


def _spectrum(args) -> int:
    from .dataset import load_dataset
    from .em.survey import beacon_bands, waterfall
    from .plots import plot_spectrum
    from .progress import Progress

    if args.fft_size < 64 or args.fft_size > 65536 or args.fft_size & (args.fft_size - 1):
        raise HippolocError(f"--fft-size must be a power of two from 64 to 65536, got {args.fft_size}")
    ds = load_dataset(args.dataset)
    _check_outputs(ds, (args.plot, "--plot"))
    bar = Progress(f"spectrum {ds.name}")
    t, f, power = waterfall(ds, args.fft_size, progress=bar)
    bar.close()
    plot_spectrum(args.plot, t, f, power, beacon_bands(ds, (f[1] - f[0]) * f.size),
                  f"{ds.name}: {len(t)} rows over {t[-1] - t[0]:.1f} s")
    print(f"wrote {args.plot}")
    return 0


def _install_service(args) -> int:
    from .ops.service import ServiceOptions, install

    extra = list(args.localize_options)
    if extra[:1] == ["--"]:
        extra = extra[1:]
    opts = ServiceOptions(args.tank, args.user, args.record_root, args.mavlink, args.signing_key,
                          args.out, extra, args.name)
    install(opts, args.unit_dir, args.dry_run)
    return 0


def _doctor(args) -> int:
    from .config import load_tank_config
    from .drivers.probe import MachineProbes
    from .ops.doctor import examine, report

    _in_range(args.wait, "--wait", 1e-3, 600, "s")
    _in_range(args.cpu_seconds, "--cpu-seconds", 0.05, 60, "s")
    tank = load_tank_config(args.tank) if args.tank else None
    findings = examine(tank, MachineProbes(), mavlink=args.mavlink, gantry=args.gantry,
                       record_dir=args.record, wait_s=args.wait, signing_key=_signing_key(args),
                       autopilot_route=args.route, cpu_seconds=args.cpu_seconds)
    return report(findings)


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


if __name__ == "__main__":
    sys.exit(main())
