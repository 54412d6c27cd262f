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


def _leaves(parser, prefix=()):
    import argparse

    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, child in a.choices.items():
                if any(isinstance(b, argparse._SubParsersAction) for b in child._actions):
                    yield from _leaves(child, prefix + (name,))
                else:
                    yield prefix + (name,), child


def test_every_path_option_of_every_command_is_classified_by_the_output_policy():
    """By construction (issue 21): each option naming a file or directory is an output or an
    input in commandline's table, so main() checks it before the command runs; a new option
    that names a file (a Path type, or out/plot/write/record/summary in its name) and is in
    neither fails here until it is classified."""
    import re
    from pathlib import Path

    from hippoloc.cli import parser
    from hippoloc.commandline import INPUT_DESTS, OUTPUT_DESTS

    unclassified = []
    for name, sp in _leaves(parser()):
        for a in sp._actions:
            takes_a_name = a.nargs != 0 and not a.choices       # not a flag, not one of a few words
            names_a_file = a.type is Path or (takes_a_name and re.search(r"out|plot|write|record|summary|dir", a.dest))
            if names_a_file and a.dest not in OUTPUT_DESTS | INPUT_DESTS:
                unclassified.append((" ".join(name), a.dest))
    assert unclassified == [], unclassified


def _argv_aliasing(name, sp, out_dest, victim, alias):
    """A command line of ``name`` that parses: every required argument the file ``victim`` (or
    root for --user), the output ``out_dest`` the file ``alias``; where no required argument
    is an input, the first optional input is given as ``victim``."""
    from hippoloc.commandline import INPUT_DESTS, OUTPUT_DESTS

    argv, gave_input = list(name), False
    for a in sp._actions:
        if a.dest == "help":
            continue
        positional = not a.option_strings
        if a.dest == out_dest:
            argv += ([str(alias)] if positional else [a.option_strings[0], str(alias)])
        elif positional and a.nargs not in ("?", "*", "...") and not a.choices:
            argv.append(str(victim))
            gave_input |= a.dest in INPUT_DESTS
        elif a.required and a.option_strings and a.dest in OUTPUT_DESTS:   # another output: a fresh name
            argv += [a.option_strings[0], str(victim.with_name(f"other-{a.dest}.png"))]
        elif a.required and a.option_strings:
            argv += [a.option_strings[0], "root" if a.dest == "user" else str(victim)]
            gave_input |= a.dest in INPUT_DESTS
    if not gave_input:
        first = next(a for a in sp._actions if a.dest in INPUT_DESTS and a.option_strings and not a.choices)
        argv += [first.option_strings[0], str(victim)]
    return argv


def test_every_output_option_of_every_command_refuses_an_input_of_the_run(tmp_path, capsys):
    """For every command and every output option it has (walked from the parser, not listed
    by hand): the output aliased to an input of the same run (the file itself, a symbolic
    link to it) is one line naming the output's option and exit 2, before anything runs; the
    input is untouched."""
    from hippoloc.cli import parser
    from hippoloc.commandline import path_options

    victim = tmp_path / "input.toml"
    victim.write_text((REPO / "hippoloc" / "examples" / "tank.toml").read_text())
    before = victim.read_bytes()
    link = tmp_path / "link.toml"
    link.symlink_to(victim)
    checked = set()
    for name, sp in _leaves(parser()):
        outputs, inputs = path_options(sp)
        if not inputs:
            continue
        for dest, flag in outputs:
            for alias in (victim, link):
                argv = _argv_aliasing(name, sp, dest, victim, alias)
                assert main(argv) == 2, argv
                err = capsys.readouterr().err.strip().splitlines()
                assert len(err) == 1 and "an input of this run" in err[0] and flag in err[0], (argv, err)
                checked.add((" ".join(name), flag))
    assert victim.read_bytes() == before
    commands = {c for c, _ in checked}
    assert {"replay", "calibrate", "rss", "spectrum", "follow", "track", "crlb", "simulate em", "simulate acoustic",
            "explore run", "explore campaign", "install-service", "localize"} <= commands, sorted(checked)
    assert len(checked) >= 25, sorted(checked)


def test_outputs_aliased_to_each_other_or_to_a_socket_are_refused(tmp_path, capsys):
    import socket

    out = tmp_path / "x.json"
    assert main(["replay", str(DATASET), "--out", str(out), "--summary-json", str(out), "--no-progress"]) == 2
    _one_line(capsys, "another output")
    sock = tmp_path / "s.sock"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(sock))
        assert main(["track", "circle", "--summary-json", str(sock)]) == 2
        _one_line(capsys, "is a socket")
    assert not out.exists()


