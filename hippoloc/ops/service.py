"""``hippoloc install-service``: a systemd unit that runs ``hippoloc localize --live`` at boot
with the operator's options, restarts it on failure and keeps every recording (a new
``{start}`` directory per start). ``--dry-run`` prints the unit; otherwise it is written
atomically into the unit directory and the commands to enable it are printed
(docs/raspberry-pi.md).

``--follow PATH`` installs the loop on the vehicle instead: ``hippoloc follow PATH --live
--wait-armed --mavlink URL`` (the live inputs, the Localizer, the controller and the failsafes
in one process on one link). A unit that starts at boot must not command a vehicle nobody is
watching, so the command always carries ``--wait-armed``: it localizes and sends positions
from boot, and follows only once the operator has armed the vehicle (from the ground
station); a disarm ends it. A path completed exits 0 and is not restarted; a failure (the
autopilot not up yet) restarts and waits for the operator again; a run ended by a failsafe
exits 4, and one that completed its path on a live localization whose integrity did not hold
exits 3: the unit neither restarts on these nor takes them for success
(``RestartPreventExitStatus``: the unit shows failed, the journal says why).

Why these settings: ``Restart=on-failure`` with ``RestartSec=5`` (a dongle replugged or an
autopilot rebooting is back within seconds; systemd's start limit stops a loop that fails at
once); SIGTERM is localize's clean stop (recordings finalised, the vehicle left neutral), and
``TimeoutStopSec=20`` gives it time before SIGKILL; ``SupplementaryGroups`` gives the USB
dongle (plugdev), the sound card (audio) and a serial autopilot (dialout) without root;
``Nice=-5`` keeps the real-time stream ahead of other work on a small computer (needs the
unit to start as root, which it does before dropping to ``User``). With ``--follow`` the loop
also runs under ``CPUSchedulingPolicy=rr`` at ``CPUSchedulingPriority=10``: on a loaded computer
(issue 31: two CPU burners beside it) an ordinary process never delays its ticks; the
``CPUSchedulingResetOnFork=true`` keeps its children ordinary, and the live view's thread moves
itself back to ordinary scheduling (ops/priority.py).
"""

from __future__ import annotations

import pwd
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import HippolocError

UNIT_DIR = Path("/etc/systemd/system")
# options the unit's command gets from install-service's own; given again after -- they were
# written twice, and the command took the last
SET_BY_SERVICE = {"--tank": "--tank", "--record": "--record-root", "--mavlink": "--mavlink",
                  "--signing-key": "--signing-key", "--out": "--out", "--live": "(always there)",
                  "--wait-armed": "(always there with --follow)"}


@dataclass
class ServiceOptions:
    tank: Path
    user: str
    record_root: Path | None = None       # recordings go to record_root/{start}
    mavlink: str | None = None
    signing_key: Path | None = None
    out: Path | None = None
    extra: list = field(default_factory=list)   # further `localize` options, as given
    name: str = "hippoloc-localize"
    python: str = sys.executable           # the environment hippoloc is installed in
    follow: Path | None = None             # install the loop on the vehicle: follow this path


def _absolute(path: Path | None, flag: str) -> Path | None:
    if path is None:
        return None
    p = Path(path).expanduser()
    if not p.is_absolute():
        p = p.resolve()
    return p


def localize_command(o: ServiceOptions) -> list[str]:
    """The command the unit runs (checked by the command's own parser before it is written)."""
    if o.follow is not None:
        cmd = [o.python, "-m", "hippoloc", "follow", str(o.follow), "--live", "--wait-armed", "--tank", str(o.tank)]
    else:
        cmd = [o.python, "-m", "hippoloc", "localize", "--live", "--tank", str(o.tank)]
    if o.record_root is not None:
        cmd += ["--record", str(o.record_root / "{start}")]
    if o.mavlink:
        cmd += ["--mavlink", o.mavlink]
    if o.signing_key is not None:
        cmd += ["--signing-key", str(o.signing_key)]
    if o.out is not None:
        cmd += ["--out", str(o.out)]
    return cmd + list(o.extra)


def check_unit_argument(arg: str) -> None:
    """An argument of the unit's command line: no control character (a newline would end the
    ExecStart line and start a directive of its own; systemd.syntax(7) has no escape for it in
    a unit file that shlex's quoting gives)."""
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in arg):
        raise HippolocError(f"{arg!r}: a control character (newline, tab, ...) in the unit's "
                            "command; systemd would read what follows it as a directive of its own")


def _systemd_quote(arg: str) -> str:
    """One ExecStart argument: shell-like quoting, % doubled (systemd's specifier) and $
    doubled: systemd expands $VAR and ${VAR} in ExecStart's arguments itself, quoted or not,
    and "$$" is a literal dollar (systemd.service(5), "Command lines"); a folder named
    "run$HOME" was started as "run/root" (issue 32). WorkingDirectory= expands no variables."""
    return shlex.quote(arg).replace("%", "%%").replace("$", "$$")


