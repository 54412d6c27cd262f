"""The autopilot's clock on this machine's (drivers/mavlink_link.StreamClock): a message read
late carries the time it was sent, so a starved reader's backlog is not taken for fresh data."""

import pytest

from hippoloc.drivers.mavlink_link import StreamClock


def test_messages_read_in_step_are_as_fresh_as_the_link_and_a_backlog_is_as_old_as_it_is():
    c = StreamClock()
    assert c.sent_at(100.005, 10_000) == pytest.approx(100.005)       # the first sets the offset
    assert c.latest(100.030) == pytest.approx(100.030)                # an unstamped one in step
    assert c.sent_at(101.006, 11_000) == pytest.approx(101.005)       # 1 ms more latency: the least kept
    # read 1.0 s after it was sent (a socket's backlog behind a starved reader)
    assert c.sent_at(102.505, 11_500) == pytest.approx(101.505, abs=1e-3)
    assert c.latest(102.506) == pytest.approx(101.506, abs=1e-3)      # SIM_STATE right behind it


def test_the_offset_follows_a_slower_autopilot_clock_and_starts_anew_after_a_reboot():
    c = StreamClock()
    c.sent_at(0.0, 0)
    # the autopilot's clock 50 ppm slow over 1000 s: within DRIFT, the stamps keep up
    assert c.sent_at(1000.0, 999_950) == pytest.approx(1000.0, abs=1e-6)
    # 300 ppm slow is beyond DRIFT: the stamps fall behind by the excess, and say so
    c2 = StreamClock()
    c2.sent_at(0.0, 0)
    assert c2.sent_at(1000.0, 999_700) == pytest.approx(1000.0 - 0.2, abs=1e-6)
    # a reboot (time_boot back to 0.5 s) is a new clock, not a message 999 s old
    assert c.sent_at(1010.0, 500) == pytest.approx(1010.0)
