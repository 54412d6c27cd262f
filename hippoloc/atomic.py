"""Write outputs under a temporary name and rename them when complete.

A crash or an error half-way leaves the previous file (or nothing) in place, never a
half-written output.
"""

from __future__ import annotations

import contextlib
import os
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
    # the writer's PID in the name: a run killed outright (kill -9, a power cut) cannot remove
    # its temporary, the next write of the same output does (sweep_stale)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.{os.getpid()}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()
    try:
        yield tmp
        if final.is_dir() and not tmp.is_dir():
            # os.replace would not, but an empty directory must never silently become a file
            from .errors import HippolocError

            raise HippolocError("is a directory, give a file name", final)
        os.replace(tmp, final) if not final.is_dir() else _replace_dir(tmp, final)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
        raise


@contextlib.contextmanager
def _through_temporary(final: Path) -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="hippoloc-out."))
    tmp = d / final.name
    try:
        yield tmp
        if tmp.is_dir():
            from .errors import HippolocError

            raise HippolocError(f"is a {special_kind(final)}: a directory output cannot be written there", final)
        with open(tmp, "rb") as src, open(final, "wb") as dst:     # in place: no rename
            shutil.copyfileobj(src, dst)
    finally:
        shutil.rmtree(d, ignore_errors=True)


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
    prefix = f".{final.name}."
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
