"""Live I/Q from an RTL-SDR (pyrtlsdr with pyrtlsdrlib, imported lazily), as IQBlocks.

The dongle is configured from the tank config's [em.receiver]: centre frequency, sample rate,
ppm correction and a manual gain (RSS needs a fixed gain, so AGC stays off). A reader thread
fills a bounded queue with raw cu8 buffers; a buffer that does not fit is counted and dropped
(the queue never grows), and buffers the dongle itself lost are found by comparing the samples
received with the time that passed, and show up as a gap (a new capture) in the time stamps.
That comparison takes the smallest shortfall over the last ``LOSS_WINDOW`` reads: a late read
(the reader thread was not scheduled for a while) is followed by reads that return at once
from the dongle's buffers, so it leaves no lasting shortfall, while a lost buffer does. (The
blocks read between a loss and its detection carry time stamps early by the lost time.) An
unplugged dongle (a read that fails) is reported in one line and reopened with back-off.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..config import EMReceiver
from ..errors import HippolocError
from ..iq.blocks import IQBlock

LOSS_WINDOW = 8     # reads over which a shortfall of samples must last to count as lost buffers


def open_rtlsdr(receiver: EMReceiver):
    """A configured pyrtlsdr device."""
    try:
        from rtlsdr import RtlSdr
    except Exception as exc:  # ImportError, or librtlsdr missing (OSError/AttributeError)
        raise HippolocError(f"pyrtlsdr is not usable ({exc}): pip install 'hippoloc[sdr]'") from None
    dev = RtlSdr()
    dev.sample_rate = receiver.sample_rate_hz
    dev.center_freq = receiver.center_frequency_hz
    if receiver.ppm_correction:
        dev.freq_correction = int(round(receiver.ppm_correction))
    dev.gain = receiver.gain_db       # a number: pyrtlsdr sets the tuner's manual gain mode
    dev.set_agc_mode(False)           # and the RTL2832's digital AGC off (RSS needs a fixed gain)
    return dev


@dataclass
class SourceStats:
    blocks: int = 0
    dropped_blocks: int = 0      # lost by the dongle/USB (found from timing) or by the queue
    reconnects: int = 0


@dataclass
class RtlSdrSource:
    receiver: EMReceiver
    block_samples: int
    device_factory: object = None           # () -> device with read_bytes(n) and close()
    backoff_s: tuple = (0.5, 1.0, 2.0, 4.0, 8.0)
    max_retries: int = 8
    queue_blocks: int = 64
    log: object = print
    clock_origin: float | None = None     # time.monotonic() that t = 0 refers to (shared with audio)
    stats: SourceStats = field(default_factory=SourceStats)

    def __post_init__(self):
        self.fs = self.receiver.sample_rate_hz
        self.fc = self.receiver.center_frequency_hz
        self._q: queue.Queue = queue.Queue(maxsize=self.queue_blocks)
        self._stop = threading.Event()
        self._error: Exception | None = None
        factory = self.device_factory or (lambda: open_rtlsdr(self.receiver))
        self._open = factory

    def stop(self) -> None:
        self._stop.set()

    def _reader(self) -> None:
        nbytes = 2 * self.block_samples
        block_s = self.block_samples / self.fs
        retries = 0
        read_failures = 0     # reads failed in a row, each after a (re)open
        dev = None
        t_start = None
        received = 0          # samples accounted for (received or declared lost)
        from collections import deque

        shortfall: deque = deque(maxlen=LOSS_WINDOW)   # samples due by now but not received, per read
        while not self._stop.is_set():
            if dev is None:
                try:
                    dev = self._open()
                    retries = 0
                except Exception as exc:
                    if retries >= self.max_retries:
                        self._error = HippolocError(f"RTL-SDR not available after {retries} retries: {exc}")
                        break
                    wait = self.backoff_s[min(retries, len(self.backoff_s) - 1)]
                    self.log(f"RTL-SDR not available ({exc}); retrying in {wait:g} s")
                    retries += 1
                    self._stop.wait(wait)
                    continue
            try:
                data = dev.read_bytes(nbytes)
            except Exception as exc:
                read_failures += 1
                try:
                    dev.close()
                except Exception:
                    pass
                dev = None
                self.stats.reconnects += 1
                if read_failures == 1:
                    self.log(f"RTL-SDR stopped answering ({exc}); reopening")
                    continue
                # it opens but does not read (a flaky cable, a dongle half gone): the open's
                # backoff, not a reopen per microsecond with a line each
                if read_failures > self.max_retries:
                    self._error = HippolocError(f"RTL-SDR opens but does not read after {read_failures - 1} "
                                                f"reopens: {exc}")
                    break
                wait = self.backoff_s[min(read_failures - 2, len(self.backoff_s) - 1)]
                self.log(f"RTL-SDR still not answering ({exc}); reopening in {wait:g} s")
                self._stop.wait(wait)
                continue
            read_failures = 0
            now = time.monotonic()
            if t_start is None:
                t_start = now - block_s
                offset = 0.0 if self.clock_origin is None else t_start - self.clock_origin
            # samples that should have arrived by now, against those that did; the smallest
            # shortfall of the last reads, in whole blocks (rounded: a read returns up to half
            # a block late), was lost on the way
            shortfall.append((now - t_start) * self.fs - received)
            lost = int(min(shortfall) / self.block_samples + 0.5) if len(shortfall) == LOSS_WINDOW else 0
            if lost >= 1:
                self.stats.dropped_blocks += lost
                received += lost * self.block_samples
                shortfall.clear()
            block = IQBlock(offset + received / self.fs, self.fs, self.fc, np.frombuffer(bytes(data), dtype=np.uint8))
            received += len(data) // 2
            try:
                self._q.put_nowait(block)
            except queue.Full:
                self.stats.dropped_blocks += 1   # the consumer is too slow: drop, never grow
        if dev is not None:
            try:
                dev.close()
            except Exception:
                pass
        self._q.put(None)

    def blocks(self):
        """IQBlocks until stop() (or a device that cannot be reopened: one HippolocError)."""
        t = threading.Thread(target=self._reader, name="rtlsdr-reader", daemon=True)
        t.start()
        try:
            while True:
                b = self._q.get()
                if b is None:
                    break
                self.stats.blocks += 1
                yield b
        finally:
            self._stop.set()
            t.join(timeout=2)
        if self._error is not None:
            raise self._error
