"""The program's entry (the ``hippoloc`` script and ``python -m hippoloc``): hippoloc.cli and
the commands' modules take seconds to import on a Pi (numpy, scipy), and Ctrl-C in that time
printed a KeyboardInterrupt traceback (issue 32). Here nothing is imported before the guard."""

import sys


def interrupted() -> int:
    """Ctrl-C (or SIGTERM, as hippoloc.cli takes it) anywhere in a run: one line, status 130."""
    print("hippoloc: interrupted", file=sys.stderr)
    return 130


def main() -> int:
    try:
        from .cli import main as run
    except KeyboardInterrupt:
        return interrupted()
    return run()
