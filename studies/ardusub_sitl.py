"""hippoloc's control loops on a real ArduSub: ArduPilot's software-in-the-loop build, started
from a binary you built (``--binary``; nothing here builds it), vectored frame, in a private
network namespace so that nothing outside this machine can reach its ports.

    python studies/ardusub_sitl.py --binary ~/ardupilot/build/sitl/bin/ardusub \
        --defaults ~/ardupilot/Tools/autotest/default_params/sub.parm [--case follow,track,failsafe]

What it does, as a user would: the vehicle's home is the tank's start position (the example
tank's [geodetic] origin plus the path's start), ``hippoloc autopilot setup --route vision``
and a reboot, a dive to the start depth in ALT_HOLD, then

- ``follow``: ``follow tank-loop`` (RHSC) with hippoloc's localization (``--localization``, EM
  by default) made from SITL's own truth (SIM_STATE) and its noise, sent as hippoloc sends positions (the only positions the
  EKF gets; GPS off): true cross-track RMS and maximum from SIM_STATE, path finished;
- ``track``: ``track circle`` the same way: true position RMS;
- ``failsafe``: ``follow`` again, and at 8 s the position source dies (the loop's localization
  gets no more of the truth): time to ALT_HOLD, the true speed from SIM_STATE after it, the
  farthest the vehicle gets and whether it stays in the tank.

- ``corner``: issue 31's start, as a user has it: the vehicle at the tank's corner at the
  surface, its positions the true position with 8 cm of noise at 10 Hz (a motion-capture
  system's stand-in, sent from the study's own link as VISION_POSITION_ESTIMATE), and the
  command line's ``hippoloc follow tank-loop`` on the autopilot's position, which brings it to
  the path's start itself; its exit status, summary (scored on SIM_STATE) and the observer's
  track;
- ``sequence``: the same start, ``hippoloc command`` to the path's start (a mission left armed),
  then ``hippoloc follow``: the hand-over between processes;
- ``explore``: ``hippoloc explore run`` over MAVLink, one vehicle in the example tank for 120 s
  (the thesis scenario on a 4 x 3 m domain, ``--sensor fake``), positions as for ``corner``: the
  farthest the vehicle gets beyond the domain less its margin;
- ``live``: ``follow --live --synthesize`` in process (EM I/Q made from SIM_STATE): every
  estimate against the truth at its measurement time, and the longest stretch an estimate is
  more than 3 sigma off while its integrity says ok.

Without ``--binary`` (or with one that does not exist) it says so and exits 0: the project
never ships or builds ArduPilot. The figures go to standard output and ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TANK = REPO / "hippoloc" / "examples" / "tank.toml"
PATH = REPO / "hippoloc" / "examples" / "paths" / "tank-loop.toml"
KILL_AT_S = 8.0


def in_private_network() -> bool:
    """Re-run this script in a new network namespace with only loopback (SITL binds its TCP
    ports on every interface); True when already there."""
    if os.environ.get("HIPPOLOC_SITL_NETNS") == "1":
        return True
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        sys.exit("this study runs SITL in a private network namespace: run it as root with unshare and ip")
    env = dict(os.environ, HIPPOLOC_SITL_NETNS="1")
    cmd = ["unshare", "--net", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable, *sys.argv]
    sys.exit(subprocess.call(cmd, env=env))


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sitl:
    """The ArduSub SITL binary in a scratch directory (its eeprom and logs), at ``home``."""

    def __init__(self, binary: Path, defaults: Path | None, home, instance_dir: Path):
        self.dir = instance_dir
        lat, lon, alt = home
        # a fresh directory is a fresh eeprom: no --wipe, which SITL's reboot would repeat,
        # wiping what `autopilot setup` set before it took effect
        cmd = [str(binary), "--model", "vectored", "--home", f"{lat:.9f},{lon:.9f},{alt:.3f},0",
               "--speedup", "1"]
        if defaults is not None:
            cmd += ["--defaults", str(defaults)]
        self.log = open(instance_dir / "sitl.log", "w")
        self.proc = subprocess.Popen(cmd, cwd=instance_dir, stdout=self.log, stderr=subprocess.STDOUT)
        self.url = "tcp:127.0.0.1:5760"          # SERIAL0: hippoloc's link
        self.url2 = "tcp:127.0.0.1:5762"         # SERIAL1: the study's observer

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def connect(url: str, log, tries: int = 30):
    from hippoloc.drivers.mavlink_link import MavlinkLink

    for _ in range(tries):
        try:
            link = MavlinkLink(url)
            link.wait_autopilot(5.0)
            return link
        except Exception as exc:  # noqa: BLE001 - SITL still starting
            last = exc
            time.sleep(1.0)
    raise RuntimeError(f"no SITL on {url}: {last}")


def set_up(link, log) -> None:
    """hippoloc autopilot setup --autopilot ardusub --route vision, and the reboot it asks
    (no --velocity: the loops send positions only, control/localization_loop.PositionFeed)."""
    from hippoloc.ops.autopilot_setup import setup

    setup(link, "ardusub", "vision", apply=True, reboot=True, log=log)


def set_up_and_reconnect(sitl, tank, log):
    """set_up, the reboot, and a new link on SERIAL0 with the tank's EKF origin sent and the
    truth (SIM_STATE) asked for."""
    link = connect(sitl.url, log)
    set_up(link, log)
    link.close()
    time.sleep(3.0)                       # the reboot
    link = connect(sitl.url, log)
    link.ekf_origin = (tank.geodetic.latitude_deg, tank.geodetic.longitude_deg, tank.geodetic.altitude_m)
    link.send_ekf_origin(*link.ekf_origin)
    link.request_truth()
    return link


def dive(link, tank, depth_m: float, log, timeout_s: float = 40.0) -> None:
    """Down to ``depth_m`` in MANUAL with the throttle stick, then ALT_HOLD neutral and disarm:
    the control loop arms it again (in GUIDED) when it starts."""
    from hippoloc.control.mavlink_loop import _truth

    origin = tank.geodetic
    link.keep_alive(True)
    link.request_truth()
    link.set_mode("MANUAL")
    link.arm_or_fail("dive: ")
    deadline = time.monotonic() + timeout_s
    link.keep_alive(False)
    while True:
        p = _truth(link, origin, 1.0)
        if p is not None and p[2] >= depth_m - 0.1:     # it goes on ~0.1 m after the stick
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"dive: not at {depth_m} m within {timeout_s} s (at {p})")
        link.send_manual(z=250)                          # down
        time.sleep(0.1)
    link.keep_alive(True)
    link.set_mode("ALT_HOLD")
    time.sleep(3.0)
    log(f"dived to {_truth(link, origin, 1.0).round(3).tolist()} m, now in ALT_HOLD")


class Feeder:
    """hippoloc's EM localization from SIM_STATE, its positions sent to the autopilot, from a
    background thread: the EKF has positions while the vehicle is set up and dived, until the
    control loop's own localization takes over."""

    def __init__(self, link, tank, seed: int = 0):
        import threading

        from hippoloc.control.localization_loop import PositionFeed, SimulatedLocalization

        self.link, self.tank = link, tank
        self.feed = PositionFeed(link, SimulatedLocalization(tank, "em", np.random.default_rng(seed)))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from hippoloc.control.mavlink_loop import _truth

        t0 = time.monotonic()
        while not self._stop.is_set():
            self.feed.step(time.monotonic() - t0, _truth(self.link, self.tank.geodetic, 0.5))
            self._stop.wait(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)


