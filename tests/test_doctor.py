"""hippoloc doctor (issue 13): OK with every part there, and one clear line per broken part,
with fakes of the machine (and a real vehicle-sim for the autopilot)."""

import socket

import pytest

import hippoloc.drivers.probe as probe_module
from hippoloc.cli import main
from hippoloc.errors import HippolocError


class FakeProbes:
    """A Pi with everything plugged in and set up; a test breaks one part."""

    def __init__(self, **broken):
        self.broken = broken

    def _fail(self, part):
        if part in self.broken:
            raise HippolocError(self.broken[part])

    def rtlsdr_library(self):
        self._fail("library")
        return "pyrtlsdr 0.3.0"

    def usb_devices(self):
        return [] if "no dongle" in self.broken else [("1d6b", "0002", "hub"), ("0bda", "2838", "RTL2838UHIDIR")]

    def kernel_modules(self):
        return {"snd", "dvb_usb_rtl28xxu"} if "dvb" in self.broken else {"snd"}

    def dongle(self, receiver):
        self._fail("dongle")
        gains = [0.0, 0.9, 1.4, 2.7, 3.7, 7.7, 8.7, 12.5, 14.4, 15.7, 16.6, 19.7, 20.7, 22.9, 25.4,
                 28.0, 29.7, 32.8, 33.8, 36.4, 37.2, 38.6, 40.2, 42.1, 43.4, 43.9, 44.5, 48.0, 49.6]
        rate = receiver.sample_rate_hz * (0.5 if "rate" in self.broken else 1.0)
        return {"tuner": "R820T", "gains_db": [] if "gains" in self.broken else gains,
                "sample_rate_hz": rate, "center_frequency_hz": receiver.center_frequency_hz}

    def portaudio(self):
        self._fail("portaudio")
        return "PortAudio V19.6.0"

    def audio_input(self, receiver):
        self._fail("audio input")
        return "USB Audio (2 channels)"

    def can_bus(self, interface, channel):
        self._fail("can")

    def autopilot(self, url, wait_s, key, names):
        self._fail("autopilot")
        from hippoloc.drivers.autopilot_params import sim_params

        params = sim_params("ardupilot", "stock" if "stock" in self.broken else "configured")
        return "ardupilot", {n: params.get(n) for n in names}

    def disk_free(self, path):
        return 2e9 if "disk" in self.broken else 64e9


@pytest.fixture
def run(monkeypatch, example_tank, capsys):
    def run_doctor(*extra, **broken):
        monkeypatch.setattr(probe_module, "MachineProbes", lambda: FakeProbes(**broken))
        code = main(["doctor", "--tank", str(example_tank), "--mavlink", "udpout:127.0.0.1:1",
                     "--gantry", "can0", "--cpu-seconds", "0.1", *extra])
        return code, capsys.readouterr().out.strip().splitlines()
    return run_doctor


def test_everything_there_is_ok(run):
    code, lines = run()
    assert code == 0 and lines[-1] == "everything the configuration needs is OK"
    parts = [ln.split(":")[0].split(maxsplit=1) for ln in lines[:-1]]
    assert all(state == "OK" for state, _ in parts), lines
    assert [p for _, p in parts] == ["rtl-sdr library", "rtl-sdr dongle", "rtl-sdr tuner", "portaudio",
                                     "audio input", "can gantry", "autopilot", "disk", "cpu"]


@pytest.mark.parametrize("broken, part, says", [
    ({"library": "pyrtlsdr or librtlsdr is not loadable (no module)"}, "rtl-sdr library", "not loadable"),
    ({"no dongle": ""}, "rtl-sdr dongle", "no RTL2832U dongle on USB"),
    ({"dvb": ""}, "rtl-sdr dongle", "deploy/blacklist-rtl-sdr.conf"),
    ({"dongle": "cannot open the dongle (usb_claim_interface error -6)"}, "rtl-sdr tuner", "usb_claim_interface"),
    ({"gains": ""}, "rtl-sdr tuner", None),
    ({"rate": ""}, "rtl-sdr tuner", "the dongle runs at 1.024e+06"),
    ({"portaudio": "sounddevice is not usable: apt install libportaudio2"}, "portaudio", "libportaudio2"),
    ({"audio input": "input 'hw:1': Invalid sample rate"}, "audio input", "Invalid sample rate"),
    ({"can": "cannot open CAN channel 'can0' (socketcan): No such device"}, "can gantry", "No such device"),
    ({"autopilot": "no autopilot heartbeat on udpout:127.0.0.1:1 within 5 s"}, "autopilot", "no autopilot heartbeat"),
    ({"stock": ""}, "autopilot", "run hippoloc autopilot setup --autopilot ardusub --route vision"),
    ({"disk": ""}, "disk", "less than 1 h"),
])
def test_each_broken_part_is_one_line_and_a_failure(run, broken, part, says):
    code, lines = run(**broken)
    bad = [ln for ln in lines if ln.startswith("FAIL")]
    if "gains" in broken:      # an empty gain table is no reason to fail: nothing to compare
        assert code == 0 and not bad
        return
    assert code == 1 and len(bad) == 1 and bad[0].startswith(f"FAIL  {part}: ") and says in bad[0], lines
    assert lines[-1] == "1 part(s) to fix"


