"""A SigMF (cu8) recorder whose recording is valid up to its last flush.

Data is appended to ``.sigmf-data``; at every flush the data is fsynced, then a complete
``.sigmf-meta`` is written under a temporary name and renamed over the old one, with the
captures so far and the number of flushed samples in the global field
``hippoloc:flushed_samples``. hippoloc.iq.open_sigmf reads the data up to that count, so bytes
appended after the last flush, even half a sample, are ignored.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path

import numpy as np

from .. import __version__


class SigmfRecorder:
    def __init__(self, stem: str | Path, sample_rate_hz: float, start: _dt.datetime | None = None,
                 flush_s: float = 1.0):
        self.stem = Path(stem)
        self.fs = float(sample_rate_hz)
        self.start = start or _dt.datetime.now(_dt.timezone.utc)
        self.flush_samples = max(1, int(flush_s * self.fs))
        self._data = open(self.stem.with_suffix(".sigmf-data"), "wb")
        self._captures: list[dict] = []
        self._n = 0
        self._flushed = 0
        self._next_t = None
        self._freq = None
        self.flush()

    def append(self, t0_s: float, data_cu8: np.ndarray, center_frequency_hz: float) -> None:
        if self._next_t is None or abs(t0_s - self._next_t) > 0.5 / self.fs or center_frequency_hz != self._freq:
            when = self.start + _dt.timedelta(seconds=t0_s)
            self._captures.append({"core:sample_start": self._n, "core:frequency": float(center_frequency_hz),
                                   "core:datetime": when.strftime("%Y-%m-%dT%H:%M:%S.%fZ")})
        data = np.ascontiguousarray(data_cu8, np.uint8)
        self._data.write(data.tobytes())
        self._n += data.size // 2
        self._next_t = t0_s + data.size // 2 / self.fs
        self._freq = center_frequency_hz
        if self._n - self._flushed >= self.flush_samples:
            self.flush()

    def flush(self) -> None:
        self._data.flush()
        os.fsync(self._data.fileno())
        meta = {"global": {"core:datatype": "cu8", "core:sample_rate": self.fs, "core:version": "1.2.0",
                           "core:recorder": f"hippoloc {__version__}",
                           "core:extensions": [{"name": "hippoloc", "version": "1.0.0", "optional": True}],
                           "hippoloc:flushed_samples": self._n},
                "captures": [c for c in self._captures if c["core:sample_start"] < self._n] or
                            [{"core:sample_start": 0, "core:frequency": float(self._freq or 0.0),
                              "core:datetime": self.start.strftime("%Y-%m-%dT%H:%M:%S.%fZ")}],
                "annotations": []}
        path = self.stem.with_suffix(".sigmf-meta")
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        self._flushed = self._n

    def close(self) -> None:
        self.flush()
        self._data.close()