class TruthFeeder:
    """A motion-capture system's stand-in: SIM_STATE's true position plus ``sigma_m`` of white
    noise, sent at ``rate_hz`` as VISION_POSITION_ESTIMATE from the study's own link (the
    observer's), with that sigma as its covariance; records what it sent."""

    def __init__(self, link, tank, sigma_m: float = 0.08, rate_hz: float = 10.0, seed: int = 0):
        import threading

        self.link, self.tank, self.sigma, self.period = link, tank, sigma_m, 1.0 / rate_hz
        self.rng = np.random.default_rng(seed)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from hippoloc.control.mavlink_loop import _truth

        P = np.eye(3) * self.sigma ** 2
        while not self._stop.is_set():
            p = _truth(self.link, self.tank.geodetic, 0.2)
            if p is not None:
                x = p + self.sigma * self.rng.standard_normal(3)
                self.link.send_position(int(time.time() * 1e6), x, P)
                self.sent += 1
            self._stop.wait(self.period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)


class Observer:
    """The truth, the mode and the arming from SITL's second port, sampled at 10 Hz in a
    thread: rows (monotonic t, x, y, z, vx, vy, vz, mode, armed)."""

    def __init__(self, link, tank):
        import threading

        self.link, self.tank, self.rows = link, tank, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from hippoloc.control.mavlink_loop import _truth

        while not self._stop.is_set():
            p = _truth(self.link, self.tank.geodetic, 1.0)
            v = self.link.sim_truth[4] if self.link.sim_truth is not None else np.full(3, np.nan)
            ekf = self.link.position[1] if self.link.position is not None else np.full(3, np.nan)
            self.rows.append((time.monotonic(), *(p if p is not None else np.full(3, np.nan)), *v,
                              self.link.mode or "?", bool(self.link.armed), *ekf))
            self._stop.wait(0.1)

    def stop(self) -> list:
        self._stop.set()
        self._thread.join(2)
        return self.rows

    def truth_at(self, t_mono: float) -> np.ndarray:
        arr = np.array([r[:4] for r in self.rows], float)
        return np.array([np.interp(t_mono, arr[:, 0], arr[:, k]) for k in (1, 2, 3)])


