"""Write outputs under a temporary name and rename them when complete.

A crash or an error half-way leaves the previous file (or nothing) in place, never a
half-written output.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def special_kind(path: str | Path) -> str | None:
    """What ``path`` is when it is not a regular file, a directory or nothing: "device" (a
    character or block device: /dev/null, a serial port), "FIFO" or "socket"; through links."""
    import stat

    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    if stat.S_ISFIFO(mode):
        return "FIFO"
    if stat.S_ISSOCK(mode):
        return "socket"
    return None


def check_special_output(final: str | Path) -> str | None:
    """A special file as an output: a device or FIFO is written in place (streamed, never
    replaced: as root, replacing /dev/null by a regular file breaks the machine); a socket is
    refused in one line. Returns the kind, or None for an ordinary output."""
    kind = special_kind(final)
    if kind == "socket":
        from .errors import HippolocError

        raise HippolocError("is a socket, not a file an output can be written to", final)
    return kind


FIFO_READER_WAIT_S = 10.0


def open_in_place(final: str | Path, mode: str = "wb", reader_wait_s: float | None = None, **kwargs):
    """A device or FIFO output opened to be written in place. A FIFO that nobody reads made
    the run hang forever at its write (issue 32): it is opened without blocking, which fails
    (ENXIO) while no reader has it open; tried again for ``reader_wait_s`` (default
    FIFO_READER_WAIT_S: a reader started beside the run, `cat fifo &`, has opened it long
    before), then one error line. With a reader it is written as a FIFO is (blocking writes,
    nothing dropped)."""
    import errno
    import time

    if special_kind(final) != "FIFO":
        return open(final, mode, **kwargs)
    deadline = time.monotonic() + (FIFO_READER_WAIT_S if reader_wait_s is None else reader_wait_s)
    while True:
        try:
            fd = os.open(final, os.O_WRONLY | os.O_NONBLOCK)
            break
        except OSError as exc:
            if exc.errno != errno.ENXIO:
                raise
            if time.monotonic() >= deadline:
                from .errors import HippolocError

                raise HippolocError("is a FIFO that nobody reads: start its reader first, or give a file name",
                                    final) from None
            time.sleep(0.05)
    os.set_blocking(fd, True)
    return os.fdopen(fd, mode, **kwargs)


@contextlib.contextmanager
def atomic_path(final: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; rename it to ``final`` on success.

    On an exception the temporary file or directory is removed and ``final`` is untouched.
    Where ``final`` is a device or a FIFO (check_special_output), the temporary is made in the
    system's temporary directory, not beside the device, and on success its bytes are written
    into ``final`` in place, which stays what it was; on an exception nothing reaches it.
    """
    final = Path(final)
    if check_special_output(final):
        with _through_temporary(final) as tmp:
            yield tmp
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(final)
    with _pinned_directory(final.parent) as folder:
        here = folder / final.name          # the output, in the folder as it was when opened
        # the writer's PID in the name: a run killed outright (kill -9, a power cut) cannot
        # remove its temporary, the next write of the same output does (sweep_stale)
        fd, tmp_name = tempfile.mkstemp(prefix=f"{_temporary_prefix(final)}{os.getpid()}.", suffix=".tmp",
                                        dir=folder)
        os.close(fd)
        tmp = Path(tmp_name)
        tmp.unlink()
        try:
            yield tmp
            if here.is_dir() and not tmp.is_dir():
                # os.replace would not, but an empty directory must never silently become a file
                from .errors import HippolocError

                raise HippolocError("is a directory, give a file name", final)
            os.replace(tmp, here) if not here.is_dir() else _replace_dir(tmp, here)
        except BaseException as exc:
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            elif tmp.exists():
                tmp.unlink()
            if isinstance(exc, OSError) and _about_the_temporary(exc, tmp):
                # the system's refusal (a full disk, a quota) named the temporary or no file at
                # all: the user gave the output's name (issue 32: 12 of 16 full-disk errors
                # named none)
                from .errors import HippolocError

                raise HippolocError(f"cannot be written: {exc.strerror or exc}; it is as it was", final) from None
            raise


