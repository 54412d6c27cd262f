"""Field sensors on the vehicle (issue 22): what an exploring vehicle measures, time-stamped at
the moment of the measurement (not when hippoloc reads it), so that exploration can place each
sample where the vehicle was then.

- ``SerialLineSensor``: a sensor (or a microcontroller beside it) that prints one reading a
  line on a serial port: ``21.37``, ``T=21.37`` or ``...,21.37`` (the line's last field).
  The reading was taken ``latency_s`` before its line arrived (the conversion and the line's
  transmission: at 9600 baud a 10-character line takes 10 ms).
- ``Tsys01Sensor``: a TE TSYS01 temperature sensor over I2C (Blue Robotics' "Celsius" sensor,
  address 0x77): its five calibration words, then a conversion (command 0x48, <= 10 ms) and
  the 24-bit result, turned into degrees C by the datasheet's polynomial. The sample's time is
  the middle of its conversion.
- ``FakeFieldSensor``: for tests and rehearsals: a field function at the vehicle's true position
  at the sample's time, with Gaussian noise, at a rate, delivered ``latency_s`` late, and
  unplugged on request.

pyserial and smbus2 are imported only when a real sensor is opened. Each sensor reads on its
own thread into a queue; ``take()`` returns what has arrived. A sensor that fails (unplugged,
an I/O error) stops with ``lost`` set to the reason; it never raises into the caller's loop.
"""

from __future__ import annotations

import queue
import re
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..errors import HippolocError


@dataclass(frozen=True)
class FieldSample:
    t_s: float           # when it was measured, on the reader's clock (time.monotonic by default)
    value: float


class _ThreadedSensor:
    """A reader thread filling a queue of FieldSamples until stopped or lost."""

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self.lost: str | None = None
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=type(self).__name__)

    def start(self):
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                sample = self._read()
                if sample is not None:
                    self._q.put(sample)
        except Exception as exc:  # noqa: BLE001 - an unplugged sensor must not end the run
            self.lost = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        finally:
            self._close()

    def _read(self) -> FieldSample | None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def take(self) -> list[FieldSample]:
        """The samples that have arrived since the last call, oldest first."""
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


def parse_line(text: str) -> float | None:
    """A sensor line's reading: its last field (fields split at commas, semicolons, '=' and
    spaces) when that is a finite number; None for any other line (a banner such as "Celsius
    sensor v1", an empty line, "nan")."""
    fields = re.split(r"[,;=\s]+", text.strip())
    try:
        v = float(fields[-1])
    except ValueError:
        return None
    return v if np.isfinite(v) else None


class SerialLineSensor(_ThreadedSensor):
    def __init__(self, port: str, baud: int = 9600, latency_s: float = 0.0, clock=time.monotonic, opener=None):
        super().__init__(clock)
        self.latency_s = latency_s
        if opener is None:
            try:
                import serial  # pyserial
            except ImportError:
                raise HippolocError("a serial field sensor needs pyserial: pip install 'hippoloc[sensors]'") from None

            def opener():
                return serial.Serial(port, baud, timeout=0.5)
        try:
            self._port = opener()
        except OSError as exc:
            raise HippolocError(f"field sensor {port}: cannot open it ({exc.strerror or exc})") from None

    def _read(self):
        line = self._port.readline()
        if not line:
            return None
        arrived = self.clock()
        v = parse_line(line.decode("ascii", "replace"))
        return None if v is None else FieldSample(arrived - self.latency_s, v)

    def _close(self):
        try:
            self._port.close()
        except Exception:  # noqa: BLE001
            pass


# TSYS01 (TE Connectivity datasheet, "TSYS01 Digital Temperature Sensor"; its worked example,
# k4..k0 = 28446, 24926, 36016, 32791, 40781 and ADC 9378708, is tests/test_field_sensor.py's):
# reset 0x1E, PROM words k4..k0 at 0xA2..0xAA, start conversion 0x48, read ADC 0x00 (24 bit,
# of which the top 16 are used: ADC16 = ADC24 / 256)
TSYS01_ADDRESS = 0x77


