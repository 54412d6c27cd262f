"""ops/writer_lock.py with two real processes: a folder another process writes is refused at
once with one line naming it and the holder's pid; it is free again the moment the holder
ends, however it ends (here SIGKILL: the kernel drops a flock with its last descriptor)."""

import signal
import subprocess
import sys
import time

import pytest

from hippoloc.errors import HippolocError
from hippoloc.ops.writer_lock import WriterLock, one_writer

HOLD = "import sys, time; from hippoloc.ops.writer_lock import WriterLock; WriterLock(sys.argv[1], 'x'); " \
       "print('held', flush=True); time.sleep(60)"


def test_a_folder_held_by_another_process_is_refused_and_freed_by_its_end(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(HippolocError) as exc:
            WriterLock(tmp_path, "a sweep")
        msg = str(exc.value)
        assert msg.count("\n") == 0 and f"a sweep is being written here by pid {holder.pid}" in msg
        assert str(tmp_path) in msg and "nothing was changed" in msg
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    deadline = time.monotonic() + 5
    while True:                      # the kernel releases it with the process
        try:
            with one_writer(tmp_path, "a sweep"):
                break
        except HippolocError:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    assert list(tmp_path.iterdir()) == []          # nothing written into the folder for it


def test_one_process_releases_and_takes_again(tmp_path):
    with one_writer(tmp_path, "a campaign"):
        pass
    lock = WriterLock(tmp_path, "a campaign")
    lock.close()
    lock.close()                                   # closing twice is harmless
    with one_writer(tmp_path, "a campaign"):
        pass