def _hippoloc(args_list, log_path: Path, timeout_s: float) -> tuple[int, str]:
    """A hippoloc command line as a user runs it; (exit status, its last lines)."""
    with open(log_path, "w") as out:
        try:
            code = subprocess.run([sys.executable, "-m", "hippoloc", *args_list], stdout=out, stderr=subprocess.STDOUT,
                                  timeout=timeout_s).returncode
        except subprocess.TimeoutExpired:
            code = -9
    return code, log_path.read_text().strip().splitlines()[-4:]


def run_cli_case(case: str, args, log) -> dict:
    """corner, sequence, explore: hippoloc's command lines against SITL, positions from the
    TruthFeeder (the autopilot's own position, as a tank with motion capture has it)."""
    from hippoloc.config import load_tank_config

    tank = load_tank_config(TANK)
    size = np.asarray(tank.tank.size_m, float)
    corner = np.array([0.3, 0.3, 0.0])
    start = corner if case != "explore" else np.array([2.0, 1.5, 0.5])
    home = tank.geodetic.to_geodetic([start[0], start[1], 0.0])
    with tempfile.TemporaryDirectory(prefix=f"sitl-{case}-") as d:
        d = Path(d)
        sitl = Sitl(Path(args.binary), Path(args.defaults) if args.defaults else None, home, d)
        feeder = obs = olink = None
        try:
            # the study's link on SERIAL0 (SITL waits for a client there before it opens the
            # others), hippoloc's command lines on SERIAL1, as a second ground station
            olink = set_up_and_reconnect(sitl, tank, log)
            feeder = TruthFeeder(olink, tank, args.noise, seed=args.seed)
            time.sleep(8.0)                       # the EKF takes the positions
            if case == "explore":
                dive(olink, tank, start[2], log)
                olink.keep_alive(False)           # hippoloc's own pilot input from here
            obs = Observer(olink, tank)
            t0 = time.monotonic()
            out = {"case": case}
            summary = d / "summary.json"
            if case == "sequence":
                mission = d / "to-start.toml"
                (d / "tank.toml").write_text(TANK.read_text())
                from hippoloc.control.paths import load_path

                p0 = np.asarray(load_path(PATH).start_m, float)
                mission.write_text('format_version = 1\ntank = "tank.toml"\nmargin_m = 0.1\ntolerance_m = 0.1\n'
                                   'timeout_s = 60\ndisarm_on_exit = false\n[[step]]\naction = "arm"\n'
                                   f'[[step]]\naction = "goto"\nposition_m = {p0.round(3).tolist()}\n')
                code, said = _hippoloc(["command", str(mission), "--mavlink", sitl.url2, "--allow-unsigned"],
                                       d / "command.log", 120)
                out["command_exit"], out["command_said"] = code, said
                out["command_s"] = time.monotonic() - t0
            t1 = time.monotonic()
            if case == "explore":
                scen = d / "tank-scenario.toml"
                text = (REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml").read_text()
                for old, new in (("size_m = [10.0, 10.0]", f"size_m = [{size[0]}, {size[1]}]"), ("count = 3", "count = 1"),
                                 ("start_y_m = 9.5", f"start_y_m = {start[1]}"),
                                 ("start_x_range_m = [2.0, 8.0]", f"start_x_range_m = [{start[0] - 0.5}, {start[0] + 0.5}]")):
                    text = text.replace(old, new)
                scen.write_text(text)
                code, said = _hippoloc(["explore", "run", str(scen), "--mavlink", sitl.url2, "--allow-unsigned",
                                        "--sensor", "fake:0.1", "--duration", str(args.duration),
                                        "--summary-json", str(summary)], d / "explore.log", args.duration + 120)
            else:
                code, said = _hippoloc(["follow", str(PATH), "--mavlink", sitl.url2, "--allow-unsigned",
                                        "--summary-json", str(summary)], d / "follow.log", 300)
            out["exit"], out["said"] = code, said
            out["took_s"] = time.monotonic() - t1
            out["summary"] = json.loads(summary.read_text()) if summary.is_file() else None
            time.sleep(1.0)
            rows = obs.stop()
            arr = np.array([r[:7] for r in rows if r[0] >= t1], float)
            if case == "sequence":
                between = [r for r in rows if t0 + out["command_s"] <= r[0] <= t1 + 3.0]
                out["disarmed_between"] = any(not r[8] for r in between)
            if case == "explore":
                margin = (out["summary"] or {}).get("margin_m", 0.5)
                lo, hi = np.full(2, margin), size[:2] - margin
                beyond = np.maximum(lo - arr[:, 1:3], arr[:, 1:3] - hi).max(axis=1)
                ekf = np.array([r[9:12] for r in rows if r[0] >= t1], float)
                ekf_beyond = np.maximum(lo - ekf[:, :2], ekf[:, :2] - hi).max(axis=1)
                k = int(np.nanargmax(beyond))
                out["explore"] = {"ekf_farthest_beyond_box_m": float(np.nanmax(ekf_beyond)),
                                  "at_farthest": {"t_s": float(arr[k, 0] - t1), "true_m": arr[k, 1:4].round(3).tolist(),
                                                  "ekf_m": ekf[k].round(3).tolist(),
                                                  "true_v_m_s": arr[k, 4:7].round(3).tolist()},
                                  "seconds_beyond_box": float(0.1 * np.sum(beyond > 0)),
                                  "margin_m": margin, "min_xy_m": arr[:, 1:3].min(axis=0).round(3).tolist(),
                                  "max_xy_m": arr[:, 1:3].max(axis=0).round(3).tolist(),
                                  "farthest_beyond_box_m": float(np.nanmax(beyond)),
                                  "seconds": float(arr[-1, 0] - arr[0, 0])}
            out["true_start_m"] = arr[0, 1:4].round(3).tolist()
            out["left_the_tank"] = bool(np.any(arr[:, 1:4] < -0.05) or np.any(arr[:, 1:3] > size[:2]))
        finally:
            if feeder is not None:
                feeder.stop()
            if obs is not None:
                obs.stop()
            if olink is not None:
                olink.close()                     # or it reconnects to the next case's SITL
            sitl.stop()
    return out


DATASET = REPO / "datasets" / "em-rectangle-inside"
MISSION = REPO / "hippoloc" / "examples" / "mission.toml"


def run_rehearsal(args, log) -> dict:
    """Issue 18's runaway, as a user would set it up on a real autopilot: `localize --source
    DATASET --realtime` feeding it recorded positions (SERIAL0) while `command` runs the example
    mission (SERIAL2); an observer (SERIAL1) records the truth. The positions never respond to
    the vehicle: hippoloc must not let a mission fly on them."""
    from hippoloc.config import load_tank_config
    from hippoloc.control.mavlink_loop import _truth

    tank = load_tank_config(DATASET / "tank.toml")
    size = np.asarray(tank.tank.size_m, float)
    home = tank.geodetic.to_geodetic([0.5 * size[0], 0.5 * size[1], 0.0])
    hippoloc = [sys.executable, "-m", "hippoloc"]
    with tempfile.TemporaryDirectory(prefix="sitl-rehearsal-") as d:
        sitl = Sitl(Path(args.binary), Path(args.defaults) if args.defaults else None, home, Path(d))
        procs = []
        try:
            link = connect(sitl.url, log)
            set_up(link, log)
            link.close()
            time.sleep(3.0)                       # the reboot
            loc_out = open(Path(d) / "localize.err", "w")
            procs.append(subprocess.Popen(hippoloc + ["localize", "--source", str(DATASET), "--realtime",
                                                     "--mavlink", sitl.url, "--allow-unsigned"],
                                          stdout=subprocess.DEVNULL, stderr=loc_out))
            observer = connect(sitl.url2, log)
            observer.request_truth()
            time.sleep(12.0)                      # the EKF takes the recorded positions
            cmd_out = open(Path(d) / "command.err", "w")
            procs.append(subprocess.Popen(hippoloc + ["command", str(MISSION), "--mavlink", "tcp:127.0.0.1:5763",
                                                     "--allow-unsigned"],
                                          stdout=cmd_out, stderr=subprocess.STDOUT))
            t0, track = time.monotonic(), []
            while time.monotonic() - t0 < 60.0 and any(p.poll() is None for p in procs):
                p = _truth(observer, tank.geodetic, 1.0)
                v = observer.sim_truth[4] if observer.sim_truth is not None else np.full(3, np.nan)
                track.append((time.monotonic() - t0, *(p if p is not None else np.full(3, np.nan)), *v,
                              observer.mode or "?", bool(observer.armed)))
                time.sleep(0.2)
            for p in procs:
                if p.poll() is None:
                    p.terminate()
                    p.wait(10)
            loc_out.close()
            cmd_out.close()
            observer.close()
            arr = np.array([r[:7] for r in track], float)
            speed = np.linalg.norm(arr[:, 4:6], axis=1)
            out = {"case": "rehearsal",
                   "localize_exit": procs[0].returncode,
                   "localize_said": (Path(d) / "localize.err").read_text().strip().splitlines()[-1:],
                   "command_exit": procs[1].returncode,
                   "command_said": (Path(d) / "command.err").read_text().strip().splitlines()[-3:],
                   "max_speed_m_s": float(np.nanmax(speed)),
                   "farthest_m": float(np.nanmax(np.linalg.norm(arr[:, 1:3] - arr[0, 1:3], axis=1))),
                   "armed_s": float(sum(0.2 for r in track if r[8])),
                   "modes": sorted(set(r[7] for r in track))}
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            sitl.stop()
    return out


def _recorded_live(args, tank, path, log, estimates: list):
    """follow --live --synthesize's localization (EM I/Q and/or audio made from SIM_STATE:
    ``--live-sensors``), each estimate
    recorded as (monotonic time of its measurement, x, y, largest sigma as sent, integrity state)."""
    from hippoloc.control.commands import live_inputs
    from hippoloc.estimation.integrity import inflated_covariance

    sensors = args.live_sensors
    ns = argparse.Namespace(em=sensors in ("em", "fused"), acoustic=sensors in ("acoustic", "fused"), synthesize=True,
                            calibration=None, process_noise=None, seed=args.seed, mavlink="SITL", record=None)
    p0 = np.asarray(path.waypoints_m[0], float)
    build = live_inputs(ns, tank, log, float(np.mean(np.asarray(path.waypoints_m)[:, 2])), tuple(p0[:2]))

    def factory(link, truth_of):
        live = build(link, truth_of)
        on_estimate = live._on_estimate

        def recorded(e):
            P = inflated_covariance(e.P, e.integrity)
            sigma = float(np.sqrt(max(np.linalg.eigvalsh(P[:2, :2]).max(), 0.0))) if P is not None else np.inf
            estimates.append((live.origin + e.t_s, float(e.x[0]), float(e.x[1]), sigma,
                              e.integrity.state if e.integrity is not None else "?"))

            on_estimate(e)
        live._on_estimate = recorded
        return live
    return factory


def _estimates_against_truth(estimates, track, clock) -> dict:
    """Each estimate against SIM_STATE at its measurement time (the observer's track, 10 Hz,
    interpolated): the error, and the longest stretch more than 3 sigma off with the integrity
    still ok (issue 31's stuck-at-a-corner case)."""
    t0 = clock.get("t0")
    arr = np.array([r[:4] for r in track], float)
    est = [e for e in estimates if t0 is not None and arr[0, 0] + t0 <= e[0] <= arr[-1, 0] + t0]
    if not est:
        return {"estimates": 0}
    t = np.array([e[0] - t0 for e in est])
    truth = np.c_[np.interp(t, arr[:, 0], arr[:, 1]), np.interp(t, arr[:, 0], arr[:, 2])]
    err = np.hypot(*(np.array([e[1:3] for e in est]) - truth).T)
    sigma = np.array([e[3] for e in est])
    ok = np.array([e[4] == "ok" for e in est])
    bad = (err > 3 * sigma) & ok
    longest, start, worst = 0.0, None, None
    for k in range(len(t)):
        if bad[k] and start is None:
            start = t[k]
        if start is not None and (not bad[k] or k == len(t) - 1):
            if t[k] - start > longest:
                longest, worst = t[k] - start, (start, t[k])
            start = None
    around = []
    if worst is not None:       # the longest stretch and 1 s either side, every estimate
        for k in np.nonzero((t >= worst[0] - 1.0) & (t <= worst[1] + 1.0))[0]:
            around.append((round(float(t[k]), 2), round(float(err[k]), 3), round(float(sigma[k]), 3), est[k][4],
                           [round(float(v), 3) for v in est[k][1:3]], truth[k].round(3).tolist()))
    return {"estimates": len(est), "rmse_m": float(np.sqrt(np.mean(err ** 2))), "max_error_m": float(err.max()),
            "median_sigma_m": float(np.median(sigma[np.isfinite(sigma)])) if np.isfinite(sigma).any() else None,
            "share_ok": float(ok.mean()), "ok_beyond_3_sigma": int(bad.sum()),
            "longest_ok_beyond_3_sigma_s": float(longest),
            "longest_stretch": around,
            "states": {s: int(sum(e[4] == s for e in est)) for s in sorted(set(e[4] for e in est))}}


def run_case(case: str, args, log) -> dict:
    from hippoloc.config import load_tank_config
    from hippoloc.control.mavlink_loop import _truth, follow_over_mavlink, track_over_mavlink
    from hippoloc.control.paths import load_path
    from hippoloc.control.trajectories import Circle, FigureEight
    from hippoloc.vehicle import default_vehicle

    tank = load_tank_config(TANK)
    path = load_path(PATH)
    traj = (Circle(revolutions=args.revolutions) if args.circle == "default" else
            Circle(center_m=(2.0, 1.2, 0.6), radius_m=0.8, period_s=20.0, revolutions=args.revolutions)
            if args.circle == "slow" else FigureEight(loops=args.revolutions))
    start = np.asarray(path.start_m if case != "track" else traj.position(0.0), float)
    home = tank.geodetic.to_geodetic([start[0], start[1], 0.0])
    with tempfile.TemporaryDirectory(prefix=f"sitl-{case}-") as d:
        sitl = Sitl(Path(args.binary), Path(args.defaults) if args.defaults else None, home, Path(d))
        try:
            link = set_up_and_reconnect(sitl, tank, log)
            feeder = Feeder(link, tank, args.seed)
            time.sleep(8.0)                       # the EKF takes the positions before the dive
            dive(link, tank, start[2], log)
            feeder.stop()                         # the loop's own localization from here
            # an observer on SITL's second port: the truth and the mode, whatever the loop's
            # link is made to ignore
            observer = connect(sitl.url2, log)
            observer.request_truth()
            observer.request_message_interval("LOCAL_POSITION_NED", 10.0)   # the EKF's own velocity
            clock, track, sent = {}, [], []
            send_velocity = link.send_velocity

            def recorded_velocity(v, yaw_rad=None):   # what the loop commanded, for the trace
                sent.append((time.monotonic() - clock.get("t0", time.monotonic()), *np.asarray(v, float), yaw_rad))
                return send_velocity(v, yaw_rad)
            link.send_velocity = recorded_velocity

            def stop():
                t0 = clock.setdefault("t0", time.monotonic())
                t = time.monotonic() - t0
                p = _truth(observer, tank.geodetic, 1.0)
                v = observer.sim_truth[4] if observer.sim_truth is not None else np.full(3, np.nan)
                ekf_v = observer.velocity[1] if observer.velocity is not None else np.full(3, np.nan)
                track.append((t, *(p if p is not None else np.full(3, np.nan)), *v, observer.mode or "?", *ekf_v))
                if case == "failsafe" and t > KILL_AT_S and "killed" not in clock:
                    link.ignore_truth = True      # the position source dies
                    clock["killed"] = t
                return case == "failsafe" and t > KILL_AT_S + 12.0

            live_kw, estimates = {}, []
            if case == "live":
                live_kw = {"live": _recorded_live(args, tank, path, log, estimates)}
            if case == "track":
                run = track_over_mavlink(traj, default_vehicle(), link, tank.tank.size_m, args.localization, tank,
                                         seed=args.seed, log=log, stop=stop)
            else:
                run = follow_over_mavlink(path, default_vehicle(), link, "rhsc",
                                          "live" if case == "live" else args.localization, tank, seed=args.seed,
                                          margin_m=max(path.margin_m, 0.1), log=log, stop=stop, **live_kw)
            if case == "failsafe":                # after the loop: the vehicle disarmed, coasting
                t_end = time.monotonic() + 6.0
                while time.monotonic() < t_end:
                    stop()
                    time.sleep(0.1)
            link.close()
            observer.close()
        finally:
            sitl.stop()
    out = {"case": case, "summary": run.summary}
    if args.trace:
        out["trace"] = {"t_s": run.t_s, "true_m": np.asarray(run.true_m).tolist(),
                        "seen_m": np.asarray(run.seen_m).tolist(), "holds": run.holds,
                        "velocity_sent": sent, "observer": [r[:7] + r[8:] for r in track]}
    if case == "live":
        out["live"] = _estimates_against_truth(estimates, track, clock)
    if case == "failsafe":
        arr = np.array([r[:7] for r in track], float)
        modes = [r[7] for r in track]
        k = clock["killed"]
        after = arr[arr[:, 0] >= k]
        speed = np.linalg.norm(after[:, 4:6], axis=1)        # horizontal: disarmed, it floats up
        rise = -after[:, 6]
        hold_at = next((r[0] for r in track if r[0] >= k and r[7] == "ALT_HOLD"), None)
        slow = [t - k for t, s in zip(after[:, 0], speed) if s < 0.05]
        below_from = next((t - k for i, t in enumerate(after[:, 0]) if np.all(speed[i:] < 0.05)), None)
        p_kill = after[0, 1:4]
        size = np.asarray(tank.tank.size_m, float)
        out["failsafe"] = {
            "alt_hold_after_s": None if hold_at is None else hold_at - k,
            "speed_at_kill_m_s": float(speed[0]),
            "max_speed_after_m_s": float(np.nanmax(speed)),
            "below_0.05_m_s_for_good_after_s": below_from,
            "first_below_0.05_after_s": slow[0] if slow else None,
            "farthest_from_kill_m": float(np.nanmax(np.linalg.norm(after[:, 1:4] - p_kill, axis=1))),
            # horizontally (disarmed at the end, the vehicle floats up: that is not travel)
            "farthest_from_kill_horizontal_m": float(np.nanmax(np.linalg.norm(after[:, 1:3] - p_kill[:2], axis=1))),
            "left_the_tank": bool(np.any(after[:, 1:4] < 0) or np.any(after[:, 1:4] > size)),
            "modes_after": sorted(set(m for (t, m) in zip(arr[:, 0], modes) if t >= k)),
            "max_rise_m_s": float(np.nanmax(rise)),
            "speed_after_s": [(round(float(t - k), 1), round(float(v), 3)) for t, v in zip(after[::5, 0], speed[::5])],
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--binary", help="an ArduSub SITL binary you built (build/sitl/bin/ardusub)")
    ap.add_argument("--defaults", help="its default parameters (Tools/autotest/default_params/sub.parm)")
    ap.add_argument("--case", default="follow,track,failsafe",
                    help="follow, track, failsafe, rehearsal (localize --source beside command), corner, sequence, "
                         "explore, live")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--localization", choices=("em", "acoustic", "fused"), default="em",
                    help="hippoloc's localization made from SIM_STATE during the loops (default em)")
    ap.add_argument("--live-sensors", choices=("em", "acoustic", "fused"), default="em",
                    help="live: the synthesized inputs of follow --live (default em)")
    ap.add_argument("--revolutions", type=float, default=2.0,
                    help="track: the circle's revolutions (default 2, `track circle`'s; before 2026-12-25 the study flew 1)")
    ap.add_argument("--circle", choices=("default", "slow", "eight"), default="default",
                    help="track's trajectory: `track circle`'s (0.8 m radius, 8 s period: 0.63 m/s), a 20 s one, or `track eight`'s figure eight (loops = --revolutions)")
    ap.add_argument("--no-integral", action="store_true",
                    help="track: ArduSub's command without mavlink_loop.PathFrameIntegral (as before 2026-12-25)")
    ap.add_argument("--k-position", type=float, help="track: ArduSub's position gain (1/s) instead of mavlink_loop.K_POSITION")
    ap.add_argument("--lead", type=float, help="track: ArduSub's reference lead (s) instead of mavlink_loop.LEAD_S")
    ap.add_argument("--correction-max", type=float, help="track: ArduSub's correction bound (m/s) instead of "
                    "mavlink_loop.CORRECTION_MAX_M_S")
    ap.add_argument("--turn-min", type=float, help="ArduSub's turning_speed floor instead of mavlink_loop.TURN_SPEED_MIN "
                    "(1: never slowed)")
    ap.add_argument("--align-max", type=float, help="track: ArduSub's longest alignment (s) instead of "
                    "mavlink_loop.ALIGN_MAX_S (0: none)")
    ap.add_argument("--brake", type=float, help="failsafe: ArduSub's brake (s) instead of mavlink_loop.BRAKE_S")
    ap.add_argument("--brake-gain", type=float, help="failsafe: the brake's gain against the EKF's velocity "
                    "instead of mavlink_loop.BRAKE_GAIN (0: a zero velocity)")
    ap.add_argument("--q", type=float, help="the loop's localization filter's process noise (m^2/s^3) "
                    "instead of localization_loop.SimulatedLocalization's default")
    ap.add_argument("--path", help="follow's path file instead of tank-loop (its tank must be the example tank)")
    ap.add_argument("--noise", type=float, default=0.08,
                    help="corner, sequence, explore: the positions' noise, m (default 0.08)")
    ap.add_argument("--duration", type=float, default=120.0, help="explore: seconds (default 120)")
    ap.add_argument("--out", help="write the figures as JSON here")
    ap.add_argument("--trace", action="store_true", help="with --out: the runs' samples too (loop, setpoints, observer)")
    args = ap.parse_args()
    if not args.binary or not Path(args.binary).is_file():
        print("skipped: no ArduSub SITL binary given (--binary PATH); this study never builds one")
        return 0
    in_private_network()
    if args.path:
        global PATH
        PATH = Path(args.path).resolve()
    import hippoloc.control.mavlink_loop as loop

    # the loop's settings the options replace (module globals, read at each call)
    for option, name in (("k_position", "K_POSITION"), ("lead", "LEAD_S"), ("brake", "BRAKE_S"),
                         ("correction_max", "CORRECTION_MAX_M_S"), ("turn_min", "TURN_SPEED_MIN"),
                         ("align_max", "ALIGN_MAX_S"), ("brake_gain", "BRAKE_GAIN")):
        if getattr(args, option) is not None:
            setattr(loop, name, getattr(args, option))
    if args.align_max == 0:
        loop.ALIGN_TOLERANCE_RAD = np.pi          # no alignment at all
    if args.no_integral:
        loop.PathFrameIntegral.correction = lambda self, *a: np.zeros(3)
    if args.q is not None:
        import functools

        import hippoloc.control.localization_loop as ll

        ll.SimulatedLocalization.__init__ = functools.partialmethod(ll.SimulatedLocalization.__init__, q=args.q)
    results = []
    for case in args.case.split(","):
        print(f"== {case}", flush=True)
        log = lambda m: print("  " + m, flush=True)  # noqa: E731
        res = run_rehearsal(args, log) if case == "rehearsal" else \
            run_cli_case(case, args, log) if case in ("corner", "sequence", "explore") else run_case(case, args, log)
        print(json.dumps(res, indent=1, default=str), flush=True)
        results.append(res)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
