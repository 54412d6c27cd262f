"""The RTL-SDR tuner's gain steps: librtlsdr sets the nearest step to the gain asked for, so the
RSS of a reading (dB full scale) moves with the step actually set, not with the number in the
config. Tables from librtlsdr (tuner_r82xx.c, tuner_e4k.c), tenths of a dB."""

from __future__ import annotations

import numpy as np

from ..errors import HippolocError

GAIN_STEPS_DB = {
    "r820t": np.array([0, 9, 14, 27, 37, 77, 87, 125, 144, 157, 166, 197, 207, 229, 254, 280, 297,
                       328, 338, 364, 372, 386, 402, 421, 434, 439, 445, 480, 496]) / 10.0,
    "e4000": np.array([-10, 15, 40, 65, 90, 115, 140, 165, 190, 215, 240, 290, 340, 420]) / 10.0,
}


def tuner_gain_db(requested_db: float, tuner: str = "r820t", what: str = "gain_db") -> float:
    """The gain the tuner actually runs at for a requested one; outside its range (by more than
    a step) is one error line."""
    steps = GAIN_STEPS_DB[tuner]
    if not np.isfinite(requested_db) or not steps[0] - 1.0 <= requested_db <= steps[-1] + 1.0:
        raise HippolocError(f"{what} {requested_db} dB is outside the {tuner.upper()} tuner's "
                            f"{steps[0]:g}..{steps[-1]:g} dB")
    return float(steps[np.argmin(np.abs(steps - requested_db))])
