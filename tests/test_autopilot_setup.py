"""hippoloc autopilot setup (issue 11) against vehicle-sim with the firmware's stock parameters."""

import socket
import time

import pytest

from hippoloc.cli import main
from hippoloc.drivers.mavlink_link import MavlinkLink
from hippoloc.drivers.mavlink_vehicle_sim import VehicleSim


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _send_positions(url, n=3, arrived=None):
    """``n`` positions; then until ``arrived()`` (the vehicle has taken them: a loaded machine
    took more than the fixed 0.3 s this waited before), at most 10 s."""
    link = MavlinkLink(url, rate_limit_hz=0.0)
    try:
        link.wait_autopilot(5.0)
        link.ekf_origin = (53.5, 10.0, 0.0)
        for _ in range(n):
            link.send_position(int(time.time() * 1e6), [1.0, 1.0, 0.5], [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4]],
                               force=True)
        deadline = time.monotonic() + (10.0 if arrived is not None else 0.3)
        while time.monotonic() < deadline and not (arrived is not None and arrived()):
            time.sleep(0.05)
    finally:
        link.close()


def test_ardusub_stock_is_set_up_for_vision(capsys):
    port = _port()
    url = f"udpout:127.0.0.1:{port}"
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", params_profile="stock").start()
    try:
        _send_positions(url, arrived=lambda: len(sim.positions) >= 3)
        assert len(sim.positions) == 3 and sim.positions_fused == 0       # stock: not fused
        assert main(["autopilot", "setup", "--autopilot", "ardusub", "--mavlink", url, "--dry-run"]) == 0
        out = capsys.readouterr().out
        assert "VISO_TYPE" in out and "0 -> 1" in out and "after a reboot" in out and "nothing was set" in out
        assert sim.params["VISO_TYPE"] == 0 and sim.reboots == 0
        # set without a reboot: VISO_TYPE is not yet in effect
        assert main(["autopilot", "setup", "--autopilot", "ardusub", "--mavlink", url]) == 0
        out = capsys.readouterr().out
        assert "read back: all as wanted" in out and "reboot the autopilot" in out
        assert sim.params["VISO_TYPE"] == 1 and sim.params["EK3_SRC1_POSXY"] == 6 and not sim.takes("vision")
        # again with --reboot: nothing to change, so no reboot is asked for ... until one is
        assert main(["autopilot", "setup", "--autopilot", "ardusub", "--mavlink", url, "--reboot"]) == 0
        assert "nothing to change" in capsys.readouterr().out
        sim.params["GPS1_TYPE"] = 1.0
        assert main(["autopilot", "setup", "--autopilot", "ardusub", "--mavlink", url, "--reboot"]) == 0
        assert "rebooted the autopilot" in capsys.readouterr().out and sim.reboots == 1
        assert sim.takes("vision")
        _send_positions(url, arrived=lambda: sim.positions_fused >= 3 and len(sim.ekf_track) >= 3)
        assert sim.positions_fused == 3
        # ... into the model of its EKF (drivers/autopilot_ekf.py), which believes them
        assert len(sim.ekf_track) == 3 and sim.ekf_errors().max() < 1e-6
    finally:
        sim.stop()


def test_px4_and_the_gps_route(capsys):
    port = _port()
    url = f"udpout:127.0.0.1:{port}"
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "px4", params_profile="stock").start()
    try:
        assert main(["autopilot", "setup", "--autopilot", "px4", "--mavlink", url]) == 0
        assert sim.params["EKF2_EV_CTRL"] == 3 and sim.takes("vision")
        capsys.readouterr()
        for args, msg in [(["--autopilot", "px4", "--route", "gps"], "vision only"),
                          (["--autopilot", "ardusub"], "says it is px4"),
                          (["--autopilot", "px4", "--velocity"], "--velocity is for ArduSub")]:
            assert main(["autopilot", "setup", *args, "--mavlink", url, "--wait", "3"]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert msg in err[-1] and err[-1].startswith("hippoloc: error:")
    finally:
        sim.stop()


def test_ardusub_gps_route_and_an_unsigned_remote_link(capsys):
    port = _port()
    url = f"udpout:127.0.0.1:{port}"
    sim = VehicleSim(f"udpin:127.0.0.1:{port}", "ardusub", params_profile="stock").start()
    try:
        assert main(["autopilot", "setup", "--autopilot", "ardusub", "--route", "gps", "--mavlink", url,
                     "--reboot"]) == 0
        assert sim.params["GPS1_TYPE"] == 14 and sim.params["EK3_POSNE_M_NSE"] == pytest.approx(0.1)
        assert sim.takes("gps") and sim.reboots == 1 and sim.params["EK3_SRC1_VELXY"] == 0
        # the constant-velocity model's vn/ve fused too: EK3_SRC1_VELXY 3
        assert main(["autopilot", "setup", "--autopilot", "ardusub", "--route", "gps", "--velocity",
                     "--mavlink", url]) == 0
        assert "0 -> 3" in capsys.readouterr().out and sim.params["EK3_SRC1_VELXY"] == 3
    finally:
        sim.stop()
    capsys.readouterr()
    assert main(["autopilot", "setup", "--autopilot", "ardusub", "--mavlink", "udpout:10.9.9.9:14550"]) == 2
    assert "signing" in capsys.readouterr().err