def tsys01_celsius(adc24: int, k) -> float:
    """T = -2 k4 1e-21 A^4 + 4 k3 1e-16 A^3 - 2 k2 1e-11 A^2 + k1 1e-6 A - 1.5 k0 1e-2 (A = the
    16-bit reading; k = (k4, k3, k2, k1, k0) from the PROM), degrees C."""
    a = adc24 / 256.0
    k4, k3, k2, k1, k0 = k
    return (-2 * k4 * 1e-21 * a ** 4 + 4 * k3 * 1e-16 * a ** 3 - 2 * k2 * 1e-11 * a ** 2
            + k1 * 1e-6 * a - 1.5 * k0 * 1e-2)


class Tsys01Sensor(_ThreadedSensor):
    def __init__(self, bus: int = 1, address: int = TSYS01_ADDRESS, rate_hz: float = 10.0, clock=time.monotonic,
                 smbus=None):
        super().__init__(clock)
        if smbus is None:
            try:
                from smbus2 import SMBus
            except ImportError:
                raise HippolocError("the TSYS01 sensor needs smbus2: pip install 'hippoloc[sensors]'") from None
            try:
                smbus = SMBus(bus)
            except OSError as exc:
                raise HippolocError(f"I2C bus {bus}: cannot open it ({exc.strerror or exc})") from None
        self._bus, self._addr, self._period = smbus, address, 1.0 / rate_hz
        try:
            self._bus.write_byte(address, 0x1E)                 # reset
            time.sleep(0.01)
            self._k = tuple(_word(self._bus.read_i2c_block_data(address, reg, 2)) for reg in (0xA2, 0xA4, 0xA6, 0xA8, 0xAA))
        except OSError as exc:
            raise HippolocError(f"TSYS01 at 0x{address:02x} on I2C bus {bus}: no answer ({exc.strerror or exc})") from None
        self._next = self.clock()

    def _read(self):
        wait = self._next - self.clock()
        if wait > 0:
            time.sleep(wait)
        self._next += self._period
        t0 = self.clock()
        self._bus.write_byte(self._addr, 0x48)               # start a conversion
        time.sleep(0.01)
        t1 = self.clock()
        raw = self._bus.read_i2c_block_data(self._addr, 0x00, 3)
        adc = (raw[0] << 16) | (raw[1] << 8) | raw[2]
        return FieldSample((t0 + t1) / 2, tsys01_celsius(adc, self._k))

    def _close(self):
        try:
            self._bus.close()
        except Exception:  # noqa: BLE001
            pass


def _word(two) -> int:
    return (two[0] << 8) | two[1]


class FakeFieldSensor(_ThreadedSensor):
    """``field(x, y)`` at ``position()`` (the vehicle's true position, now) plus N(0, noise_sd^2),
    every 1/rate_hz s of ``clock``, delivered ``latency_s`` after it was taken; after
    ``unplug_after`` samples the next read fails as an unplugged USB sensor does."""

    def __init__(self, field, position, noise_sd: float = 0.1, rate_hz: float = 2.0, latency_s: float = 0.0,
                 seed: int = 0, unplug_after: int | None = None, clock=time.monotonic, sleep=time.sleep):
        super().__init__(clock)
        self.field, self.position, self.noise_sd = field, position, noise_sd
        self.period, self.latency_s, self.unplug_after = 1.0 / rate_hz, latency_s, unplug_after
        self.rng = np.random.default_rng(seed)
        self.sleep = sleep
        self.taken: list = []            # (t_s, x, y) where each sample really was taken
        self._in_flight: list = []       # taken, not yet delivered
        self._next = None

    def _read(self):
        if self.unplug_after is not None and len(self.taken) >= self.unplug_after:
            raise OSError(5, "Input/output error (the sensor was unplugged)")
        now = self.clock()
        if self._next is None:
            self._next = now
        if now >= self._next:                # take one
            self._next += self.period
            p = np.asarray(self.position(), float)
            value = float(self.field(p[:2])) + self.noise_sd * float(self.rng.standard_normal())
            self.taken.append((now, float(p[0]), float(p[1])))
            self._in_flight.append(FieldSample(now, value))
        if self._in_flight and self._in_flight[0].t_s + self.latency_s <= now:
            return self._in_flight.pop(0)    # it reaches hippoloc latency_s after it was taken
        self.sleep(0.01)
        return None


