"""The Raspberry Pi deployment (issue 13), as far as this machine can test it: the unit
install-service writes is valid for systemd and its command runs; the shipped files parse; the
setup script's commands are what the doc says."""

import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hippoloc.cli import main

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


def _exec_start(unit: str) -> list[str]:
    line = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
    # systemd's own reading: specifiers (%%) and variables ($$) undone, then shell-like words
    return shlex.split(line[len("ExecStart="):].replace("%%", "%").replace("$$", "$"))


def _verify(path: Path) -> None:
    """systemd's own check of a unit (this machine has systemd-analyze; a Pi does)."""
    r = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_install_service_writes_a_unit_systemd_accepts_and_whose_command_runs(tmp_path, sim_inside, capsys):
    units = tmp_path / "units"
    units.mkdir()
    rec = tmp_path / "recordings"
    assert main(["install-service", "--tank", str(sim_inside / "tank.toml"), "--user", "root",
                 "--record-root", str(rec), "--unit-dir", str(units), "--name", "hippoloc-test",
                 "--out", str(tmp_path / "e.csv"), "--", "--fake-sdr", str(sim_inside), "--duration", "2"]) == 0
    unit = units / "hippoloc-test.service"
    assert "systemctl daemon-reload && sudo systemctl enable --now hippoloc-test" in capsys.readouterr().out
    text = unit.read_text()
    assert "Restart=on-failure" in text and "KillSignal=SIGTERM" in text and "WantedBy=multi-user.target" in text
    assert "RestartPreventExitStatus" not in text        # only a follow unit has a failsafe exit
    assert "CPUSchedulingPolicy" not in text and "Nice=-5" in text   # and real-time scheduling
    if shutil.which("systemd-analyze"):
        _verify(unit)
    cmd = _exec_start(text)
    assert cmd[:4] == [sys.executable, "-m", "hippoloc", "localize"]
    # the unit's own command, run as systemd would (here for 2 s of the dataset's I/Q)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    runs = sorted(rec.iterdir())
    assert len(runs) == 1 and re.fullmatch(r"\d{8}T\d{6}Z", runs[0].name)
    assert (runs[0] / "dataset.toml").exists() and (tmp_path / "e.csv").read_text().count("\n") > 3
    time.sleep(1.1)                       # a restart records into a new directory, keeping the old
    assert subprocess.run(cmd, capture_output=True, timeout=120, env=env, cwd=tmp_path).returncode == 0
    assert len(list(rec.iterdir())) == 2


