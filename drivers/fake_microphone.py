"""A stand-in for a sounddevice InputStream that plays a recording at real-time pace, for tests
and rehearsals without a sound card: a thread calls the stream callback with one buffer of
``blocksize`` frames when it would have arrived, with PortAudio's ADC time. Faults:
``drop_every`` (every k-th buffer is lost as in an overflow: time passes, the next buffer's
status says input_overflow). ``speed`` plays faster than real time (tests); ``adc_times=False`` reports no ADC time, as
some host APIs do; ``stall_after`` goes silent after that many buffers, as an unplugged card. At the end of the
recording the stream sets ``finished``."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np


class PacedInputStream:
    """What every stand-in for a sounddevice InputStream shares: a thread (``_run``, the
    subclass's) that calls ``callback`` with ``blocksize``-frame buffers, and the stream's
    start/stop/close. The fake here plays a recording; acoustic/synthesizer.py makes its audio."""

    def __init__(self, callback, blocksize: int, name: str):
        self.callback = callback
        self.blocksize = int(blocksize)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)

    def close(self) -> None:
        pass


class FakeInputStream(PacedInputStream):
    def __init__(self, samples: np.ndarray, sample_rate_hz: float, callback, blocksize: int,
                 drop_every: int | None = None, speed: float = 1.0, adc_times: bool = True,
                 stall_after: int | None = None):
        super().__init__(callback, blocksize, "fake-audio-input")
        x = np.asarray(samples, np.float32)
        self.data = x[:, None] if x.ndim == 1 else x
        self.fs = float(sample_rate_hz)
        self.drop_every = drop_every
        self.speed = float(speed)
        self.adc_times = adc_times      # False: like host APIs that report no ADC time (0)
        self.stall_after = stall_after  # buffers after which it goes silent (an unplugged card)
        self.finished = False

    def _run(self) -> None:
        n = self.blocksize
        t_start = time.monotonic()
        overflow = False
        for k, start in enumerate(range(0, self.data.shape[0] - n + 1, n)):
            due = t_start + (start + n) / self.fs / self.speed
            delay = due - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            if self.stall_after is not None and k >= self.stall_after:
                return                   # silent from now on, and not finished
            if self.drop_every and (k + 1) % self.drop_every == 0:
                overflow = True          # lost: time passed, no callback
                continue
            info = SimpleNamespace(inputBufferAdcTime=t_start + start / self.fs if self.adc_times else 0.0)
            status = SimpleNamespace(input_overflow=overflow)
            overflow = False
            self.callback(self.data[start:start + n], n, info, status)
        self.finished = True
