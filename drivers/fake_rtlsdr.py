"""A stand-in for a pyrtlsdr device that plays recorded cu8 buffers at real-time pace, for
tests and rehearsals without a dongle: ``read_bytes(n)`` returns the next n bytes of the
recording when they would have arrived. Faults: ``drop_every`` (every k-th buffer is lost, as
USB overruns lose them: time passes, no data) and ``unplug_after`` (reads fail after that many
buffers, once; the next open works again)."""

from __future__ import annotations

import time

import numpy as np


class FakeRtlSdr:
    def __init__(self, data_cu8: np.ndarray, sample_rate_hz: float, drop_every: int | None = None,
                 unplug_after: int | None = None, state: dict | None = None):
        self.data = np.ascontiguousarray(data_cu8, np.uint8)
        self.fs = float(sample_rate_hz)
        self.drop_every = drop_every
        self.unplug_after = unplug_after
        self.state = state if state is not None else {"pos": 0, "reads": 0, "unplugged": False}
        self._t_next = None

    def read_bytes(self, n: int) -> bytes:
        st = self.state
        while True:
            if self._t_next is None:
                self._t_next = time.monotonic()
            self._t_next += (n // 2) / self.fs
            delay = self._t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            st["reads"] += 1
            if self.unplug_after is not None and not st["unplugged"] and st["reads"] > self.unplug_after:
                st["unplugged"] = True
                raise OSError("LIBUSB_ERROR_NO_DEVICE (fake unplug)")
            start = st["pos"]
            st["pos"] = (start + n) % max(self.data.size - n, 1)
            if self.drop_every and st["reads"] % self.drop_every == 0:
                continue                       # lost on the way: time passed, no data
            return self.data[start:start + n]   # a view: the recording is never modified, and
                                                # the source copies what it keeps

    def close(self) -> None:
        pass