@contextlib.contextmanager
def _pinned_directory(folder: Path) -> Iterator[Path]:
    """``folder`` as opened now, for the whole write: on Linux its descriptor's /proc/self/fd
    path, which stays that directory when a symbolic link on the way to it is swapped (a
    link race on an output's folder made the temporary in one directory and looked for it in
    another, leaving a .tmp inside a dataset once in 28 runs, issue 32); elsewhere the path."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        yield folder
        return
    try:
        pinned = Path(f"/proc/self/fd/{fd}")
        yield pinned if pinned.is_dir() else folder
    finally:
        os.close(fd)


def _about_the_temporary(exc: OSError, tmp: Path) -> bool:
    """The error names the temporary, the pinned folder (as /proc/self/fd/N or /proc/PID/fd/N:
    a library that resolves the path reports it so), or no file at all."""
    names = {str(n) for n in (exc.filename, getattr(exc, "filename2", None)) if n is not None}
    return not names or any(n.startswith(str(tmp)) or re.match(r"/proc/(self|\d+)/fd/\d+", n) for n in names)


@contextlib.contextmanager
def _through_temporary(final: Path) -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="hippoloc-out."))
    tmp = d / final.name
    try:
        yield tmp
        if tmp.is_dir():
            from .errors import HippolocError

            raise HippolocError(f"is a {special_kind(final)}: a directory output cannot be written there", final)
        with open(tmp, "rb") as src, open_in_place(final, "wb") as dst:     # in place: no rename
            shutil.copyfileobj(src, dst)
    finally:
        shutil.rmtree(d, ignore_errors=True)


# A temporary's name is ".<output's name>.<pid>.<8 random>.tmp": 22 bytes beside the name at
# most (a 7-digit pid), which a name of 234-255 bytes (legal) pushed past NAME_MAX (issue 32)
NAME_MAX_BYTES = 255
TEMPORARY_EXTRA_BYTES = 24


def _temporary_prefix(final: Path) -> str:
    """".<name>." for the temporaries of ``final``; for a name too long to carry the rest, its
    first bytes and a digest of the whole, so that the temporary of each output stays its own."""
    name = final.name
    if len(f".{name}.".encode()) + TEMPORARY_EXTRA_BYTES <= NAME_MAX_BYTES:
        return f".{name}."
    import hashlib

    digest = hashlib.sha1(name.encode()).hexdigest()[:12]
    keep = name.encode()[: NAME_MAX_BYTES - TEMPORARY_EXTRA_BYTES - len(digest) - 4].decode(errors="ignore")
    return f".{keep}~{digest}."


def partial_path(final: Path) -> Path:
    """Where a streamed output grows until its run ends normally: "<name>.partial" beside it,
    or, for a name too long for that, its first bytes and a digest of the whole."""
    final = Path(final)
    if len(final.name.encode()) + len(".partial") <= NAME_MAX_BYTES:
        return final.with_name(final.name + ".partial")
    return final.with_name(_temporary_prefix(final)[1:-1] + ".partial")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:          # another user's process: alive
        return True
    return True


def sweep_stale(final: str | Path) -> list[Path]:
    """Remove the temporaries of ``final`` left by writers that are gone (killed before they
    could clean up); a live writer's are left alone. Returns what was removed."""
    import glob

    final = Path(final)
    prefix = _temporary_prefix(final)
    removed = []
    for p in final.parent.glob(glob.escape(prefix) + "*.tmp"):
        pid_text = p.name[len(prefix):].split(".", 1)[0]
        if not pid_text.isdigit() or int(pid_text) == os.getpid() or _pid_alive(int(pid_text)):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _replace_dir(tmp: Path, final: Path) -> None:
    # os.replace cannot overwrite a non-empty directory; callers refuse non-empty targets
    # before they start, so an existing one here is empty.
    final.rmdir()
    os.replace(tmp, final)


def write_text_atomic(final: str | Path, text: str) -> None:
    with atomic_path(final) as tmp:
        tmp.write_text(text)


def json_safe(obj):
    """``obj`` with every NaN or infinite float as None: JSON has neither, and Python's
    json module would write the non-standard NaN/Infinity that other readers refuse. A figure
    that does not exist (a crossing time never reached, a distance with one vehicle) is null."""
    import math

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "item") and hasattr(obj, "dtype"):     # numpy scalars
        return json_safe(obj.item())
    return obj


def write_json_atomic(final: str | Path, obj) -> None:
    """``obj`` as indented JSON (non-finite numbers as null), written atomically."""
    import json

    write_text_atomic(final, json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")
