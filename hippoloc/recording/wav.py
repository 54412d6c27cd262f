"""A WAV recorder whose file is a valid WAV up to its last flush.

The RIFF header is written first with sizes for what is on disk, and rewritten (8 bytes at
two places, then fsync) at every flush; samples written after the last flush are beyond the
declared data size, so a reader sees exactly the flushed audio.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np


class WavRecorder:
    def __init__(self, path: str | Path, sample_rate_hz: int, channels: int = 1, flush_s: float = 1.0):
        self.path = Path(path)
        self.fs = int(sample_rate_hz)
        self.channels = int(channels)
        self.flush_frames = max(1, int(flush_s * self.fs))
        self._f = open(self.path, "wb")
        self._frames = 0          # frames written
        self._flushed = 0         # frames declared in the header
        self._write_header(0)
        self._sync()

    def _write_header(self, frames: int) -> None:
        data_bytes = frames * self.channels * 2
        block = self.channels * 2
        header = (b"RIFF" + struct.pack("<I", 36 + data_bytes) + b"WAVE"
                  + b"fmt " + struct.pack("<IHHIIHH", 16, 1, self.channels, self.fs,
                                          self.fs * block, block, 16)
                  + b"data" + struct.pack("<I", data_bytes))
        self._f.seek(0)
        self._f.write(header)
        self._f.seek(0, os.SEEK_END)

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def write(self, samples: np.ndarray) -> None:
        """Float samples in [-1, 1], shape (n,) or (n, channels), as 16-bit PCM."""
        x = np.asarray(samples, np.float64).reshape(-1, self.channels)
        pcm = np.clip(np.round(x * 32767), -32768, 32767).astype("<i2")
        self._f.write(pcm.tobytes())
        self._frames += len(pcm)
        if self._frames - self._flushed >= self.flush_frames:
            self.flush()

    def flush(self) -> None:
        self._sync()                         # the samples first ...
        self._write_header(self._frames)     # ... then the header that declares them
        self._sync()
        self._flushed = self._frames

    def close(self) -> None:
        self.flush()
        self._f.close()
