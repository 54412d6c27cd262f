"""Scheduling priority per thread, where the OS allows it (issue 31: the loop under load).

A control loop that shares a small computer with other work (a Pi running other services, two
CPU burners in the test) must get the processor first when it wakes: the loop's thread, the
MAVLink reader and the live inputs are *urgent*; the live view, the recorders' flushes and a
rehearsal's signal synthesizers are work that can wait (*deferred*). On Linux each thread is a
task with a nice value of its own (setpriority(2) on the thread id; sched(7): "the nice value
is a per-thread attribute"), so both are set per thread:

- urgent: nice URGENT_NICE. Lowering a nice value needs CAP_SYS_NICE (or RLIMIT_NICE): a service
  started by systemd has it from its unit (install-service writes Nice= and
  CPUSchedulingPolicy=, ops/service.py); a user's shell usually has not, and then the thread
  keeps its nice and nothing is said beyond the returned False (the run is the same, only less
  protected against other work);
- deferred: nice DEFERRED_NICE above the process's: always allowed (raising a nice value needs
  no privilege).

Anything but Linux: nothing is changed (macOS has no per-thread nice: setpriority there would
move the whole process).
"""

from __future__ import annotations

import os
import sys
import threading

URGENT_NICE = -5          # as the service's Nice=-5: ahead of ordinary work, behind the kernel's own
DEFERRED_NICE = 10        # a nice-10 thread gets ~1/10 of a nice-0 thread's share of a busy core


def _set_thread_nice(value: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), value)
        return True
    except (PermissionError, OSError):
        return False


def urgent_thread() -> bool:
    """This thread ahead of ordinary work (nice URGENT_NICE, never above its current
    priority); True when the OS allowed it."""
    if not sys.platform.startswith("linux"):
        return False
    current = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    if current <= URGENT_NICE:
        return True
    return _set_thread_nice(URGENT_NICE)


def deferred_thread() -> bool:
    """This thread behind the process's other threads (DEFERRED_NICE above the process's
    nice, and ordinary scheduling under a real-time process: a leaving of SCHED_RR/FIFO for
    SCHED_OTHER is allowed to any thread, sched(7)); True when set."""
    if not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (PermissionError, OSError):
            pass
    return _set_thread_nice(min(os.getpriority(os.PRIO_PROCESS, os.getpid()) + DEFERRED_NICE, 19))


class Urgent:
    """``with Urgent():`` this thread urgent for the block, its nice restored after (the loop's
    thread is the caller's: a test or a command that goes on after the loop)."""

    def __enter__(self) -> bool:
        self._before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) \
            if sys.platform.startswith("linux") else None
        return urgent_thread()

    def __exit__(self, *exc) -> None:
        if self._before is not None:
            _set_thread_nice(self._before)   # back up needs no privilege; down was allowed before
