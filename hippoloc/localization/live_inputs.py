"""Live sources dressed as a dataset, so that live localization runs replay's pipeline itself
(DESIGN.md: "replay and live run the same pipeline; only the source and the clock differ").

:func:`live_dataset` wraps an RTL-SDR source and/or a microphone source in the entries a
:class:`~hippoloc.dataset.Dataset` has (``iq.open()``, ``audio.open(channel)``), each
recording what it hears when given a recorder. :func:`arrival_order` merges the live
measurement streams as they arrive (one thread each), where a recorded dataset is merged by
time: a live source cannot be asked for its next measurement before it exists.

:func:`sdr_source` and :func:`mic_source` build the sources from the tank config (or fakes
that play a dataset, for rehearsals).

The acoustic chain reads the start of its input twice: once to tell which beacon sent first
(``chain.find_shift``), then from the start again to localize. The live audio entry keeps the
blocks its first reader took and hands them to the second before going on with the input.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..dataset import Dataset
from ..errors import HippolocError


@dataclass
class LiveIQRecording:
    """What an IQEntry opens, for a live RTL-SDR source."""

    source: object                  # RtlSdrSource (real or fake dongle)
    recorder: object = None         # SigmfRecorder: every block is appended as it arrives
    stop_after_s: float | None = None   # of stream time: then the source is stopped
    path: str = "RTL-SDR"
    first_t0_s: float | None = None     # the first block's time on the shared clock
    on_first_block: object = None       # called once, with first_t0_s, when it is known

    @property
    def sample_rate_hz(self) -> float:
        return self.source.fs

    @property
    def duration_s(self) -> float:
        return self.source.stats.blocks * self.source.block_samples / self.source.fs

    def count_blocks(self, block_samples: int) -> int:
        return 0                    # unknown: the stream has no end

    def iter_blocks(self, block_samples: int):
        if block_samples != self.source.block_samples:
            raise ValueError(f"the live source delivers {self.source.block_samples}-sample blocks, "
                             f"{block_samples} were asked for")
        for block in self.source.blocks():
            if self.first_t0_s is None:
                self.first_t0_s = block.t0_s
                if self.on_first_block is not None:
                    self.on_first_block(block.t0_s)
            if self.recorder is not None:
                self.recorder.append(block.t0_s, block.data, block.center_frequency_hz)
            yield block
            end = block.t0_s + block.n_samples / block.sample_rate_hz
            if self.stop_after_s is not None and end - self.first_t0_s >= self.stop_after_s - 1e-9:
                self.source.stop()
                return


@dataclass
class LiveIQ:
    recording: LiveIQRecording
    path: str = "RTL-SDR"

    def open(self) -> LiveIQRecording:
        return self.recording


@dataclass
class LiveAudioRecording:
    """What an AudioEntry opens, for a live microphone: the first reader's blocks are kept
    and replayed to the second (see the module docstring); a third reader is an error."""

    source: object                  # MicrophoneSource (real or fake input stream)
    recorder: object = None         # WavRecorder: every block is written once, as it arrives
    stop_after_s: float | None = None   # of stream time: then the source is stopped
    path: str = "microphone"
    on_first_block: object = None       # called once, with the first block's time
    _kept: list = field(default_factory=list)
    _readers: int = 0
    _live: object = None

    @property
    def sample_rate_hz(self) -> float:
        return self.source.fs

    @property
    def duration_s(self) -> float:
        return (self.source.stats.blocks * self.source.block_frames + self.source.stats.lost_frames) / self.source.fs

    def _next_live(self):
        if self._live is None:
            self._live = iter(self.source.blocks())
            self._first = None
        block = next(self._live)
        if self._first is None:
            self._first = block.t0_s
            if self.on_first_block is not None:
                self.on_first_block(block.t0_s)
        if self.stop_after_s is not None and block.t0_s - self._first >= self.stop_after_s:
            self.source.stop()
            raise StopIteration
        if self.recorder is not None:
            self.recorder.write(block.samples)     # what is recorded is what is localized
        return block

    def iter_blocks(self, block_frames: int):
        self._readers += 1
        reader = self._readers
        if reader > 2:
            raise RuntimeError("the live audio input can be read from the start twice only")
        if reader == 2:
            kept, self._kept = self._kept, []
            yield from kept
        while True:
            try:
                block = self._next_live()
            except StopIteration:
                return
            if reader == 1:
                self._kept.append(block)
            yield block


@dataclass
class LiveAudio:
    recording: LiveAudioRecording
    medium: str = "water"
    path: str = "microphone"
    first_beacon: str | None = None          # found from the first cycles (chain.find_shift)
    schedule_start_s: float | None = None    # found from the envelope

    @property
    def sample_rate_hz(self) -> float:
        return self.recording.sample_rate_hz

    def open(self, channel: int) -> LiveAudioRecording:
        return self.recording        # the source already keeps acoustic.channel only


def live_dataset(tank, iq_recording: LiveIQRecording | None, audio_recording: LiveAudioRecording | None,
                 plane_depth_m: float, calibration_path: Path | None = None) -> Dataset:
    """A 2-D dataset (the receiver at ``plane_depth_m``) whose inputs are live sources."""
    if iq_recording is None and audio_recording is None:
        raise HippolocError("nothing to localize with: neither EM nor acoustic input")
    medium = tank.acoustic.receiver.medium if tank.acoustic is not None else "water"
    return Dataset(root=Path("."), manifest_path=Path("live"), name="live", tank=tank,
                   iq=LiveIQ(iq_recording) if iq_recording is not None else None, rss_path=None,
                   audio=LiveAudio(audio_recording, medium) if audio_recording is not None else None,
                   truth_path=None, depth_path=None, depth_sigma_m=0.01, dimensions=2,
                   plane_depth_m=plane_depth_m, calibration_path=calibration_path,
                   true_model_path=None, provenance={})


_END = object()


def arrival_order(*sources, stop=None):
    """Items of several (blocking) iterators in the order they come, each iterator drained
    by a thread of its own. The merge ends when the first of them ends (a live run with one
    input gone is over), and an exception in one is raised here; either way ``stop()`` is
    called to end the others' inputs, and their threads are joined before this returns, so
    none is left working when the program exits."""
    if len(sources) == 1:
        try:
            yield from sources[0]
        finally:
            if stop is not None:
                stop()
        return
    q: queue.Queue = queue.Queue()

    def drain(it):
        try:
            for item in it:
                q.put(item)
        except BaseException as exc:   # handed to the consumer, which raises it
            q.put(("error", exc))
            return
        q.put(_END)

    threads = [threading.Thread(target=drain, args=(s,), name=f"live-source-{k}", daemon=True)
               for k, s in enumerate(sources)]
    for t in threads:
        t.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, tuple) and len(item) == 2 and item[0] == "error":
                raise item[1]
            yield item
    finally:
        if stop is not None:
            stop()
        for t in threads:
            t.join(timeout=5)


def sdr_source(tank, origin: float, log, fake_dataset=None, device_factory=None):
    """The RTL-SDR source for ``tank``'s [em.receiver], one reading per block; with
    ``fake_dataset``, a fake dongle playing that dataset's I/Q at real-time pace; with
    ``device_factory``, the device it makes (em/synthesizer.py's, in a rehearsal)."""
    from ..drivers.rtlsdr_source import RtlSdrSource
    from ..em.rss import RssExtractor

    block = RssExtractor(tank.em).block_samples(tank.em.receiver.sample_rate_hz)
    factory = device_factory
    if fake_dataset is not None:
        from ..dataset import load_dataset
        from ..drivers.fake_rtlsdr import FakeRtlSdr

        ds = load_dataset(fake_dataset)
        if ds.iq is None:
            raise HippolocError("--fake-sdr needs a dataset with I/Q", ds.manifest_path)
        rec = ds.iq.open()
        data = np.concatenate([b.data for b in rec.iter_blocks(1 << 20)])
        factory = lambda: FakeRtlSdr(data, rec.sample_rate_hz)  # noqa: E731
    return RtlSdrSource(tank.em.receiver, block, device_factory=factory, log=log, clock_origin=origin)


def mic_source(tank, origin: float, log, fake_dataset=None, stream_factory=None):
    """The microphone source for ``tank``'s [acoustic.receiver]; with ``fake_dataset``, a fake
    input stream playing that dataset's audio (at its own rate) at real-time pace; with
    ``stream_factory`` (callback, blocksize) -> stream, the one it makes (one channel:
    acoustic/synthesizer.py's, in a rehearsal)."""
    from dataclasses import replace

    from ..drivers.microphone_source import MicrophoneSource

    receiver = tank.acoustic.receiver
    if stream_factory is not None:
        return MicrophoneSource(replace(receiver, channels=1), 0, stream_factory=stream_factory,
                                clock_origin=origin)
    factory = None
    if fake_dataset is not None:
        from ..dataset import load_dataset
        from ..drivers.fake_microphone import FakeInputStream

        ds = load_dataset(fake_dataset)
        if ds.audio is None:
            raise HippolocError("--fake-mic needs a dataset with audio", ds.manifest_path)
        rec = ds.audio.open(tank.acoustic.channel)
        samples = rec.read_all()
        if rec.sample_rate_hz != receiver.sample_rate_hz:
            log(f"fake microphone at the dataset's {rec.sample_rate_hz:g} Hz "
                f"(acoustic.receiver.sample_rate_hz is {receiver.sample_rate_hz:g})")
            receiver = replace(receiver, sample_rate_hz=rec.sample_rate_hz, channels=1)
        factory = lambda cb, n: FakeInputStream(samples, rec.sample_rate_hz, cb, n)  # noqa: E731
        return MicrophoneSource(receiver, 0, stream_factory=factory, clock_origin=origin)
    from ..drivers.microphone_source import sounddevice_module

    sounddevice_module()           # fails now, in one line, rather than after connecting
    return MicrophoneSource(receiver, tank.acoustic.channel, clock_origin=origin)
