"""An output that is a device, a FIFO or a socket (issue 21): a device or FIFO is written in
place and stays what it was, with no temporary beside it; a socket is refused in one line.
(As root, replacing /dev/null by a regular file breaks the machine.)"""

import os
import socket
import stat
import threading

import pytest

from hippoloc.atomic import special_kind, write_json_atomic, write_text_atomic
from hippoloc.cli import main
from hippoloc.errors import HippolocError

from conftest import REPO


def _fifo_with_reader(path):
    """A FIFO at ``path`` and a thread reading it: (what it read, the thread)."""
    os.mkfifo(path)
    got = []

    def read():
        with open(path, "rb") as f:
            got.append(f.read())

    reader = threading.Thread(target=read)
    reader.start()
    return got, reader


def test_a_fifo_output_is_written_in_place_and_stays_a_fifo(tmp_path):
    fifo = tmp_path / "out.json"
    got, reader = _fifo_with_reader(fifo)
    write_json_atomic(fifo, {"a": 1})
    reader.join(timeout=10)
    assert got == [b'{\n  "a": 1\n}\n']
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]      # no temporary beside it


def test_a_failed_write_to_a_fifo_sends_nothing(tmp_path):
    from hippoloc.atomic import atomic_path

    fifo = tmp_path / "out.csv"
    os.mkfifo(fifo)
    with pytest.raises(RuntimeError):
        with atomic_path(fifo) as tmp:
            tmp.write_text("half")
            raise RuntimeError("the run failed")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and list(tmp_path.iterdir()) == [fifo]


@pytest.mark.skipif(os.geteuid() != 0, reason="making a device node needs root (CI runs as root)")
def test_a_device_output_stays_a_device(tmp_path):
    null = tmp_path / "null"
    os.mknod(null, stat.S_IFCHR | 0o666, os.makedev(1, 3))          # what /dev/null is
    assert special_kind(null) == "device"
    write_text_atomic(null, "estimates\n")
    assert stat.S_ISCHR(os.stat(null).st_mode) and list(tmp_path.iterdir()) == [null]


def test_a_socket_output_is_refused_in_one_line(tmp_path, capsys):
    sock_path = tmp_path / "s.csv"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(sock_path))
    try:
        with pytest.raises(HippolocError, match="is a socket"):
            write_text_atomic(sock_path, "x")
        code = main(["replay", str(REPO / "datasets" / "em-rectangle-inside"), "--out", str(sock_path),
                     "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "is a socket" in err[0], err
        assert stat.S_ISSOCK(os.stat(sock_path).st_mode)
    finally:
        s.close()


def test_replay_out_into_a_fifo(tmp_path):
    fifo = tmp_path / "est.csv"
    got, reader = _fifo_with_reader(fifo)
    assert main(["replay", str(REPO / "datasets" / "em-rectangle-inside"), "--out", str(fifo), "--no-progress"]) == 0
    reader.join(timeout=30)
    assert got and got[0].startswith(b"t_s,") and got[0].count(b"\n") > 10
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


@pytest.mark.skipif(os.geteuid() != 0, reason="making a device node needs root (CI runs as root)")
def test_localize_streams_into_a_device_without_a_partial_beside_it(tmp_path):
    null = tmp_path / "null"
    os.mknod(null, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    assert main(["localize", "--source", str(REPO / "datasets" / "em-rectangle-inside"), "--out", str(null)]) == 0
    assert stat.S_ISCHR(os.stat(null).st_mode) and list(tmp_path.iterdir()) == [null]


def _small_filesystem(path):
    """A 64 kB tmpfs at ``path`` (this machine's tests run as root), or None where mounting is
    not allowed."""
    import subprocess

    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(path)], capture_output=True)
    return path if r.returncode == 0 else None


def _nearly_full(d):
    """``d``, a small filesystem (a mount), left with 8 kB free: less than the bundled EM
    replay's 18 kB estimates CSV. The filler is removed again before the listing is checked."""
    import shutil

    if os.path.ismount(d) and not (d / ".filler").exists():
        free = shutil.disk_usage(d).free
        (d / ".filler").write_bytes(b"\0" * max(free - 8192, 0))
    return d


@pytest.mark.parametrize("argv_of, said", [
    (lambda d: ["burst", "--write", str(d / "b.wav"), "--duration", "2"], "cannot write the WAV: no space left"),
    (lambda d: ["simulate", "acoustic", str(d / "ac"), "--duration", "5"], "cannot write the WAV: no space left"),
    (lambda d: ["simulate", "em", str(d / "em")], "em: cannot be written: No space left on device"),
    # issue 32: an output written through atomic_path named the temporary, or no file at all
    (lambda d: ["replay", str(REPO / "datasets" / "em-rectangle-inside"), "--out", str(_nearly_full(d) / "e.csv"),
                "--no-progress"], "e.csv: cannot be written: No space left on device; it is as it was"),
])
def test_a_full_disk_is_one_line_naming_the_output_and_leaves_nothing(tmp_path, capsys, monkeypatch, argv_of, said):
    """libsndfile's "System error." on a full disk was a traceback (burst --write, simulate
    acoustic), simulate em's named no file (issue 21): one line naming the output, and no
    temporary left."""
    import subprocess

    small = _small_filesystem(tmp_path / "small")
    try:
        if small is None:            # no mount here: the disk made full the way libsndfile reports it
            if argv_of(tmp_path)[:2] == ["simulate", "em"] or argv_of(tmp_path)[0] == "replay":
                pytest.skip("a full disk for numpy's writes needs a small filesystem (mount refused here)")
            import shutil

            import soundfile

            def full(*a, **k):
                raise soundfile.LibsndfileError(0, prefix="System error.")
            monkeypatch.setattr(soundfile, "write", full)
            monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(64 << 10, 64 << 10, 0))
            small = tmp_path / "small"
        assert main(argv_of(small)) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err
        assert str(small) in err[0] and ".tmp" not in err[0]
        (small / ".filler").unlink(missing_ok=True)
        assert list(small.iterdir()) == []
    finally:
        subprocess.run(["umount", str(tmp_path / "small")], capture_output=True)


