"""A microphone for rehearsals: the acoustic schedule as heard, made as it is played from where
the vehicle truly is (a simulator's true position), so that the live TDOA chain (the microphone
source, slot tracking, extraction, the Localizer) runs in the loop as on the Pi.

A stand-in for a sounddevice InputStream (as drivers/fake_microphone.py): a thread calls the
stream callback with one buffer of ``blocksize`` frames when it would have arrived. The beacons
send the tank's burst (its design and seed, or its burst_file) one after another in the
schedule's slots, their controller's clock ``drift_ppm`` off the receiver's; each burst is
received from the beacon's position at the range the vehicle is at when it is sent (its
position then, from ``position_of``), delayed by range / c to the sample (linear interpolation
of the burst) and at 1/range (half of full scale at 0.2 m), in white noise at ``snr_db`` against the burst at the beacons'
median range. No reverberation: a rehearsal of the chain and its timing, not of a room (the
pyroomacoustics family in tests/foreign/room.py is that). ``stall_after_s`` goes silent then,
as an unplugged card.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from ..drivers.fake_microphone import PacedInputStream


class SynthesizedInputStream(PacedInputStream):
    def __init__(self, tank, position_of, rng: np.random.Generator, callback, blocksize: int,
                 snr_db: float = 30.0, drift_ppm: float = 10.0, stall_after_s: float | None = None):
        from ..errors import HippolocError
        from .bursts import schedule_burst
        from .simulate import sound_speed_for

        super().__init__(callback, blocksize, "synthesized-audio-input")

        ac = tank.acoustic
        sched = ac.schedule
        self.fs = float(ac.receiver.sample_rate_hz)
        self.burst = schedule_burst(sched, self.fs)
        if self.burst is None:
            raise HippolocError("--synthesize: the beacons' burst is to be learned (burst = \"learned\"); "
                                "the synthesizer needs it: give its design or burst_file", tank.path)
        ids = [b.id for b in ac.beacons]
        positions = np.array([b.position_m for b in ac.beacons])
        self.sender = positions[[ids.index(b) for b in sched.order]]      # by slot, cyclic
        self.slot = sched.slot_s * (1 + drift_ppm * 1e-6)                  # in the receiver's clock
        self.c = sound_speed_for(tank, ac.receiver.medium)
        self.position_of = position_of
        self.rng = rng
        self.stall_after_s = stall_after_s
        centre = np.asarray(tank.tank.size_m, float) / 2
        r_med = float(np.median(np.linalg.norm(self.sender - centre, axis=1)))
        p_signal = float(np.mean(self.burst ** 2)) / r_med ** 2
        # a sound card's float samples are within +-1: the burst scaled to half of full scale
        # at 0.2 m from a beacon (nearer than a vehicle comes), the noise with it
        self.gain = 0.5 * 0.2 / float(np.max(np.abs(self.burst)))
        self.noise_std = self.gain * np.sqrt(p_signal / 10 ** (snr_db / 10))
        self.phase_s = float(rng.uniform(0.1, 0.9) * self.slot)           # slot 0's emission
        self._pending: list = []          # (first sample, samples) of bursts still being heard
        self._next_slot = 0

    def _emit_until(self, n_end: int) -> None:
        """Place every burst sent before sample n_end (those that can reach the block)."""
        while self.phase_s + self._next_slot * self.slot <= n_end / self.fs:
            k = self._next_slot
            self._next_slot += 1
            p = self.position_of()
            if p is None:
                continue                  # the simulator silent: nothing heard of this burst
            r = max(float(np.linalg.norm(np.asarray(p, float) - self.sender[k % len(self.sender)])), 0.05)
            start = (self.phase_s + k * self.slot + r / self.c) * self.fs
            first = int(np.floor(start))
            frac = start - first
            n = np.arange(self.burst.size + 1, dtype=float)
            samples = self.gain * np.interp(n - frac, np.arange(self.burst.size), self.burst, left=0.0, right=0.0) / r
            self._pending.append((first, samples))

    def _block(self, n0: int) -> np.ndarray:
        n = self.blocksize
        self._emit_until(n0 + n)
        out = self.noise_std * self.rng.standard_normal(n)
        keep = []
        for first, samples in self._pending:
            a, b = max(first, n0), min(first + samples.size, n0 + n)
            if b > a:
                out[a - n0:b - n0] += samples[a - first:b - first]
            if first + samples.size > n0 + n:
                keep.append((first, samples))
        self._pending = keep
        return out.astype(np.float32)[:, None]

    def _run(self) -> None:
        n = self.blocksize
        t_start = time.monotonic()
        k = 0
        while True:
            due = t_start + (k + 1) * n / self.fs
            delay = due - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            if self._stop.is_set():
                return
            if self.stall_after_s is not None and k * n / self.fs >= self.stall_after_s:
                return                    # silent from now on
            block = self._block(k * n)
            self.callback(block, n, SimpleNamespace(inputBufferAdcTime=t_start + k * n / self.fs),
                          SimpleNamespace(input_overflow=False))
            k += 1
