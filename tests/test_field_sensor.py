"""Issue 22's field sensor on the vehicle (drivers/field_sensor.py): the TSYS01's conversion
against its datasheet's worked example, a serial sensor's lines, the noise from a still
recording, and, end to end over MAVLink, samples placed where the vehicle was when they were
taken (not when they arrived), and a sensor unplugged mid-run."""

import socket
import time

import numpy as np
import pytest

from hippoloc.drivers.field_sensor import (FakeFieldSensor, FieldSample, PositionHistory, SerialLineSensor,
                                           Tsys01Sensor, open_field_sensor, parse_line, still_noise_variance,
                                           tsys01_celsius)
from hippoloc.errors import HippolocError

from conftest import REPO

DATASHEET_K = (28446, 24926, 36016, 32791, 40781)       # k4..k0 of the datasheet's example
DATASHEET_ADC = 9378708                                 # ... whose temperature is 10.58 degC


def test_tsys01_conversion_is_the_datasheets_example():
    assert tsys01_celsius(DATASHEET_ADC, DATASHEET_K) == pytest.approx(10.58, abs=0.005)


class FakeSMBus:
    """An I2C bus with a TSYS01 on it: the PROM words at 0xA2..0xAA, one ADC result."""

    def __init__(self, fail_after=None):
        self.writes, self.reads, self.fail_after = [], 0, fail_after

    def write_byte(self, addr, cmd):
        self.writes.append((addr, cmd))

    def read_i2c_block_data(self, addr, reg, n):
        self.reads += 1
        if self.fail_after is not None and self.reads > self.fail_after:
            raise OSError(121, "Remote I/O error")
        if reg == 0x00:
            return [(DATASHEET_ADC >> 16) & 0xFF, (DATASHEET_ADC >> 8) & 0xFF, DATASHEET_ADC & 0xFF]
        k = DATASHEET_K[(reg - 0xA2) // 2]
        return [k >> 8, k & 0xFF]

    def close(self):
        pass


def test_tsys01_reads_its_prom_converts_and_is_lost_on_an_io_error():
    bus = FakeSMBus(fail_after=5 + 3)          # the PROM's five words, then three readings
    sensor = Tsys01Sensor(smbus=bus, rate_hz=50.0).start()
    deadline = time.monotonic() + 10
    while sensor.lost is None and time.monotonic() < deadline:
        time.sleep(0.02)
    got = sensor.take()
    assert [round(s.value, 2) for s in got] == [10.58] * 3
    assert bus.writes[0] == (0x77, 0x1E) and (0x77, 0x48) in bus.writes
    assert "Remote I/O error" in sensor.lost


class FakePort:
    def __init__(self, lines):
        self.lines = list(lines)

    def readline(self):
        if not self.lines:
            raise OSError(5, "Input/output error")       # unplugged
        return self.lines.pop(0)

    def close(self):
        pass


def test_a_serial_sensors_lines_and_its_unplugging():
    t = iter(np.arange(100.0, 200.0, 1.0))
    lines = [b"Celsius sensor v1\r\n", b"21.50\r\n", b"T=21.75\n", b"3,temp,22.0\n", b"nan\n", b"\n"]
    sensor = SerialLineSensor("fake", latency_s=0.25, clock=lambda: next(t), opener=lambda: FakePort(lines)).start()
    deadline = time.monotonic() + 5
    while sensor.lost is None and time.monotonic() < deadline:
        time.sleep(0.01)
    got = sensor.take()
    assert [s.value for s in got] == [21.5, 21.75, 22.0]
    assert [s.t_s for s in got] == [100.75, 101.75, 102.75]      # taken latency_s before it arrived (the banner came at 100)
    assert "Input/output error" in sensor.lost
    assert parse_line("x=1e-3 y=-2.5") == -2.5 and parse_line("ready") is None


def test_the_noise_from_a_still_recording():
    rng = np.random.default_rng(4)
    t = np.arange(0, 20, 0.5)
    samples = [FieldSample(float(x), 18.0 + 0.02 * x + 0.1 * rng.standard_normal()) for x in t]   # warming water
    assert still_noise_variance(samples) == pytest.approx(0.01, rel=0.3)
    with pytest.raises(HippolocError, match="at least 5"):
        still_noise_variance(samples[:4])


def test_the_position_history_interpolates_and_knows_its_ends():
    h = PositionHistory()
    for k in range(5):
        h.add(float(k), (k * 0.5, 1.0))
    assert h.at(2.5).tolist() == [1.25, 1.0]
    assert h.at(-0.1) is None and h.at(4.1) is None
    h.add(3.0, (9, 9))                          # out of order: ignored
    assert h.at(3.0).tolist() == [1.5, 1.0]


def test_bad_sensor_specs_are_one_line():
    for spec, said in [("usb", "expected serial:PORT"), ("serial:/dev/x@fast", "baud rate"),
                       ("serial:/dev/x@0", "a baud rate from 50"), ("serial:/dev/x@-9600", "a baud rate from 50"),
                       ("serial:/dev/x@49", "a baud rate from 50"), ("tsys01:-1", "from 0 to 255"),
                       ("tsys01:256", "from 0 to 255"), ("tsys01:one", "I2C bus"), ("fake:-1", "fake:SIGMA"),
                       ("fake:nan", "fake:SIGMA"), ("fake:inf", "fake:SIGMA"), ("fake:1001", "fake:SIGMA")]:
        with pytest.raises(HippolocError, match=said):
            open_field_sensor(spec, fake_position=lambda: (0, 0), fake_field=lambda p: 0.0)


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_samples_are_placed_where_they_were_taken_and_an_unplugged_sensor_is_left_behind():
    """One vehicle-sim (PX4, point mass), its field sampled by a sensor on the vehicle that
    delivers each reading 0.4 s after taking it (0.2 m of travel at 0.5 m/s), unplugged after
    12 samples. The noise is measured first from 3 s still; then every sample is placed within
    8 cm of where the vehicle really was when it was taken (placing it at its arrival would be
    0.2 m off), the run goes on after the unplugging and says so once."""
    pytest.importorskip("pymavlink")
    from hippoloc.drivers.mavlink_link import MavlinkLink
    from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim
    from hippoloc.explore.mavlink_fleet import explore_over_mavlink
    from hippoloc.explore.scenario import load_scenario

    sc = load_scenario(REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml")
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4", start_position_m=(5.0, 9.0, 0.5), nav="builtin",
                     dynamics="kinematic").start()
    link = MavlinkLink(f"udpout:127.0.0.1:{port}")
    sensor = FakeFieldSensor(lambda p: float(sc.truth.concentration(p)), lambda: sim.p.copy(), noise_sd=0.2,
                             rate_hz=8.0, latency_s=0.4, seed=3, unplug_after=None).start()
    logs = []
    try:
        link.wait_autopilot(5.0)
        # unplugged 12 samples after the still recording
        sensor.unplug_after = 10 ** 6
        still_taken = []

        def stop():
            if sensor.unplug_after == 10 ** 6:
                still_taken.append(len(sensor.taken))
                sensor.unplug_after = len(sensor.taken) + 12
            return False

        # the thesis' planner, as this test was first measured with (its gentler turns keep the
        # vehicle travelling, which the check of what placing on arrival would cost needs)
        run = explore_over_mavlink(sc, [link], duration_s=8.0, log=logs.append, stop=stop,
                                   sensors={0: sensor}, still_s=3.0, controller="pi")
    finally:
        sensor.stop()
        link.close()
        sim.stop()
    # 0.2^2 from ~24 samples still (their variance's own spread is +-30 % at one sigma)
    assert run.noise_var == pytest.approx(0.04, rel=0.6), run.noise_var
    assert any("noise variance" in m for m in logs)
    taken = {round(t, 6): (x, y) for t, x, y in sensor.taken}
    errors = [np.hypot(x - taken[round(t, 6)][0], y - taken[round(t, 6)][1]) for _, t, x, y, _ in run.placed]
    assert len(errors) >= 8, len(errors)
    assert max(errors) < 0.08, errors
    # ... where placing them on arrival would have been off by the travel in 0.4 s: the samples
    # placed fall in the vehicle's first seconds of motion, from rest, so the offset grows from
    # 0 towards 0.2 m (only samples whose arrival lies within the recorded travel count)
    tk = np.array(sensor.taken)
    moving = tk[(tk[:, 0] > min(t for _, t, *_ in run.placed)) & (tk[:, 0] + 0.4 <= tk[-1, 0])]
    later = np.column_stack([np.interp(moving[:, 0] + 0.4, tk[:, 0], tk[:, c]) for c in (1, 2)])
    arrival = np.hypot(*(later - moving[:, 1:3]).T)
    assert arrival.max() > 0.15 and np.median(arrival) > 2 * np.median(errors), (arrival, errors)
    assert [e[2] for e in run.events] == [e[2] for e in run.events if "field sensor lost" in e[2]]
    assert len(run.events) == 1 and "unplugged" in run.events[0][2]
    assert run.t_s[-1] > 7.0                            # it went on to the end
    assert run.total_variance[-1] < run.total_variance[0]


def test_explore_run_with_a_sensor_on_the_command_line(tmp_path, capsys):
    """`explore run --mavlink URL --sensor fake:0.2 --sensor-still 2` against vehicle-sim: the
    summary says how many samples were placed and the noise measured; the sensor's misuses are
    one line each."""
    import json

    pytest.importorskip("pymavlink")
    from hippoloc.cli import main
    from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim

    scenario = REPO / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"
    for argv, said in [(["--sensor", "fake:0.2"], "--sensor is for --mavlink runs"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--sensor-still", "2"],
                        "--sensor-still needs --sensor"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--sensor", "usb"], "expected serial:PORT"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--sensor", "fake:0.2",
                         "--sensor-still", "nan"], "--sensor-still must be a finite number"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--sensor", "fake:0.2",
                         "--sensor-still", "-1"], "--sensor-still must be a finite number"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--sensor", "fake:0.2",
                         "--sensor-still", "601"], "--sensor-still must be a finite number"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--controller", "greedy"],
                        "--controller 'greedy' runs in process only; over MAVLink: pi-lookahead or pi"),
                       (["--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned", "--scenario-in-depth"],
                        "a scenario in depth layers runs in process only")]:
        if "--scenario-in-depth" in argv:
            argv = [a for a in argv if a != "--scenario-in-depth"]
            assert main(["explore", "run", str(scenario.parent / "stratified-basin.toml"), *argv]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and said in err[0], err
            continue
        assert main(["explore", "run", str(scenario), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and said in err[0], err
    port = _port()
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4", start_position_m=(5.0, 9.0, 0.5), nav="builtin",
                     dynamics="kinematic").start()
    out = tmp_path / "s.json"
    try:
        assert main(["explore", "run", str(scenario), "--mavlink", f"udpout:127.0.0.1:{port}", "--allow-unsigned",
                     "--sensor", "fake:0.2", "--sensor-still", "2", "--duration", "4", "--summary-json", str(out)]) == 0
    finally:
        sim.stop()
    s = json.loads(out.read_text())
    assert s["sensor_samples_placed"] >= 4 and s["sensor_lost"] is None
    assert 0.005 < s["sensor_noise_var"] < 0.2
    assert "noise variance" in capsys.readouterr().err
