"""One writer per output folder: a sweep directory, a campaign's folder, a live recording.

Two `calibrate --sweep ... --out swc` at once (a sweep restarted while the first still ran)
both exited 0 with every point recorded twice, and the dataset was then refused by replay
(issue 32). A run that appends to a folder holds an exclusive advisory lock on the folder
itself (flock(2) on its directory descriptor) for as long as it writes:

- nothing is written into the folder for the lock (no lock file to leave behind or to race
  over), and the kernel releases it when the process ends however it ends (SIGKILL, a crash);
- a second writer is refused at once, before it changes anything, with one line naming the
  folder and the holder: its pid and command line, found in /proc/locks by the folder's
  device and inode (Linux; elsewhere "another process").

Readers (replay of a sweep in progress) do not lock and are not blocked.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from ..errors import HippolocError


def _holder(path: Path) -> str:
    """Who holds the flock on ``path``: 'pid N (command)', or 'another process'."""
    try:
        st = os.stat(path)
        key = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
        with open("/proc/locks") as f:
            for line in f:
                parts = line.split()
                # "1: FLOCK  ADVISORY  WRITE 12345 08:01:1234567 0 EOF"
                if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == key and parts[4].isdigit():
                    pid = int(parts[4])
                    try:
                        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                    except OSError:
                        cmd = ""
                    return f"pid {pid}" + (f" ({cmd.strip()[:160]})" if cmd.strip() else "")
    except OSError:
        pass
    return "another process"


class WriterLock:
    """This process is the only writer of ``folder`` (an existing directory) until ``close()``;
    else one HippolocError naming the folder, ``what`` is being written and who writes it."""

    def __init__(self, folder: str | Path, what: str):
        import fcntl

        self.folder = Path(folder)
        self._fd = os.open(self.folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            raise HippolocError(f"{what} is being written here by {_holder(self.folder)}: wait for it to "
                                "end or stop it; nothing was changed", self.folder) from None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)          # releases the lock
            self._fd = None


@contextlib.contextmanager
def one_writer(folder: str | Path, what: str):
    """``with one_writer(folder, what):`` a WriterLock held for the block."""
    lock = WriterLock(folder, what)
    try:
        yield lock
    finally:
        lock.close()
