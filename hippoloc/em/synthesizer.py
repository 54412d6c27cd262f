"""A dongle for rehearsals: the RTL-SDR's I/Q made, as it is read, from where the vehicle truly
is (a simulator's true position), so that the whole live chain (the RTL-SDR source, RSS
extraction, the Localizer, the controller, MAVLink) runs as on the Pi with only the antenna
replaced.

Each read of n bytes is n/2 samples of the tank's EM beacons as tones at their frequencies
from the tuner's centre, the tuner's crystal error added (``ppm_error``), each at the level the
range model gives at the true position plus its fading (RssModel.sample: the prior's sigma per
reading), receiver noise and a DC offset, through the dongle's 8-bit quantizer (synthesize_burst,
the simulator's). Reads are paced at the sample rate, as a dongle delivers them. Faults:
``unplug_after_s`` makes every read after that time fail as an unplugged dongle's does (the
source's reconnects then fail too), and no true position (the simulator silent) gives noise.

The levels come from the range model that the localizer is given (the tank's prior, or a
calibration): a rehearsal of the chain and its timing, not a test of the range model.
"""

from __future__ import annotations

import time

import numpy as np

from .model import RssModel
from .simulate import EMSimSettings, synthesize_burst


class SynthesizedRtlSdr:
    def __init__(self, tank, position_of, rng: np.random.Generator, calibration=None,
                 unplug_after_s: float | None = None, clock=time.monotonic,
                 settings: EMSimSettings = EMSimSettings()):
        em = tank.em
        self.position_of = position_of          # () -> true position (3,) in the tank frame, or None
        self.rng = rng
        self.model = RssModel.from_config(em, tank.water, calibration, dims=3)
        self.fs = em.receiver.sample_rate_hz
        fc = em.receiver.center_frequency_hz
        freqs = np.array([b.frequency_hz for b in em.beacons])
        self.offsets_hz = freqs - fc + settings.ppm_error * 1e-6 * fc
        self.noise_dbfs, self.dc_offset = settings.noise_dbfs, settings.dc_offset
        self.clock = clock
        self.t0 = clock()
        self.unplug_at = None if unplug_after_s is None else self.t0 + unplug_after_s
        self._t_next = None
        self.reads = 0

    def read_bytes(self, n: int) -> np.ndarray:
        if self.unplug_at is not None and self.clock() >= self.unplug_at:
            raise OSError("LIBUSB_ERROR_NO_DEVICE (synthesized dongle unplugged)")
        if self._t_next is None:
            self._t_next = self.clock()
        self._t_next += (n // 2) / self.fs
        delay = self._t_next - self.clock()
        if delay > 0:
            time.sleep(delay)
        self.reads += 1
        p = self.position_of()
        rss = (self.model.sample(np.asarray(p, float), self.rng) if p is not None
               else np.full(self.offsets_hz.size, -200.0))
        return synthesize_burst(rss, self.offsets_hz, self.fs, n // 2, self.rng, self.noise_dbfs, self.dc_offset)

    def close(self) -> None:
        pass