def test_too_little_cpu_and_what_is_not_configured(run, monkeypatch, tmp_path, tank_text, capsys):
    import hippoloc.ops.doctor as doctor

    monkeypatch.setattr(doctor, "CPU_SHARE_MAX", 1e-9)
    code, lines = run()
    assert code == 1 and any(ln.startswith("FAIL  cpu: ") and "segments_per_reading" in ln for ln in lines)
    # a tank without [acoustic] and no --mavlink: those parts are skipped, not failed
    em_only = tmp_path / "tank.toml"
    em_only.write_text(tank_text[: tank_text.index("[acoustic]")] if "[acoustic]" in tank_text else tank_text)
    monkeypatch.setattr(probe_module, "MachineProbes", lambda: FakeProbes())
    monkeypatch.setattr(doctor, "CPU_SHARE_MAX", 0.5)
    assert main(["doctor", "--tank", str(em_only), "--cpu-seconds", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "skip  audio: no [acoustic]" in out and "skip  autopilot: give --mavlink URL" in out


def test_against_vehicle_sim_stock_and_set_up(capsys, example_tank):
    """The real probe of the autopilot: vehicle-sim with stock parameters fails, set up passes."""
    from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim
    from hippoloc.drivers.probe import MachineProbes

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for profile, ok in (("stock", False), ("configured", True)):
        sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", params_profile=profile).start()
        try:
            kind, values = MachineProbes().autopilot(f"udpout:127.0.0.1:{port}", 5.0, None,
                                                     ["VISO_TYPE", "EK3_SRC1_POSXY"])
        finally:
            sim.stop()
        assert kind == "ardupilot"
        assert (values == {"VISO_TYPE": 1.0, "EK3_SRC1_POSXY": 6.0}) == ok, values


def test_the_machine_probes_read_sysfs_and_proc(tmp_path):
    """USB ids and kernel modules from a fake root laid out as sysfs and /proc are."""
    from hippoloc.drivers.probe import MachineProbes

    dev = tmp_path / "sys/bus/usb/devices/1-1.2"
    dev.mkdir(parents=True)
    (dev / "idVendor").write_text("0bda\n")
    (dev / "idProduct").write_text("2838\n")
    (dev / "product").write_text("RTL2838UHIDIR\n")
    (tmp_path / "sys/bus/usb/devices/usb1").mkdir()            # a hub without ids: skipped
    (tmp_path / "proc").mkdir()
    (tmp_path / "proc/modules").write_text("dvb_usb_rtl28xxu 36864 0 - Live 0x0\nsnd 98304 1 - Live 0x0\n")
    p = MachineProbes(str(tmp_path))
    assert p.usb_devices() == [("0bda", "2838", "RTL2838UHIDIR")]
    assert p.kernel_modules() == {"dvb_usb_rtl28xxu", "snd"}
    assert p.disk_free(tmp_path / "not" / "yet") > 0


def test_an_autopilot_on_another_machine_is_not_probed_unsigned(monkeypatch, example_tank, capsys):
    """doctor opened unsigned unicast links to other machines (issue 32; broadcast was already
    refused): without a key or --allow-unsigned the autopilot part fails, naming both, and the
    probe is never called; with --allow-unsigned, or over loopback, it runs."""
    calls = []

    class Counting(FakeProbes):
        def autopilot(self, url, *a):
            calls.append(url)
            return super().autopilot(url, *a)

    monkeypatch.setattr(probe_module, "MachineProbes", lambda: Counting())
    base = ["doctor", "--tank", str(example_tank), "--gantry", "can0", "--cpu-seconds", "0.1"]
    assert main(base + ["--mavlink", "udpout:192.0.2.7:14550"]) != 0
    out = capsys.readouterr().out
    assert "refusing to talk unsigned MAVLink to another machine" in out and "--allow-unsigned" in out
    assert calls == []
    assert main(base + ["--mavlink", "udpout:192.0.2.7:14550", "--allow-unsigned"]) == 0
    assert main(base + ["--mavlink", "udpout:127.0.0.1:14550"]) == 0
    assert calls == ["udpout:192.0.2.7:14550", "udpout:127.0.0.1:14550"]
