"""Write cu8 I/Q as a SigMF recording, one capture per contiguous run of samples."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np

from .. import __version__


class SigmfWriter:
    """Append cu8 bursts; ``close()`` writes the metadata. Each ``append`` whose start time
    does not follow on from the previous samples (a gap) or whose frequency differs starts a
    new capture with its own ``core:datetime``."""

    def __init__(self, stem: str | Path, sample_rate_hz: float, start: _dt.datetime,
                 description: str = ""):
        self.stem = Path(stem)
        self.fs = float(sample_rate_hz)
        self.start = start
        self.description = description
        self._data = open(self.stem.with_suffix(".sigmf-data"), "wb")
        self._captures: list[dict] = []
        self._n = 0
        self._next_t: float | None = None
        self._freq: float | None = None

    def append(self, t0_s: float, data_cu8: np.ndarray, center_frequency_hz: float) -> None:
        gap = self._next_t is None or abs(t0_s - self._next_t) > 0.5 / self.fs
        if gap or center_frequency_hz != self._freq:
            when = self.start + _dt.timedelta(seconds=t0_s)
            self._captures.append({
                "core:sample_start": self._n,
                "core:frequency": float(center_frequency_hz),
                "core:datetime": when.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
            })
        data = np.ascontiguousarray(data_cu8, np.uint8)
        self._data.write(data.tobytes())
        n = data.size // 2
        self._n += n
        self._next_t = t0_s + n / self.fs
        self._freq = center_frequency_hz

    def close(self) -> Path:
        import sigmf

        self._data.close()
        meta = sigmf.SigMFFile(
            data_file=self.stem.with_suffix(".sigmf-data"),
            global_info={
                "core:datatype": "cu8",
                "core:sample_rate": self.fs,
                "core:recorder": f"hippoloc {__version__}",
                "core:description": self.description,
            },
        )
        for c in self._captures:
            meta.add_capture(c["core:sample_start"], metadata={k: v for k, v in c.items()
                                                               if k != "core:sample_start"})
        meta_path = self.stem.with_suffix(".sigmf-meta")
        meta.tofile(meta_path)
        return meta_path
