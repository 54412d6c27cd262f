"""The ``hippoloc`` command: collects the commands each package registers beside its code
(``COMMANDS`` in its ``commands`` module: the parser of each, whose ``func`` runs it) and runs
the one asked for, with every failure in one line."""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .commandline import OneLineParser, check_declared_outputs, classify_path_options, numeric_warnings_held
from .errors import HippolocError
from .launch import interrupted

# the packages whose commands these are, in the order `hippoloc --help` lists them
ORDER = [("simulate", "simulation"), ("burst", "acoustic"), ("replay", "localization"), ("crlb", "em"),
         ("calibrate", "calibration"), ("localize", "localization"), ("vehicle-sim", "ops"),
         ("autopilot", "ops"), ("command", "control"), ("track", "control"), ("follow", "control"),
         ("explore", "explore"), ("rss", "em"), ("spectrum", "em"), ("check", None),
         ("install-service", "ops"), ("doctor", "ops")]


def command_parsers():
    """{command: the function adding its parser}, from each package's commands module."""
    from importlib import import_module

    out = {}
    for name, package in ORDER:
        module = import_module(f"hippoloc.{package}.commands" if package else "hippoloc.commandline")
        out[name] = module.COMMANDS[name]
    return out


def parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = OneLineParser(
        prog="hippoloc", formatter_class=fmt,
        description="Localization toolkit for micro underwater vehicles: simulate, replay and "
                    "bound EM (RSS) localization in a tank.",
        epilog="quickstart:\n  hippoloc replay datasets/em-rectangle-inside --plot replay.png\n\n"
               "Run 'hippoloc COMMAND --help' for each command. Formats: docs/.")
    p.add_argument("--version", action="version", version=f"hippoloc {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for add in command_parsers().values():
        add(sub, fmt)
    classify_path_options(p)          # the output policy, by construction (commandline.py)
    return p


ERROR_MAX_CHARS = 600


def one_line(message: str) -> str:
    """An error as one line a person reads: newlines shown as \\n (a value read from a file may
    hold them), and a message over ERROR_MAX_CHARS cut in its middle, where a value it quotes
    is (a 200 kB mission value was echoed whole)."""
    message = message.replace("\r", "\\r").replace("\n", "\\n")
    if len(message) <= ERROR_MAX_CHARS:
        return message
    head, tail = ERROR_MAX_CHARS * 2 // 3, ERROR_MAX_CHARS // 3
    return f"{message[:head]} ...[{len(message) - head - tail} characters]... {message[-tail:]}"


# A module an extra installs -> the extra (pyproject.toml): one line naming what to install
# where a command reaches a library that is not there (python-can and dask were tracebacks)
EXTRAS = {"can": ("python-can", "can"), "dask": ("dask", "campaign"), "distributed": ("dask", "campaign"),
          "pymavlink": ("pymavlink", "mavlink"), "rtlsdr": ("pyrtlsdr", "sdr"), "sounddevice": ("sounddevice", "audio"),
          "aiohttp": ("aiohttp", "web"), "serial": ("pyserial", "sensors"), "smbus2": ("smbus2", "sensors")}


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:         # in the command, or while its modules import or it parses
        return interrupted()


def _main(argv: list[str] | None) -> int:
    from .localization.live import sigterm_as_interrupt

    args = parser().parse_args(argv)
    try:
        # SIGTERM (a service manager, `kill`) takes Ctrl-C's way out: outputs finished or
        # removed, the vehicle left neutral
        with sigterm_as_interrupt(), numeric_warnings_held():
            check_declared_outputs(args)
            return args.func(args)
    except HippolocError as exc:
        print(f"hippoloc: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:
        # what the system refused wherever it was not caught nearer: a full disk (ENOSPC), a
        # permission, a directory where a file belongs, a name too long
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"hippoloc: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        top = (exc.name or "").split(".")[0]
        if top not in EXTRAS:
            raise                          # not an extra: a fault of hippoloc's own, shown whole
        package, extra = EXTRAS[top]
        words = [args.command] + [v for k, v in vars(args).items() if k.endswith("_command") and isinstance(v, str)]
        print(f"hippoloc: error: {' '.join(words)} needs {package}, which is not installed: "
              f"pip install 'hippoloc[{extra}]'", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"hippoloc: error: out of memory ({memory_limit_said()})", file=sys.stderr)
        return 2


def memory_limit_said() -> str:
    """Why memory ran out, as far as this process can tell: its own address-space limit
    (ulimit -v, RLIMIT_AS) or its control group's (a service's MemoryMax=, a container's), when
    one is set, else the machine (issue 32: a limit of the process was blamed on the machine)."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        return f"this process may use {soft / 2 ** 20:.0f} MiB of address space (ulimit -v); raise the limit"
    try:
        with open("/proc/self/cgroup") as f:
            group = next((ln.strip().split(":", 2)[2] for ln in f if ln.startswith("0::")), None)
        if group is not None:
            with open(f"/sys/fs/cgroup{group}/memory.max") as f:
                limit = f.read().strip()
            if limit != "max":
                return (f"this process's control group may use {int(limit) / 2 ** 20:.0f} MiB "
                        "(a service's MemoryMax=, a container's limit); raise the limit")
    except (OSError, ValueError, IndexError):
        pass
    return "a request far larger than this machine holds"
