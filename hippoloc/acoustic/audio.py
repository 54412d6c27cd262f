"""Streaming WAV input (soundfile/libsndfile): mono or multichannel, 16/24/32-bit integer or
float, read one block at a time so that a long recording never sits in memory; and the one
place a whole WAV is written (write_wav)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import HippolocError


def write_wav(tmp: Path, final: Path, samples: np.ndarray, fs: int, **kw) -> None:
    """``soundfile.write`` into ``tmp`` (an atomic_path temporary), a failure in one line
    naming ``final``: libsndfile says only "System error." for a full disk (a traceback
    before), so the free space is looked at to say so."""
    import shutil

    import soundfile

    try:
        soundfile.write(str(tmp), samples, fs, **kw)
    except (soundfile.LibsndfileError, RuntimeError) as exc:
        try:
            full = shutil.disk_usage(Path(tmp).parent).free < samples.nbytes
        except OSError:
            full = False
        why = "no space left on the device" if full else (str(exc).strip() or type(exc).__name__)
        raise HippolocError(f"cannot write the WAV: {why}", final) from None


@dataclass(frozen=True)
class AudioBlock:
    """Samples of one channel, float32 in [-1, 1]; ``t0_s`` is the time of the first."""

    t0_s: float
    sample_rate_hz: float
    samples: np.ndarray


@dataclass(frozen=True)
class AudioRecording:
    path: Path
    sample_rate_hz: float
    n_frames: int
    channels: int
    channel: int
    subtype: str
    start_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.sample_rate_hz

    def iter_blocks(self, block_frames: int) -> Iterator[AudioBlock]:
        import soundfile

        done = 0
        # 16-bit files are read as integers and scaled here (by 1/32768, as libsndfile does):
        # two and a half times faster than libsndfile's own conversion to float
        pcm16 = self.subtype == "PCM_16"
        try:
            with soundfile.SoundFile(str(self.path)) as f:
                for data in f.blocks(blocksize=block_frames, dtype="int16" if pcm16 else "float32",
                                     always_2d=True):
                    x = data[:, self.channel].astype(np.float32)
                    if pcm16:
                        x *= np.float32(1 / 32768)
                    elif not np.isfinite(x).all():
                        # a float WAV can hold NaN and inf, which no microphone records (they
                        # gave burst_match nan and exit 0)
                        bad = done + int(np.argmin(np.isfinite(x)))
                        raise HippolocError(f"frame {bad} is {x[bad - done]}: a float WAV with samples "
                                            "that are not numbers", self.path)
                    yield AudioBlock(self.start_s + done / self.sample_rate_hz, self.sample_rate_hz, x)
                    done += data.shape[0]
        except soundfile.LibsndfileError as exc:
            raise HippolocError(f"unreadable WAV data after frame {done}: {exc}", self.path) from None
        if done < self.n_frames:
            raise HippolocError(f"truncated: {done} of {self.n_frames} frames could be read", self.path)

    def read_all(self) -> np.ndarray:
        return np.concatenate([b.samples for b in self.iter_blocks(1 << 18)])


def open_wav(path: str | Path, channel: int = 0, expected_rate_hz: float | None = None,
             start_s: float = 0.0) -> AudioRecording:
    """Open a WAV file and check it: readable header, the channel exists, the sample rate agrees
    with the manifest, and the data is as long as the header says (a truncated file is an
    error)."""
    import soundfile

    path = Path(path)
    if not path.is_file():
        raise HippolocError("WAV file not found", path)
    try:
        info = soundfile.info(str(path))
    except Exception as exc:  # libsndfile reports every malformed header as an error string
        raise HippolocError(f"not a readable WAV file: {str(exc).splitlines()[0]}", path) from None
    if info.frames <= 0:
        raise HippolocError("empty recording: no audio frames", path)
    if not 0 <= channel < info.channels:
        raise HippolocError(f"channel {channel} does not exist (the file has {info.channels})", path)
    if expected_rate_hz is not None and abs(info.samplerate - expected_rate_hz) > 1e-6 * expected_rate_hz:
        raise HippolocError(f"sample rate {info.samplerate} Hz disagrees with the manifest's "
                            f"{expected_rate_hz:g} Hz", path)
    # libsndfile counts the frames that are present, so a cut-off file reads as a shorter one:
    # compare with the size the RIFF header declares for its data chunk.
    declared = _declared_data_bytes(path)
    actual_bytes = path.stat().st_size
    if declared is not None and declared[1] > 0 and declared[0] + declared[1] > actual_bytes:
        raise HippolocError(f"truncated: the header declares {declared[1]} bytes of audio, "
                            f"{actual_bytes - declared[0]} are present", path)
    return AudioRecording(path, float(info.samplerate), int(info.frames), int(info.channels),
                          channel, info.subtype, start_s)


def _declared_data_bytes(path: Path) -> tuple[int, int] | None:
    """(offset, declared size) of the RIFF/WAVE 'data' chunk, or None if not a plain RIFF
    file. A size of 0 or 0xFFFFFFFF (a recorder that never closed the file) counts as 0."""
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        while True:
            hdr = f.read(8)
            if len(hdr) < 8:
                return None
            size = int.from_bytes(hdr[4:8], "little")
            if hdr[:4] == b"data":
                return f.tell(), (0 if size == 0xFFFFFFFF else size)
            f.seek(size + (size & 1), 1)
