"""A dongle for rehearsals: the RTL-SDR's I/Q made, as it is read, from where the vehicle truly
is (a simulator's true position), so that the whole live chain (the RTL-SDR source, RSS
extraction, the Localizer, the controller, MAVLink) runs as on the Pi with only the antenna
replaced.

Each read of n bytes is n/2 samples of the tank's EM beacons as tones at their frequencies
from the tuner's centre, the tuner's crystal error added (``ppm_error``), each at the level the
range model gives at the true position plus its fading (RssModel.sample: the prior's sigma per
reading), receiver noise and a DC offset, through the dongle's 8-bit quantizer (as the
simulator's synthesize_burst makes them). Reads are paced at the sample rate, as a dongle delivers them. Faults:
``unplug_after_s`` makes every read after that time fail as an unplugged dongle's does (the
source's reconnects then fail too), and no true position (the simulator silent) gives noise.

The levels come from the range model that the localizer is given (the tank's prior, or a
calibration): a rehearsal of the chain and its timing, not a test of the range model.
"""

from __future__ import annotations

import time

import numpy as np

from .model import RssModel
from .simulate import EMSimSettings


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
        self._base = None

    def unplugged(self) -> bool:
        return self.unplug_at is not None and self.clock() >= self.unplug_at

    def open(self) -> "SynthesizedRtlSdr":
        """The source's device factory: this device, or the error an unplugged dongle's open
        gives."""
        if self.unplugged():
            raise OSError("usb_claim_interface error -4 (synthesized dongle unplugged)")
        return self

    def read_bytes(self, n: int) -> np.ndarray:
        if self.unplugged():
            raise OSError("LIBUSB_ERROR_NO_DEVICE (synthesized dongle unplugged)")
        if self._t_next is None:
            self._t_next = self.clock()
        self._t_next += (n // 2) / self.fs
        delay = self._t_next - self.clock()
        if delay > 0:
            time.sleep(delay)
        p = self.position_of()
        rss = (self.model.sample(np.asarray(p, float), self.rng) if p is not None
               else np.full(self.offsets_hz.size, -200.0))
        return self._block(rss, n // 2)

    def _block(self, rss_db: np.ndarray, m: int) -> np.ndarray:
        """cu8 bytes (2m,): synthesize_burst's signal and quantizer, made cheaply enough to
        run beside the pipeline in real time (2 MS/s): the tones as one matrix product of
        precomputed phasors, carried on phase-continuously from block to block, and the
        receiver noise a random stretch of a precomputed bank (a rehearsal needs noise of the
        right level, not fresh noise)."""
        if self._base is None or self._base.shape[1] != m:
            t = np.arange(m) / self.fs
            self._base = np.exp(2j * np.pi * np.outer(self.offsets_hz, t)).astype(np.complex64)
            self._advance = np.exp(2j * np.pi * self.offsets_hz * m / self.fs)
            self._phase = np.exp(2j * np.pi * self.rng.uniform(size=self.offsets_hz.size))
            std = np.sqrt(10 ** (self.noise_dbfs / 10) / 2)
            bank = std * (self.rng.standard_normal(4 * m) + 1j * self.rng.standard_normal(4 * m))
            self._noise = (bank + self.dc_offset).astype(np.complex64)
        amp = (10 ** (np.asarray(rss_db) / 20) * self._phase).astype(np.complex64)
        self._phase = self._phase * self._advance
        k = int(self.rng.integers(0, 3 * m))
        x = amp @ self._base + self._noise[k:k + m]
        iq = x.view(np.float32)                          # interleaved I, Q
        return np.clip(np.rint(127.5 + 127.5 * iq), 0, 255).astype(np.uint8)

    def close(self) -> None:
        pass