def build_unit(o: ServiceOptions) -> str:
    from ..config import load_tank_config
    from ..localization.commands import localize_parser

    o.tank = _absolute(o.tank, "--tank")
    o.record_root = _absolute(o.record_root, "--record-root")
    o.signing_key = _absolute(o.signing_key, "--signing-key")
    o.out = _absolute(o.out, "--out")
    o.follow = _absolute(o.follow, "--follow")
    load_tank_config(o.tank)                      # one line now, not at boot
    if o.follow is not None:
        from ..control.paths import load_path

        load_path(o.follow)
        if not o.mavlink:
            raise HippolocError("--follow commands the vehicle: give --mavlink URL (the autopilot's link)")
        if o.out is not None:
            raise HippolocError("--follow: --out is localize's estimates CSV; follow writes its summary "
                                "(-- --summary-json FILE) and records with --record-root")
    if o.signing_key is not None:
        from ..drivers.mavlink_link import load_signing_key

        load_signing_key(o.signing_key)           # there, 32 bytes, readable by its owner only
    cmd = localize_command(o)
    import contextlib
    import io

    for arg in cmd:
        check_unit_argument(arg)
    for arg in o.extra:
        name = arg.split("=", 1)[0]
        if name in SET_BY_SERVICE:
            raise HippolocError(f"-- {name}: install-service sets it itself (give it as install-service's "
                                f"{SET_BY_SERVICE[name]}); a second one would silently replace the first")
    said = io.StringIO()
    if o.follow is not None:
        from ..control.commands import follow_parser as command_parser, follow_preflight as preflight
    else:
        from ..localization.commands import live_preflight as preflight

        command_parser = localize_parser
    try:
        with contextlib.redirect_stderr(said):
            args = command_parser().parse_args(cmd[3:])   # the command's options, as it will read them
    except SystemExit:
        why = said.getvalue().strip().removeprefix("hippoloc: error: ")
        raise HippolocError(f"the {cmd[3]} options do not parse ({why})") from None
    try:
        preflight(args)                 # what the command checks before it opens anything
    except HippolocError as exc:
        raise HippolocError(f"the unit's command would fail at every start: {exc}") from None
    if not o.name.replace("-", "").replace("_", "").isalnum():
        raise HippolocError(f"--name {o.name!r}: letters, digits, - and _ only")
    workdir = o.record_root or Path(pwd.getpwnam(o.user).pw_dir if _user_exists(o.user) else "/")
    exec_start = " ".join(_systemd_quote(a) for a in cmd)
    workdir = str(workdir).replace("%", "%%")
    title = (f"hippoloc follow {o.follow.name} on arming" if o.follow else "hippoloc live localization"
             ) + f" ({o.tank.name})"
    # a follow ended by a failsafe (control/commands.py FAILSAFE_EXIT) is a failure to report,
    # not one to restart from: the vehicle waits, holding, for the operator
    # (4), and so is one whose live localization's integrity did not hold (3)
    prevent = "RestartPreventExitStatus=3 4\n" if o.follow is not None else ""
    # the loop on the vehicle: round-robin real-time scheduling ahead of every ordinary process
    # (priority 10 of 99: above nothing the kernel needs; the kernel's RT throttling keeps 5 % of
    # each second for the rest should it spin), children not inheriting it; its live view
    # drops back to ordinary scheduling itself (ops/priority.py)
    realtime = ("CPUSchedulingPolicy=rr\nCPUSchedulingPriority=10\nCPUSchedulingResetOnFork=true\n"
                if o.follow is not None else "")
    return f"""# Written by `hippoloc install-service` (docs/raspberry-pi.md). Regenerate rather than edit.
[Unit]
Description={title.replace("%", "%%")}
Wants=network-online.target
After=network-online.target

[Service]
Type=simple
User={o.user}
SupplementaryGroups=plugdev audio dialout
WorkingDirectory={workdir}
ExecStart={exec_start}
Restart=on-failure
RestartSec=5
{prevent}KillSignal=SIGTERM
TimeoutStopSec=20
Nice=-5
{realtime}Environment=PYTHONUNBUFFERED=1

[Install]
WantedBy=multi-user.target
"""


def _user_exists(user: str) -> bool:
    try:
        pwd.getpwnam(user)
        return True
    except KeyError:
        return False


def install(o: ServiceOptions, unit_dir: Path = UNIT_DIR, dry_run: bool = False, log=print) -> Path | None:
    if not _user_exists(o.user):
        raise HippolocError(f"--user {o.user!r}: no such user on this machine")
    text = build_unit(o)
    if dry_run:
        log(text.rstrip("\n"))
        return None
    from ..atomic import write_text_atomic

    unit_dir = Path(unit_dir)
    if not unit_dir.is_dir():
        raise HippolocError("no such directory for the unit (systemd's is /etc/systemd/system)", unit_dir)
    if o.record_root is not None:
        try:
            o.record_root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HippolocError(f"cannot make the recordings directory: {exc.strerror}", o.record_root) from None
    path = unit_dir / f"{o.name}.service"
    write_text_atomic(path, text)
    path.chmod(0o644)
    log(f"wrote {path}; start it now and at every boot with:\n"
        f"  sudo systemctl daemon-reload && sudo systemctl enable --now {o.name}\n"
        f"follow it with: journalctl -u {o.name} -f")
    return path