def test_a_read_only_output_is_not_replaced(tmp_path, capsys):
    """A read-only file in a writable directory was replaced by the rename (issue 21)."""
    out = tmp_path / "keep.json"
    out.write_text("{}")
    out.chmod(0o444)
    assert main(["track", "circle", "--revolutions", "0.1", "--summary-json", str(out)]) == 2
    _one_line(capsys, "--summary-json: is read-only")
    assert out.read_text() == "{}"
    out.chmod(0o644)                     # writable again: replaced
    assert main(["track", "circle", "--revolutions", "0.1", "--summary-json", str(out)]) == 0
    assert out.read_text() != "{}"


def test_a_run_that_fails_before_any_estimate_leaves_no_partial_and_says_one_line(tmp_path, capsys):
    """localize --source with a bad WAV printed two lines and left a header-only
    est.csv.partial (issue 21): one line, nothing written."""
    ds = tmp_path / "ds"
    shutil.copytree(REPO / "datasets" / "acoustic-reverb-water", ds)
    (ds / "audio.wav").write_bytes(b"RIFF" + bytes(96))
    assert main(["localize", "--source", str(ds), "--out", str(tmp_path / "est.csv")]) == 2
    _one_line(capsys, "audio.wav")
    assert not (tmp_path / "est.csv").exists() and not (tmp_path / "est.csv.partial").exists()


def test_a_live_recording_that_failed_before_its_first_block_leaves_nothing(tmp_path, capsys, monkeypatch):
    """A failed live `--record rec/{0}` (no dongle) left rec/{0}/ with a manifest and an empty
    recording (issue 21): the run's one error line, and the directories it made are gone;
    a directory that was there before stays."""
    import hippoloc.localization.live_inputs as live_inputs

    real = live_inputs.sdr_source

    def no_dongle(tank, origin, log, fake_dataset=None, device_factory=None):
        def unplugged():
            raise OSError("usb_open error -4")
        src = real(tank, origin, log, device_factory=unplugged)
        src.max_retries, src.backoff_s = 1, (0.01,)
        return src

    monkeypatch.setattr(live_inputs, "sdr_source", no_dongle)
    kept = tmp_path / "kept"
    kept.mkdir()
    record = kept / "rec" / "{0}"
    assert main(["localize", "--live", "--em", "--tank", str(REPO / "hippoloc" / "examples" / "tank.toml"),
                 "--record", str(record), "--duration", "2"]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("hippoloc: error")]
    assert len(err) == 1 and "RTL-SDR" in err[0], err
    assert kept.is_dir() and list(kept.iterdir()) == []


def test_no_output_replaces_a_sigmf_recordings_samples(tmp_path, capsys):
    """A SigMF recording is its metadata and its samples: `replay DS --out LINK` with LINK to
    DS/em.sigmf-data was taken (the fuzzer's alias cases); both files are the dataset's."""
    ds = tmp_path / "ds"
    shutil.copytree(DATASET, ds)
    for name in ("em.sigmf-data", "em.sigmf-meta"):
        link = tmp_path / f"link-{name}"
        link.symlink_to(ds / name)
        assert main(["replay", str(ds), "--out", str(link), "--no-progress"]) == 2
        _one_line(capsys, "a file of the dataset itself")
        assert link.is_symlink()


@pytest.mark.parametrize("fake, name", [("--fake-sdr", "em.sigmf-data"), ("--fake-sdr", "dataset.toml"),
                                        ("--fake-mic", "audio.wav")])
def test_live_will_not_overwrite_the_dataset_its_fake_input_plays(tmp_path, capsys, fake, name):
    """`--fake-sdr ds --out ds/em.sigmf-data` replaced the recording it played (issue 32): the
    fake input's dataset files are inputs like any other; refused before anything runs."""
    src = REPO / "datasets" / ("em-rectangle-inside" if fake == "--fake-sdr" else "acoustic-reverb-water")
    ds = tmp_path / "ds"
    shutil.copytree(src, ds)
    target = ds / name
    assert target.exists()
    before = target.read_bytes()
    assert main(["localize", "--live", "--tank", str(ds / "tank.toml"), fake, str(ds), "--duration", "1",
                 "--out", str(target)]) == 2
    _one_line(capsys, f"a file of the {fake} dataset")
    assert target.read_bytes() == before


def test_live_writes_beside_the_dataset_its_fake_input_plays(tmp_path, capsys):
    """The other side of the check: a new file in the played dataset's folder is no file of it."""
    ds = tmp_path / "ds"
    shutil.copytree(REPO / "datasets" / "em-rectangle-inside", ds)
    assert main(["localize", "--live", "--tank", str(ds / "tank.toml"), "--fake-sdr", str(ds), "--duration", "0.5",
                 "--out", str(ds / "live.csv")]) in (0, 3)
    assert (ds / "live.csv").read_text().startswith("t_s,")
