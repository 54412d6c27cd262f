"""Calibration sweeps with a CAN gantry: python-can's virtual bus, the simulated gantry and the
RF simulator stand in for the hardware."""

import csv
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("can", reason="python-can is part of the test extras")

from hippoloc.calibration.run import calibrate  # noqa: E402
from hippoloc.calibration.sweep import SimulatedRfReceiver, load_sweep_plan, run_sweep  # noqa: E402
from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.drivers.can_gantry import CanGantry, decode_xy, encode_xy  # noqa: E402
from hippoloc.drivers.simulated_gantry import SimulatedGantry  # noqa: E402
from hippoloc.errors import HippolocError  # noqa: E402

GRID = """format_version = 1
tank = "tank.toml"
dwell_s = {dwell}
settle_s = 0.0

[grid]
x_m = [0.6, 3.4]
y_m = [0.4, 2.0]
step_m = {step}
"""


@pytest.fixture
def grid(tmp_path, tank_text):
    def make(step=0.7, dwell=0.4):
        (tmp_path / "tank.toml").write_text(tank_text)
        (tmp_path / "grid.toml").write_text(GRID.format(step=step, dwell=dwell))
        return tmp_path / "grid.toml"
    return make


def test_frame_encoding_round_trips(example_tank):
    from hippoloc.config import load_tank_config

    cfg = load_tank_config(example_tank).gantry
    for order in ("little", "big"):
        c = replace(cfg, byte_order=order)
        data = encode_xy([1.2345, -0.5], c)
        assert len(data) == 8
        np.testing.assert_allclose(decode_xy(data, c), [1.2345, -0.5])
    assert encode_xy([0.0001, 0], cfg)[:4] == (1).to_bytes(4, "little", signed=True)


def _rig(plan, name, **faults):
    cfg = replace(plan.tank.gantry, interface="virtual", **faults.pop("cfg", {}))
    sim = SimulatedGantry(name, cfg, start_xy=plan.points_xy[0], **faults).start()
    return sim, CanGantry(name, cfg)


def test_sweep_records_a_calibration_dataset(grid, tmp_path):
    plan = load_sweep_plan(grid(step=0.7, dwell=0.4))
    sim, gantry = _rig(plan, "t-sweep")
    try:
        counts = run_sweep(plan, gantry, SimulatedRfReceiver(plan.tank, seed=3), tmp_path / "out",
                           record_iq=True, log=lambda *_: None)
    finally:
        gantry.close()
        sim.stop()
    assert counts["recorded_now"] == len(plan.points_xy) == 15
    ds = load_dataset(tmp_path / "out")
    t, rss, snr = ds.rss()
    assert t.size == 15 * 2 and np.all(np.diff(t) > 0)
    result = calibrate(ds)
    assert all(f.n_positions >= 4 for f in result.fits)
    from hippoloc.iq import open_sigmf

    raw = sorted((tmp_path / "out" / "iq").glob("point-*.sigmf-meta"))
    assert len(raw) == 15
    rec = open_sigmf(raw[3])
    assert len(rec.captures) == 2 and rec.n_samples == 2 * 8192     # two bursts kept raw


def test_gantry_that_stops_answering_ends_the_sweep_and_keeps_the_points(grid, tmp_path):
    plan = load_sweep_plan(grid())
    sim, gantry = _rig(plan, "t-silent", stop_after_moves=3, cfg={"response_timeout_s": 0.5})
    try:
        with pytest.raises(HippolocError, match="stopped answering"):
            run_sweep(plan, gantry, SimulatedRfReceiver(plan.tank, seed=1), tmp_path / "out", log=lambda *_: None)
    finally:
        gantry.close()
        sim.stop()
    rows = list(csv.reader(open(tmp_path / "out" / "sweep.csv")))[1:]
    assert [int(r[0]) for r in rows] == [0, 1, 2]
    assert load_dataset(tmp_path / "out").rss()[0].size == 3 * 2


def test_gantry_off_target_ends_the_sweep(grid, tmp_path):
    plan = load_sweep_plan(grid())
    sim, gantry = _rig(plan, "t-off", offset_m=0.01, cfg={"settle_timeout_s": 1.0})
    try:
        with pytest.raises(HippolocError, match=r"off by 10\.0 mm"):
            run_sweep(plan, gantry, SimulatedRfReceiver(plan.tank, seed=1), tmp_path / "out", log=lambda *_: None)
    finally:
        gantry.close()
        sim.stop()


def _sweep_cmd(grid_path, out):
    return [sys.executable, "-m", "hippoloc", "calibrate", "--sweep", str(grid_path), "--gantry", "sim",
            "--simulate-rf", "--out", str(out)]