@pytest.mark.parametrize("args, message", [
    (["--user", "no-such-user-here"], "no such user"),
    (["--user", "root", "--name", "bad name"], "letters, digits"),
    (["--user", "root", "--", "--no-such-localize-option"], "do not parse"),
    (["--user", "root", "--signing-key", "/nonexistent/key"], "signing key file not found"),
    # issue 21: what parsed but failed at every start, restarting every 5 s
    (["--user", "root", "--", "--max-sigma", "nan"], "would fail at every start: --max-sigma"),
    (["--user", "root", "--", "--web", "0.0.0.0:8080"], "would fail at every start: --web '0.0.0.0:8080': refusing"),
    (["--user", "root", "--mavlink", "udpout:192.168.2.2:14550"], "would fail at every start: refusing to command"),
    (["--user", "root", "--", "--depth", "5"], "would fail at every start: --depth"),
    (["--user", "root", "--", "--tank", "/etc/other.toml"], "-- --tank: install-service sets it itself"),
    (["--user", "root", "--", "--record=/tmp/x"], "-- --record: install-service sets it itself"),
    # a newline would have become a directive of its own (ExecStartPre=...)
    (["--user", "root", "--record-root", "/tmp/rec\nExecStartPre=/bin/rm -rf /"], "a control character"),
    (["--user", "root", "--out", "/tmp/e.csv\rx"], "a control character"),
    (["--user", "root", "--follow", "/nonexistent/path.toml", "--mavlink", "udpout:127.0.0.1:14550"], "path.toml"),
    (["--user", "root", "--follow", str(REPO / "hippoloc/examples/paths/tank-loop.toml")], "--follow commands the vehicle"),
    (["--user", "root", "--follow", str(REPO / "hippoloc/examples/paths/tank-loop.toml"),
      "--mavlink", "udpout:192.168.2.2:14550"], "would fail at every start: refusing to command"),
    (["--user", "root", "--follow", str(REPO / "hippoloc/examples/paths/tank-loop.toml"),
      "--mavlink", "udpout:127.0.0.1:14550", "--", "--process-noise", "inf"], "--process-noise"),
    (["--user", "root", "--follow", str(REPO / "hippoloc/examples/paths/tank-loop.toml"),
      "--mavlink", "udpout:127.0.0.1:14550", "--", "--wait-armed"], "-- --wait-armed: install-service sets it"),
])
def test_install_service_refuses_in_one_line(tmp_path, example_tank, capsys, args, message):
    assert main(["install-service", "--tank", str(example_tank), "--unit-dir", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_dry_run_prints_and_writes_nothing(tmp_path, example_tank, capsys):
    assert main(["install-service", "--tank", str(example_tank), "--user", "root", "--unit-dir", str(tmp_path),
                 "--dry-run"]) == 0
    assert capsys.readouterr().out.startswith("# Written by `hippoloc install-service`")
    assert list(tmp_path.iterdir()) == []


def test_the_shipped_files(tmp_path):
    example = (DEPLOY / "hippoloc-localize.service").read_text()
    if shutil.which("systemd-analyze"):
        # the example with this machine's interpreter where the Pi's would be
        local = tmp_path / "hippoloc-localize.service"
        local.write_text(example.replace("/home/pi/hippoloc/.venv/bin/python3", sys.executable)
                         .replace("User=pi", "User=root"))
        _verify(local)
    cmd = _exec_start(example)
    from hippoloc.cli import parser as _parser

    args = _parser().parse_args(cmd[3:])
    assert args.live and args.em and args.record.name == "{start}"
    blacklist = (DEPLOY / "blacklist-rtl-sdr.conf").read_text().split("\n")
    assert "blacklist dvb_usb_rtl28xxu" in blacklist
    from hippoloc.drivers.probe import DVB_MODULES

    assert {ln.split()[1] for ln in blacklist if ln.startswith("blacklist")} == set(DVB_MODULES)
    rules = [ln for ln in (DEPLOY / "99-rtl-sdr.rules").read_text().splitlines() if ln and not ln.startswith("#")]
    assert rules and all(re.fullmatch(r'SUBSYSTEM=="usb", ATTRS\{idVendor\}=="0bda", ATTRS\{idProduct\}=="28(38|32)", '
                                      r'GROUP="plugdev", MODE="0660"', r) for r in rules)


def test_the_setup_script_says_what_the_doc_says(tmp_path):
    script = DEPLOY / "setup-pi.sh"
    assert subprocess.run(["sh", "-n", str(script)]).returncode == 0
    out = subprocess.run(["sh", str(script), "pi", "/home/pi/hippoloc"], capture_output=True, text=True,
                         env=dict(os.environ, DRY_RUN="1"), check=True).stdout
    for step in ("apt-get install -y python3-venv python3-dev libportaudio2",
                 "/etc/modprobe.d/blacklist-rtl-sdr.conf", "/etc/udev/rules.d/99-rtl-sdr.rules",
                 "usermod -aG plugdev,audio,dialout pi", "pip' install -e '/home/pi/hippoloc[all]'"):
        assert step in out, step
    doc = (REPO / "docs" / "raspberry-pi.md").read_text()
    assert "sudo sh deploy/setup-pi.sh" in doc and "hippoloc install-service" in doc and "hippoloc doctor" in doc


def test_install_service_follow_writes_the_loop_with_its_arming_gate_and_it_starts_with_fakes(tmp_path, example_tank):
    """`install-service --follow`: the unit runs `follow PATH --live --wait-armed` (the loop on
    the vehicle; docs/raspberry-pi.md); systemd accepts it; its command, with the synthesizer
    for the dongle (-- --synthesize) and vehicle-sim for the autopilot, localizes and waits,
    arms nothing, follows once the operator arms from a second link, records, and exits 0 at
    the path's end with the operator's vehicle in a hold that needs no position."""
    import json
    import socket

    from hippoloc.drivers.mavlink_link import MavlinkLink
    from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim

    def port():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    path = tmp_path / "short.toml"
    path.write_text(f'format_version = 1\nname = "short"\nspeed_m_s = 0.3\nstart_m = [0.8, 0.8, 0.5]\n'
                    f'[domain]\ntank = "{example_tank}"\nmargin_m = 0.3\n'
                    '[[waypoint]]\nposition_m = [0.8, 0.8, 0.5]\n[[waypoint]]\nposition_m = [2.0, 0.8, 0.5]\n')
    units, rec = tmp_path / "units", tmp_path / "recordings"
    units.mkdir()
    p1, p2 = port(), port()
    assert main(["install-service", "--follow", str(path), "--tank", str(example_tank), "--user", "root",
                 "--mavlink", f"udpout:127.0.0.1:{p1}", "--record-root", str(rec), "--unit-dir", str(units),
                 "--", "--synthesize", "--summary-json", str(tmp_path / "s.json")]) == 0
    unit = units / "hippoloc-follow.service"
    text = unit.read_text()
    # a follow ended by a failsafe (exit 4) is reported failed, not restarted into the tank
    assert "RestartPreventExitStatus=3 4\nKillSignal=SIGTERM" in text
    # the loop ahead of ordinary work on a loaded computer, its children ordinary (issue 31)
    assert "Nice=-5\nCPUSchedulingPolicy=rr\nCPUSchedulingPriority=10\nCPUSchedulingResetOnFork=true\n" in text
    if shutil.which("systemd-analyze"):
        _verify(unit)
    cmd = _exec_start(text)
    assert cmd[3:5] == ["follow", str(path)] and "--wait-armed" in cmd and "--live" in cmd
    sim = VehicleSim(f"udpin:127.0.0.1:{p1}", "ardusub", start_position_m=(0.8, 0.8, 0.5),
                     extra_urls=(f"udpin:127.0.0.1:{p2}",)).start()
    operator = MavlinkLink(f"udpout:127.0.0.1:{p2}")
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    said = []
    try:
        operator.wait_autopilot(5.0)
        for line in proc.stderr:
            said.append(line)
            if line.startswith("waiting for the operator"):
                break
        time.sleep(1.0)
        assert not sim.armed and proc.poll() is None, said      # it waits, armed nothing
        assert operator.arm(True)
        said += proc.stderr.readlines()
        assert proc.wait(timeout=90) == 0, "".join(said)
    finally:
        if proc.poll() is None:
            proc.kill()
        operator.close()
        sim.stop()
    summary = json.loads((tmp_path / "s.json").read_text())
    # the follower ends on its estimate: the truth may be its error short of the end
    assert summary["ended_by"] == "done" and summary["localization"] == "live", summary
    assert summary["end_shortfall_m"] < 0.15, summary
    assert summary["cross_track_rms_m"] < 0.2, summary
    assert sim.armed and sim.mode == "ALT_HOLD", (sim.armed, sim.mode)     # the operator's, held
    runs = list(rec.iterdir())
    assert len(runs) == 1 and (runs[0] / "dataset.toml").exists() and (runs[0] / "em.sigmf-data").stat().st_size > 0


def test_a_dollar_in_the_units_command_stays_a_dollar(tmp_path, sim_inside):
    """systemd expands $VAR and ${VAR} in ExecStart (quoted or not): an --out of
    "est$HOME-${USER}.csv" would have gone elsewhere (issue 32). Each $ is written $$ (and % as
    %%); read back as systemd reads it, every argument is what was given."""
    from hippoloc.ops.service import ServiceOptions, build_unit

    odd = tmp_path / "run$HOME ${USER} 100%"
    odd.mkdir()
    out = odd / "est$HOME.csv"
    unit = build_unit(ServiceOptions(tank=sim_inside / "tank.toml", user="root", record_root=odd, out=out,
                                     name="t", extra=["--fake-sdr", str(sim_inside)]))
    line = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
    assert "$HOME" not in line.replace("$$HOME", "") and "${USER}" not in line.replace("$${USER}", "")
    cmd = _exec_start(unit)
    assert cmd[cmd.index("--out") + 1] == str(out)
    assert cmd[cmd.index("--record-root") + 1 if "--record-root" in cmd else cmd.index("--record") + 1].startswith(str(odd))