def still_noise_variance(samples) -> float:
    """The sensor's noise variance from a short recording with the vehicle still: the residual
    variance about a straight line (a slow drift, warming water, is not noise). Needs at least
    five samples."""
    t = np.array([s.t_s for s in samples], float)
    v = np.array([s.value for s in samples], float)
    if len(v) < 5:
        raise HippolocError(f"a still recording of {len(v)} samples: at least 5 are needed to estimate the "
                            "sensor's noise (record longer with --sensor-still)")
    fit = np.polyval(np.polyfit(t - t[0], v, 1), t - t[0])
    return float(np.var(v - fit, ddof=2))


class PositionHistory:
    """Where the vehicle was: (time, x, y) as its position reports arrive, read back at any
    time in between by linear interpolation (a sample is placed where the vehicle was when it
    was taken)."""

    def __init__(self, keep_s: float = 120.0):
        self.t: list = []
        self.p: list = []
        self.keep_s = keep_s

    def add(self, t_s: float, xy) -> None:
        if self.t and t_s <= self.t[-1]:
            return
        self.t.append(float(t_s))
        self.p.append(np.asarray(xy, float)[:2])
        while self.t and self.t[0] < t_s - self.keep_s:
            self.t.pop(0)
            self.p.pop(0)

    def at(self, t_s: float):
        """The position at ``t_s``, or None outside the history (too old or not yet reported)."""
        if len(self.t) < 2 or not self.t[0] <= t_s <= self.t[-1]:
            return None
        p = np.array(self.p)
        return np.array([np.interp(t_s, self.t, p[:, 0]), np.interp(t_s, self.t, p[:, 1])])


def open_field_sensor(spec: str, fake_position=None, fake_field=None, clock=time.monotonic):
    """A sensor from its command-line form: ``serial:PORT[@BAUD]``, ``tsys01[:BUS]``, or
    ``fake:SIGMA`` (a rehearsal's: ``fake_field`` at ``fake_position()`` with noise SIGMA, 4 Hz).
    One line for a bad spec."""
    kind, _, rest = spec.partition(":")
    if kind == "serial" and rest:
        port, _, baud = rest.partition("@")
        try:
            baud_n = int(baud) if baud else 9600
        except ValueError:
            raise HippolocError(f"--sensor {spec!r}: the baud rate {baud!r} is not a number") from None
        if not 50 <= baud_n <= 4_000_000:           # a serial port's rates (0 divided below)
            raise HippolocError(f"--sensor {spec!r}: expected a baud rate from 50 to 4000000")
        return SerialLineSensor(port, baud_n, latency_s=10 * 11 / baud_n, clock=clock).start()
    if kind == "tsys01":
        try:
            bus = int(rest) if rest else 1
        except ValueError:
            raise HippolocError(f"--sensor {spec!r}: the I2C bus {rest!r} is not a number") from None
        if not 0 <= bus <= 255:                      # /dev/i2c-N
            raise HippolocError(f"--sensor {spec!r}: expected an I2C bus number from 0 to 255")
        return Tsys01Sensor(bus, clock=clock).start()
    if kind == "fake" and fake_field is not None:
        try:
            sigma = float(rest) if rest else 0.1
        except ValueError:
            sigma = float("nan")
        if not (0 <= sigma <= 1e3):
            raise HippolocError(f"--sensor {spec!r}: expected fake:SIGMA with SIGMA from 0 to 1000")
        return FakeFieldSensor(fake_field, fake_position, sigma, rate_hz=4.0, clock=clock).start()
    raise HippolocError(f"--sensor {spec!r}: expected serial:PORT[@BAUD], tsys01[:BUS] or fake:SIGMA")
