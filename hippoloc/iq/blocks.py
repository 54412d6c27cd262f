"""The block type every I/Q source yields."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IQBlock:
    """Contiguous samples from one capture.

    ``data`` is the raw RTL-SDR byte stream: uint8, interleaved I, Q, offset binary (127.5 is
    zero). ``t0_s`` is the time of the first sample in seconds from the start of the recording.
    """

    t0_s: float
    sample_rate_hz: float
    center_frequency_hz: float
    data: np.ndarray

    @property
    def n_samples(self) -> int:
        return self.data.size // 2

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.sample_rate_hz
