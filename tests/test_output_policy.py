"""An output is never an input of the run (issue 21): by path, through a symbolic link and
through a hard link, for replay's calibration, localize's dataset, follow's path and tank and
track's trajectory; one line, exit 2, the input as it was."""

import os
import shutil

import pytest

from hippoloc.cli import main

from conftest import REPO

DATASET = REPO / "datasets" / "em-rectangle-inside"
PATH = REPO / "hippoloc" / "examples" / "paths" / "tank-loop.toml"


def _one_line(capsys, said):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0], err


@pytest.mark.parametrize("how", ["same", "symlink", "hardlink"])
def test_replay_will_not_overwrite_its_calibration(tmp_path, capsys, how):
    cal = tmp_path / "cal.toml"
    shutil.copyfile(DATASET / "true-model.toml", cal)
    before = cal.read_bytes()
    out = {"same": cal, "symlink": tmp_path / "link.toml", "hardlink": tmp_path / "hard.toml"}[how]
    if how == "symlink":
        out.symlink_to(cal)
    elif how == "hardlink":
        os.link(cal, out)
    assert main(["replay", str(DATASET), "--calibration", str(cal), "--out", str(out), "--no-progress"]) == 2
    _one_line(capsys, "an input of this run")
    assert cal.read_bytes() == before


def test_localize_will_not_overwrite_the_datasets_truth(tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(DATASET, ds)
    before = (ds / "truth.csv").read_bytes()
    assert main(["localize", "--source", str(ds), "--out", str(ds / "truth.csv")]) == 2
    _one_line(capsys, "a file of the dataset itself")
    (tmp_path / "t.csv").symlink_to(ds / "truth.csv")
    assert main(["localize", "--source", str(ds), "--out", str(tmp_path / "t.csv")]) == 2
    _one_line(capsys, "a file of the dataset itself")
    assert (ds / "truth.csv").read_bytes() == before


def test_follow_and_track_will_not_overwrite_their_inputs(tmp_path, capsys):
    path = tmp_path / "loop.toml"
    shutil.copyfile(PATH, path)
    shutil.copyfile(REPO / "hippoloc" / "examples" / "tank.toml", tmp_path / "tank.toml")
    path.write_text(path.read_text().replace('tank = "../tank.toml"', 'tank = "tank.toml"'))
    before = path.read_bytes(), (tmp_path / "tank.toml").read_bytes()
    for out in (path, tmp_path / "tank.toml"):
        assert main(["follow", str(path), "--out", str(out)]) == 2
        _one_line(capsys, "an input of this run")
    traj = tmp_path / "traj.csv"
    traj.write_text("t,x,y,z\n" + "".join(f"{k},{1 + 0.1 * k},1,0.5\n" for k in range(8)))
    assert main(["track", str(traj), "--out", str(traj)]) == 2
    _one_line(capsys, "an input of this run")
    assert (path.read_bytes(), (tmp_path / "tank.toml").read_bytes()) == before
    assert traj.read_text().startswith("t,x,y,z")


@pytest.mark.parametrize("argv, said", [
    (["burst", "--duration", "1e-320"], "--duration must be a finite number from 0.0001 to 10 s"),
    (["burst", "--fs", "1e-320"], "--fs must be a finite number from 1000 to 1e+07 Hz"),
    (["burst", "--fs", "1000", "--duration", "0.001"], "a burst needs at least 16"),
    (["burst", "--sound-speed", "1"], "--sound-speed must be a finite number from 300 to 1700 m/s"),
    (["command", str(REPO / "hippoloc" / "examples" / "mission.toml"), "--mavlink", "udpout:127.0.0.1:9",
      "--allow-unsigned", "--wait", "inf"], "--wait must be a finite number"),
    (["follow", str(PATH), "--wait", "1e300"], "--wait must be a finite number"),
    (["track", "circle", "--wait", "inf"], "--wait must be a finite number"),
    (["follow", str(PATH), "--live", "--process-noise", "nan"], "--process-noise must be a finite number"),
    (["localize", "--live", "--tank", str(REPO / "hippoloc" / "examples" / "tank.toml"), "--fake-sdr",
      str(DATASET), "--depth", "nan"], "--depth must be a finite number from 0 to 1.2 m"),
])
def test_absurd_numbers_on_the_command_line_are_one_line(argv, said, capsys):
    """Numbers that made a traceback or a wait without end (issue 21): refused before anything runs."""
    assert main(argv) == 2
    _one_line(capsys, said)
