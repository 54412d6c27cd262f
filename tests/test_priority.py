"""Per-thread scheduling priority (ops/priority.py): urgent where the OS allows, restored after;
deferred always; other threads untouched."""

import os
import sys
import threading

import pytest

from hippoloc.ops.priority import DEFERRED_NICE, URGENT_NICE, Urgent, deferred_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")


def _nice() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def _in_thread(fn):
    out = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def test_urgent_is_this_thread_only_and_restored_after():
    def run():
        before = _nice()
        with Urgent() as allowed:
            during = _nice()
            sibling = _in_thread(lambda: (_nice()))    # started inside: inherits the urgency
        return before, allowed, during, sibling, _nice()

    before, allowed, during, sibling, after = _in_thread(run)
    main = _nice()
    # allowed where this process may lower a nice value (root, CAP_SYS_NICE); else untouched
    assert during == (min(before, URGENT_NICE) if allowed else before)
    assert sibling == during and after == before and main == before


def test_a_deferred_thread_is_behind_the_process_and_the_process_is_not():
    process = os.getpriority(os.PRIO_PROCESS, os.getpid())
    assert _in_thread(lambda: (deferred_thread(), _nice())) == (True, min(process + DEFERRED_NICE, 19))
    assert os.getpriority(os.PRIO_PROCESS, os.getpid()) == process


def test_a_deferred_thread_leaves_real_time_scheduling():
    def run():
        tid = threading.get_native_id()
        try:
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(10))
        except PermissionError:
            return None
        deferred_thread()
        return os.sched_getscheduler(tid)

    got = _in_thread(run)
    if got is None:
        pytest.skip("this process may not set real-time scheduling (not root, no CAP_SYS_NICE)")
    assert got == os.SCHED_OTHER
