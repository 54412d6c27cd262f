"""Live audio from a microphone or hydrophone (sounddevice/PortAudio, imported lazily), as
AudioBlocks.

The input stream is configured from the tank config's [acoustic.receiver] (device, rate,
channels); ``acoustic.channel`` picks the channel that is kept. PortAudio's callback copies
each buffer into a bounded queue. Audio that is lost, whether PortAudio overflowed (the
callback's status says so, and its ADC clock shows how much is missing) or the consumer fell
behind (the queue was full), is counted and comes out as silence of the right length: the TDOA
extractor's slots are placed by counting samples, so the sample clock must never skip. The
slots that fall into such a gap come out silent and are skipped, not misplaced.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..acoustic.audio import AudioBlock
from ..config import AcousticReceiver
from ..errors import HippolocError


def sounddevice_module():
    """sounddevice, or one clear error when it (or the system PortAudio) is missing."""
    try:
        import sounddevice
    except (ImportError, OSError) as exc:   # OSError: the system PortAudio library is missing
        raise HippolocError(f"sounddevice is not usable ({exc}): pip install 'hippoloc[audio]' "
                            "and the system PortAudio (apt install libportaudio2)") from None
    return sounddevice


def open_input_stream(receiver: AcousticReceiver, callback, blocksize: int):
    """A sounddevice InputStream (float32) calling ``callback(indata, frames, time, status)``."""
    sounddevice = sounddevice_module()
    dev = receiver.device
    device = int(dev) if dev.isdigit() else (dev or None)
    try:
        return sounddevice.InputStream(device=device, samplerate=receiver.sample_rate_hz,
                                       channels=receiver.channels, dtype="float32",
                                       blocksize=blocksize, callback=callback)
    except Exception as exc:    # sounddevice.PortAudioError, ValueError for a bad device name
        raise HippolocError(f"cannot open audio input {dev or 'default'!r}: {exc}") from None


@dataclass
class AudioStats:
    blocks: int = 0
    overflows: int = 0        # times audio was lost (PortAudio overflow or a full queue)
    lost_frames: int = 0      # frames replaced by silence


@dataclass
class MicrophoneSource:
    receiver: AcousticReceiver
    channel: int = 0
    block_frames: int = 2048
    stream_factory: object = None     # (callback, blocksize) -> stream with start/stop/close
    queue_blocks: int = 256
    stall_timeout_s: float = 2.0      # no audio for this long: the input is taken to be gone
    clock_origin: float | None = None  # time.monotonic() that t = 0 refers to (shared with the SDR)
    stats: AudioStats = field(default_factory=AudioStats)

    def __post_init__(self):
        self.fs = float(self.receiver.sample_rate_hz)
        self._q: queue.Queue = queue.Queue(maxsize=self.queue_blocks)
        self._stop = threading.Event()
        self._frame = 0               # sample-clock index of the next frame PortAudio delivers
        self._adc_next = None         # the ADC time that frame should carry
        self._late: deque = deque(maxlen=16)   # without ADC times: arrival less sample-clock time
        self._t0 = None               # first frame's time on our clock
        factory = self.stream_factory or (lambda cb, n: open_input_stream(self.receiver, cb, n))
        self._open = factory

    @property
    def sample_rate_hz(self) -> float:
        return self.fs

    @property
    def t0_s(self) -> float | None:
        """Time of the first frame on the shared clock (None before the first buffer)."""
        return self._t0

    def _callback(self, indata, frames, time_info, status) -> None:
        """Runs on PortAudio's thread: copy, stamp, never block."""
        now = time.monotonic()
        overflow = bool(status and getattr(status, "input_overflow", False))
        adc = float(getattr(time_info, "inputBufferAdcTime", 0.0) or 0.0)
        if self._t0 is None:
            origin = self.clock_origin if self.clock_origin is not None else now
            self._t0 = now - frames / self.fs - origin
        if adc > 0:
            # frames missing between the last buffer and this one (an overflow), from the ADC
            # clock; only jumps over half a buffer count, so clock jitter never inserts audio
            if self._adc_next is not None:
                gap = int(round((adc - self._adc_next) * self.fs))
                if gap > frames // 2:
                    self._frame += gap
            self._adc_next = adc + frames / self.fs
        else:
            # Some host APIs give no ADC time. Then a buffer's lateness is its arrival time less
            # its place on the sample clock, against the median of the last buffers' (callback
            # jitter does not move a median, the two clocks' drift is nothing over 16 buffers);
            # only where PortAudio says audio was lost, in whole buffers.
            late = now - (self._frame + frames) / self.fs
            if overflow and self._late:
                gap = int(round((late - float(np.median(self._late))) * self.fs / frames)) * frames
                if gap > 0:
                    self._frame += gap
                    late -= gap / self.fs
            self._late.append(late)
        if overflow:
            self.stats.overflows += 1
        x = np.array(indata[:, self.channel], dtype=np.float32)
        try:
            self._q.put_nowait((self._frame, x))
        except queue.Full:
            self.stats.overflows += 1        # the consumer is too slow: drop, never grow
        self._frame += frames

    def stop(self) -> None:
        self._stop.set()

    def blocks(self):
        """AudioBlocks on a continuous sample clock until stop(); gaps filled with silence."""
        stream = self._open(self._callback, self.block_frames)
        stream.start()
        next_frame = 0
        last_data = time.monotonic()
        try:
            while not self._stop.is_set():
                try:
                    start, x = self._q.get(timeout=0.1)
                except queue.Empty:
                    if getattr(stream, "finished", False):
                        # a recorded input (the fake stream) has ended: what the queue lost at
                        # its end is silence too
                        if self._frame > next_frame:
                            gap = self._frame - next_frame
                            self.stats.lost_frames += gap
                            yield AudioBlock(self._t0 + next_frame / self.fs, self.fs, np.zeros(gap, np.float32))
                        break
                    if time.monotonic() - last_data > self.stall_timeout_s:
                        raise HippolocError(f"the audio input delivered nothing for "
                                            f"{self.stall_timeout_s:g} s (unplugged?)") from None
                    continue
                last_data = time.monotonic()
                if start > next_frame:
                    gap = start - next_frame
                    self.stats.lost_frames += gap
                    yield AudioBlock(self._t0 + next_frame / self.fs, self.fs, np.zeros(gap, np.float32))
                    next_frame = start
                self.stats.blocks += 1
                yield AudioBlock(self._t0 + start / self.fs, self.fs, x)
                next_frame = start + x.size
        finally:
            self._stop.set()
            try:
                stream.stop()
                stream.close()
            except Exception:
                pass