def _done(out):
    try:
        return len(list(csv.reader(open(out / "sweep.csv")))) - 1
    except FileNotFoundError:
        return 0


def test_killed_sweep_resumes_with_every_point_exactly_once(grid, tmp_path):
    grid_path = grid(step=0.7, dwell=0.4)
    out = tmp_path / "out"
    proc = subprocess.Popen(_sweep_cmd(grid_path, out), cwd="/", stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while _done(out) < 4 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()
    os.kill(proc.pid, signal.SIGKILL)            # a real kill, mid-sweep
    proc.wait()
    killed_at = _done(out)
    assert 4 <= killed_at < 15
    r = subprocess.run(_sweep_cmd(grid_path, out), cwd="/", capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"resuming: {killed_at} of 15" in r.stdout
    points = [int(row[0]) for row in list(csv.reader(open(out / "sweep.csv")))[1:]]
    assert sorted(points) == list(range(15)) and len(points) == 15
    rss_rows = list(csv.DictReader(open(out / "rss.csv")))
    per_point = np.bincount([int(row["point"]) for row in rss_rows], minlength=15)
    assert np.all(per_point == 2), per_point     # dwell 0.4 s at 5 Hz: two readings, once
    truth_rows = list(csv.DictReader(open(out / "truth.csv")))
    assert [row["t_s"] for row in truth_rows] == [row["t_s"] for row in rss_rows]
    assert np.all(np.diff([float(row["t_s"]) for row in rss_rows]) > 0)


def test_a_second_sweep_into_the_same_folder_is_refused_while_the_first_runs(grid, tmp_path):
    """Two real processes (issue 32: a sweep restarted while the first still ran recorded every
    point twice, both exited 0, and the dataset was refused by replay). The second is refused
    at once, naming the first's pid; the first ends with each point once; once it has ended (or
    been killed: the kernel drops the lock, test above) a sweep may resume there."""
    grid_path = grid(step=0.7, dwell=0.4)
    out = tmp_path / "out"
    first = subprocess.Popen(_sweep_cmd(grid_path, out), cwd="/", stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while _done(out) < 1 and time.monotonic() < deadline and first.poll() is None:
        time.sleep(0.05)
    assert first.poll() is None, first.stderr.read().decode()
    second = subprocess.run(_sweep_cmd(grid_path, out), cwd="/", capture_output=True, text=True, timeout=60)
    still_running = first.poll() is None
    assert first.wait(timeout=120) == 0, first.stderr.read().decode()
    assert still_running
    assert second.returncode == 2, second.stderr
    err = second.stderr.strip().splitlines()
    assert len(err) == 1 and f"a sweep is being written here by pid {first.pid}" in err[0], err
    points = [int(row[0]) for row in list(csv.reader(open(out / "sweep.csv")))[1:]]
    assert sorted(points) == list(range(15))
    assert load_dataset(out).rss_path is not None
    again = subprocess.run(_sweep_cmd(grid_path, out), cwd="/", capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "sweep complete" in again.stdout.lower() + again.stderr.lower(), again


def test_sweep_bad_inputs(grid, tmp_path, capsys):
    from hippoloc.cli import main

    g = grid()
    text = g.read_text()
    g.write_text(text.replace("x_m = [0.6, 3.4]", "x_m = [0.6, 4.4]"))
    assert main(["calibrate", "--sweep", str(g), "--gantry", "sim", "--simulate-rf", "--out", str(tmp_path / "o")]) == 2
    assert "is outside the tank" in capsys.readouterr().err
    g.write_text(text)
    assert main(["calibrate", "--sweep", str(g), "--simulate-rf", "--out", str(tmp_path / "o")]) == 2
    assert "--sweep needs --gantry" in capsys.readouterr().err
    assert main(["calibrate", "--sweep", str(g), "--gantry", "can0", "--out", str(tmp_path / "o")]) == 2
    assert "use --simulate-rf" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    # issue 12: a sweep's --out onto another dataset rewrote its truth, manifest and tank
    other = tmp_path / "other"
    other.mkdir()
    (other / "dataset.toml").write_text("format_version = 1\n")
    (other / "truth.csv").write_text("t_s,x_m,y_m,z_m\n0,1,1,0.4\n")
    before = {p.name: p.read_bytes() for p in other.iterdir()}
    assert main(["calibrate", "--sweep", str(g), "--gantry", "sim", "--simulate-rf", "--out", str(other)]) == 2
    assert "no sweep.csv: not a sweep to resume" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in other.iterdir()} == before