def test_a_fifo_nobody_reads_is_one_line_not_a_hang(tmp_path, capsys, monkeypatch):
    """A FIFO planted at an output's name blocked the run forever at its final write (issue
    32): without a reader it is one line after the wait for one (shortened here), and nothing
    else is left; the FIFO stays a FIFO. With a reader it is written (tests above)."""
    import hippoloc.atomic as atomic

    monkeypatch.setattr(atomic, "FIFO_READER_WAIT_S", 0.3)
    fifo = tmp_path / "s.json"
    os.mkfifo(fifo)
    code = main(["replay", str(REPO / "datasets" / "em-rectangle-inside"), "--summary-json", str(fifo),
                 "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is a FIFO that nobody reads" in err[0] and "s.json" in err[0], err
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and list(tmp_path.iterdir()) == [fifo]


def test_a_fifo_whose_reader_comes_late_is_written(tmp_path):
    """The other side of the wait: a reader that opens the FIFO 0.2 s after the write begins."""
    import time

    from hippoloc.atomic import open_in_place

    fifo = tmp_path / "late"
    os.mkfifo(fifo)
    got = []

    def read():
        time.sleep(0.2)
        with open(fifo, "rb") as f:
            got.append(f.read())

    reader = threading.Thread(target=read)
    reader.start()
    with open_in_place(fifo, "wb", reader_wait_s=5.0) as f:
        f.write(b"estimates\n")
    reader.join(timeout=10)
    assert got == [b"estimates\n"]


@pytest.mark.parametrize("length", [200, 236, 255])
def test_an_output_name_up_to_name_max_is_written(tmp_path, length):
    """An output name of 236-255 bytes (legal) failed: the temporary's name beside it was longer
    than 255 bytes (issue 32). The temporary's prefix is cut and made unique by a digest."""
    from hippoloc.atomic import partial_path, sweep_stale

    name = ("e" * (length - 4)) + ".csv"
    out = tmp_path / name
    assert main(["replay", str(REPO / "datasets" / "em-rectangle-inside"), "--out", str(out), "--no-progress"]) == 0
    assert out.read_text().startswith("t_s,") and [p.name for p in tmp_path.iterdir()] == [name]
    assert len(partial_path(out).name.encode()) <= 255
    assert sweep_stale(out) == []


def test_two_long_names_keep_their_own_temporaries(tmp_path):
    """The other side of the cut: two names that share their first 220 bytes get different
    temporaries (a stale one of one is never taken for the other's)."""
    from hippoloc.atomic import _temporary_prefix

    a, b = tmp_path / ("x" * 240 + "a.csv"), tmp_path / ("x" * 240 + "b.csv")
    assert _temporary_prefix(a) != _temporary_prefix(b)
    assert len(_temporary_prefix(a).encode()) + 24 <= 255
    short = tmp_path / "e.csv"
    assert _temporary_prefix(short) == ".e.csv."


def test_a_live_record_refused_on_a_full_disk_leaves_nothing(tmp_path, capsys):
    """`localize --live --record` refused at its start on a full disk left rec/ with empty
    recording files (a 0-byte audio.wav, issue 32): one line naming the folder, and what the
    start made is gone."""
    import subprocess

    small = _small_filesystem(tmp_path / "small")
    if small is None:
        pytest.skip("a full disk needs a small filesystem (mount refused here)")
    try:
        import shutil

        (small / ".filler").write_bytes(b"\0" * max(shutil.disk_usage(small).free - 512, 0))
        ds = REPO / "datasets" / "acoustic-reverb-water"
        rec = small / "rec" / "run1"
        code = main(["localize", "--live", "--tank", str(ds / "tank.toml"), "--fake-mic", str(ds),
                     "--duration", "1", "--record", str(rec)])
        err = capsys.readouterr().err.strip().splitlines()
        errors = [ln for ln in err if ln.startswith("hippoloc: error:")]    # (an info line on the rate before)
        assert code == 2 and len(errors) == 1 and "cannot record there" in errors[0] and str(rec) in errors[0], err
        assert sorted(p.name for p in small.iterdir()) == [".filler"]
    finally:
        subprocess.run(["umount", str(tmp_path / "small")], capture_output=True)


@pytest.mark.parametrize("fails", [False, True])
def test_a_folder_link_swapped_mid_write_leaves_no_temporary(tmp_path, fails):
    """A symbolic link on the way to an output, swapped to a dataset while the output is
    written, left a .tmp inside the dataset (issue 32, once in 28 fuzzed runs). The folder is
    pinned when the write starts: the output lands where the link pointed then, or, when the
    write fails, nothing is left anywhere; the dataset the link points to now is untouched."""
    from hippoloc.atomic import atomic_path

    first, dataset = tmp_path / "first", tmp_path / "dataset"
    first.mkdir()
    dataset.mkdir()
    (dataset / "dataset.toml").write_text("x")
    link = tmp_path / "out"
    link.symlink_to(first)
    try:
        with atomic_path(link / "est.csv") as tmp:
            tmp.write_text("t_s\n")
            link.unlink()
            link.symlink_to(dataset)               # the race, at its worst moment
            if fails:
                raise RuntimeError("the run failed")
    except RuntimeError:
        assert fails
    assert sorted(p.name for p in dataset.iterdir()) == ["dataset.toml"]
    assert sorted(p.name for p in first.iterdir()) == ([] if fails else ["est.csv"])


def test_a_working_directory_deeper_than_path_max(tmp_path):
    """A working directory deeper than PATH_MAX (issue 32): relative outputs are written there
    (replay, localize); where a library needs the absolute path (SigMF's numpy.memmap resolves
    it: simulate em), one line naming the output, never the /proc path of the pinned folder."""
    import subprocess
    import sys

    script = f"""
import os, sys
os.chdir({str(tmp_path)!r})
for _ in range(24):                       # 24 x 201 bytes: beyond PATH_MAX (4096)
    os.makedirs("d" * 200, exist_ok=True)
    os.chdir("d" * 200)
from hippoloc.cli import main
ds = {str(REPO / "datasets" / "em-rectangle-inside")!r}
codes = [main(["replay", ds, "--out", "e.csv", "--no-progress"]), main(["localize", "--source", ds, "--out", "l.csv"]),
         main(["simulate", "em", "simds", "--scenario", "static", "--rate-hz", "1"])]
print("CODES", codes, os.path.getsize("e.csv") > 100, os.path.getsize("l.csv") > 100, os.path.exists("simds"))
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert "CODES [0, 0, 2] True True False" in r.stdout, (r.stdout, r.stderr[-2000:])
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("hippoloc: error:")]
    assert len(errors) == 1 and errors[0].startswith("hippoloc: error: simds: cannot be written"), errors
    assert "/proc/" not in r.stderr
