"""The command line end to end, and every bad-input path: one line naming the file and the
problem, a non-zero exit, and no output left half-written."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hippoloc.cli import main


def run(*args, cwd=None):
    # Run outside the checkout: 'python -m' puts the working directory on sys.path.
    return subprocess.run([sys.executable, "-m", "hippoloc", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd or "/")


def test_help_on_every_command_shows_an_example():
    for cmd in (["replay"], ["simulate", "em"], ["crlb"], ["check"]):
        r = run(*cmd, "--help")
        assert r.returncode == 0 and "example:" in r.stdout, cmd
    r = run("--help")
    assert "simulate" in r.stdout and "replay" in r.stdout and "crlb" in r.stdout


def test_replay_writes_outputs(sim_inside, tmp_path, capsys):
    out, plot, summ = tmp_path / "e.csv", tmp_path / "fig.png", tmp_path / "s.json"
    assert main(["replay", str(sim_inside), "--method", "pf", "--out", str(out), "--plot", str(plot),
                 "--summary-json", str(summ), "--no-progress"]) == 0
    s = json.loads(summ.read_text())
    for key in ("rmse_m", "median_m", "p95_m", "crlb_rms_m", "update_rate_hz", "within_2sigma"):
        assert isinstance(s[key], float), key
    lines = out.read_text().splitlines()
    assert lines[0] == "t_s,x_m,y_m,z_m,pxx_m2,pxy_m2,pxz_m2,pyy_m2,pyz_m2,pzz_m2,hpl_m,integrity"
    assert len(lines) == s["readings_used"] + 1
    assert plot.read_bytes()[:4] == b"\x89PNG"
    assert "rmse_m" in capsys.readouterr().out
    assert not list(tmp_path.glob(".*tmp"))


def test_simulate_and_crlb_commands(tmp_path, example_tank):
    r = run("simulate", "em", tmp_path / "d", "--scenario", "static", "--rate-hz", "1", "--seed", "2")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "d" / "dataset.toml").is_file()
    r = run("crlb", example_tank, "--plot", tmp_path / "map.png")
    assert r.returncode == 0, r.stderr
    assert "median inside" in r.stdout and (tmp_path / "map.png").is_file()
    r = run("check", tmp_path / "d")
    assert r.returncode == 0 and "capture(s)" in r.stdout


def _expect_error(args, pattern, capsys, outputs=()):
    code = main([str(a) for a in args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("hippoloc: error: "), err
    assert pattern in err, err
    for o in outputs:
        assert not o.exists(), o
        assert not list(o.parent.glob(f".{o.name}*")), "temporary file left behind"


def _replay_args(ds, tmp_path):
    outs = (tmp_path / "out" / "e.csv", tmp_path / "out" / "f.png", tmp_path / "out" / "s.json")
    return (["replay", ds, "--out", outs[0], "--plot", outs[1], "--summary-json", outs[2]], outs)


DAMAGE = {
    "missing iq file": (lambda d: (d / "em.sigmf-data").unlink(), "data file em.sigmf-data not found"),
    "truncated iq": (lambda d: _truncate(d / "em.sigmf-data", 1001), "truncated"),
    "corrupt sigmf meta": (lambda d: (d / "em.sigmf-meta").write_text("{not json"), "corrupt SigMF metadata"),
    "wrong datatype": (lambda d: _edit(d / "em.sigmf-meta", '"cu8"', '"cf32_le"'), "core:datatype is 'cf32_le'"),
    "empty recording": (lambda d: (d / "em.sigmf-data").write_bytes(b""), "empty recording"),
    "nan in truth": (lambda d: _edit_line(d / "truth.csv", 5, "0.2,nan,1.0,0.4"), "truth.csv: line 5: x_m is nan"),
    "text in truth": (lambda d: _edit_line(d / "truth.csv", 3, "0.1,abc,1.0,0.4"), "line 3: x_m is 'abc', not a number"),
    "text in depth": (lambda d: _edit_line(d / "depth.csv", 2, "0.0,deep"), "depth.csv: line 2: depth_m is 'deep'"),
    "unknown beacon id": (lambda d: _edit(d / "true-model.toml", 'id = "B3"', 'id = "B9"'), "unknown beacon id(s) B9"),
    "manifest names missing file": (lambda d: (d / "truth.csv").unlink(), "ground_truth.path: names 'truth.csv', which does not exist"),
    "no manifest": (lambda d: (d / "dataset.toml").unlink(), "dataset manifest not found"),
    "manifest unknown key": (lambda d: _edit(d / "dataset.toml", 'tank = "tank.toml"', 'tank = "tank.toml"\ncolour = 1'), "dataset.toml: colour: unknown key"),
    "config error": (lambda d: _edit(d / "tank.toml", 'id = "B2"', 'id = "B1"'), "tank.toml: em.beacons[1].id: duplicate id 'B1'"),
    "calibration wrong version": (lambda d: _edit(d / "true-model.toml", "format_version = 1", "format_version = 7"), "true-model.toml: format_version: version 7 is not supported"),
    "calibration missing beacon": (lambda d: _drop_last_beacon(d / "true-model.toml"), "no calibration for beacon(s) B4"),
}


def _truncate(p, n):
    with open(p, "r+b") as f:
        f.truncate(p.stat().st_size - n)


def _edit(p, old, new):
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))


def _edit_line(p, lineno, new):
    lines = p.read_text().splitlines()
    lines[lineno - 1] = new
    p.write_text("\n".join(lines) + "\n")


def _drop_last_beacon(p):
    text = p.read_text()
    p.write_text(text[: text.rindex("[[beacons]]")])


@pytest.mark.parametrize("case", list(DAMAGE), ids=list(DAMAGE))
def test_bad_dataset_gives_one_line_and_no_output(dataset_copy, tmp_path, capsys, case):
    damage, pattern = DAMAGE[case]
    damage(dataset_copy)
    args, outs = _replay_args(dataset_copy, tmp_path)
    _expect_error(args, pattern, capsys, outs)


def test_existing_output_survives_a_failed_replay(dataset_copy, tmp_path, capsys):
    out = tmp_path / "e.csv"
    out.write_text("previous results\n")
    _truncate(dataset_copy / "em.sigmf-data", 1001)
    _expect_error(["replay", dataset_copy, "--out", out], "truncated", capsys)
    assert out.read_text() == "previous results\n"


def test_bad_arguments(sim_inside, tmp_path, capsys, example_tank):
    _expect_error(["replay", tmp_path / "nothing"], "dataset directory not found", capsys)
    _expect_error(["replay", sim_inside, "--particles", "0"], "--particles must be a finite number from 1", capsys)
    _expect_error(["replay", sim_inside, "--calibration", tmp_path / "none.toml"], "calibration file not found", capsys)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep")
    _expect_error(["simulate", "em", tmp_path / "full"], "output directory exists and is not empty", capsys)
    assert (tmp_path / "full" / "x").read_text() == "keep"
    _expect_error(["crlb", tmp_path / "none.toml"], "tank config not found", capsys)
    _expect_error(["check", tmp_path / "none.toml"], "tank config not found", capsys)


def test_recording_with_no_usable_reading(dataset_copy, tmp_path, capsys):
    # Every beacon below the SNR threshold: no estimate can be made, and no output is written.
    _edit(dataset_copy / "tank.toml", "snr_threshold_db = 6.0", "snr_threshold_db = 90.0")
    out = tmp_path / "e.csv"
    _expect_error(["replay", dataset_copy, "--out", out], "no estimates", capsys, [out])


def test_crlb_for_acoustic_geometry(example_tank, tmp_path):
    r = run("crlb", example_tank, "--sensor", "acoustic", "--tdoa-sigma-us", "2", "--plot", tmp_path / "a.png")
    assert r.returncode == 0, r.stderr
    assert "one cycle of TDOAs" in r.stdout and (tmp_path / "a.png").is_file()


def test_check_reports_a_datasets_audio(capsys):
    from pathlib import Path

    bundled = Path(__file__).resolve().parents[1] / "datasets" / "acoustic-reverb-water"
    assert main(["check", str(bundled)]) == 0
    assert "audio: 17.0 s at 117 kHz (water), 340 ground-truth rows" in capsys.readouterr().out


def test_outputs_never_destroy_inputs(dataset_copy, tmp_path, capsys):
    """Issue 12: `replay DS --out DS/truth.csv` replaced the ground truth; `calibrate DS --out
    DS/dataset.toml` destroyed the manifest; `--plot x.xyz` failed after the calibration was
    written. Each is now one line before any work, and nothing changes."""
    before = {p.name: p.read_bytes() for p in dataset_copy.iterdir() if p.is_file()}
    cases = [
        (["replay", dataset_copy, "--out", dataset_copy / "truth.csv"], "the dataset itself"),
        (["replay", dataset_copy, "--summary-json", dataset_copy / "dataset.toml"], "the dataset itself"),
        (["replay", dataset_copy, "--out", tmp_path], "is a directory"),
        (["replay", dataset_copy, "--out", tmp_path / "a.csv", "--summary-json", tmp_path / "a.csv"],
         "another output"),
        (["calibrate", dataset_copy, "--out", dataset_copy / "dataset.toml"], "the dataset itself"),
        (["calibrate", dataset_copy, "--out", tmp_path / "cal.toml", "--plot", tmp_path / "x.xyz"],
         ".png, .pdf or .svg"),
    ]
    for args, msg in cases:
        _expect_error(args, msg, capsys)
    assert not (tmp_path / "cal.toml").exists() and not (tmp_path / "a.csv").exists()
    assert {p.name: p.read_bytes() for p in dataset_copy.iterdir() if p.is_file()} == before


def test_a_replay_into_its_datasets_folder_can_be_run_again(dataset_copy, capsys):
    """Issue 19: `replay DIR --out DIR/est.csv` worked once, then refused ("would overwrite a
    file of the dataset itself"): a previous run's output is no file of the dataset. The
    dataset's own files stay refused (test_outputs_never_destroy_inputs)."""
    out = dataset_copy / "est.csv"
    assert main(["replay", str(dataset_copy), "--out", str(out)]) == 0
    first = out.read_bytes()
    assert main(["replay", str(dataset_copy), "--out", str(out)]) == 0
    assert out.read_bytes() == first and "error" not in capsys.readouterr().err


def test_absurd_numbers_are_refused_before_any_work(dataset_copy, example_tank, tmp_path, capsys):
    """Issue 12: NaN, inf and absurd numbers on the command line passed and failed later (or
    hung: `--resolution 1e-9` built 1e18 grid points, `--live --duration nan` never stopped)."""
    cases = [
        (["replay", dataset_copy, "--particles", "2000000"], "--particles must be a finite number"),
        (["replay", dataset_copy, "--process-noise", "nan"], "--process-noise must be a finite number"),
        (["localize", "--source", dataset_copy, "--speed", "nan"], "--speed must be a finite number"),
        (["localize", "--live", "--tank", example_tank, "--fake-sdr", dataset_copy, "--duration", "nan"],
         "--duration must be a finite number"),
        (["crlb", example_tank, "--resolution", "1e-9"], "--resolution must be a finite number"),
        (["crlb", example_tank, "--resolution", "0.0011"], "grid points"),
        (["simulate", "acoustic", tmp_path / "s", "--duration", "1e9"], "--duration must be a finite number"),
        (["simulate", "acoustic", tmp_path / "s", "--fs", "inf"], "--fs must be a finite number"),
        (["autopilot", "setup", "--autopilot", "ardusub", "--mavlink", "udpout:127.0.0.1:9",
          "--wait", "nan"], "--wait must be a finite number"),
        (["spectrum", dataset_copy, "--plot", tmp_path / "w.png", "--fft-size", "1000"], "power of two"),
    ]
    for args, msg in cases:
        _expect_error(args, msg, capsys)
    assert not (tmp_path / "s").exists()


def test_hostile_files_are_one_line(dataset_copy, tmp_path, capsys):
    """Issue 12's parser findings: deeply nested TOML/JSON (RecursionError), a CSV field over the
    csv module's limit, non-UTF-8 bytes in a CSV header, a timezone-naive core:datetime."""
    import json
    import shutil

    def fresh(name):
        d = tmp_path / name
        shutil.copytree(dataset_copy, d)
        return d

    d = fresh("nested-toml")
    (d / "dataset.toml").write_text("a = " + "[" * 100000 + "]" * 100000 + "\n")
    _expect_error(["replay", d], "nested too deeply", capsys)
    d = fresh("nested-json")
    meta = next(d.glob("*.sigmf-meta"))
    meta.write_text("[" * 100000 + "]" * 100000)
    _expect_error(["replay", d], "nested too deeply", capsys)
    d = fresh("naive-datetime")
    meta = next(d.glob("*.sigmf-meta"))
    m = json.loads(meta.read_text())
    m.pop("global").pop("core:sha512", None)
    for c in m["captures"]:
        c["core:datetime"] = c["core:datetime"].rstrip("Z")
    m["global"] = json.loads(next(dataset_copy.glob("*.sigmf-meta")).read_text())["global"]
    m["global"].pop("core:sha512", None)
    meta.write_text(json.dumps(m))
    _expect_error(["replay", d], "has no time zone", capsys)
    d = fresh("huge-field")
    (d / "truth.csv").write_text("t_s,x_m,y_m,z_m\n" + '"' + "1" * 200000 + '",1,1,1\n')
    _expect_error(["replay", d], "not a readable CSV", capsys)
    d = fresh("latin1")
    (d / "truth.csv").write_bytes(b"t_s,x_m,y_m,z_m\xe9\n0,1,1,1\n")
    _expect_error(["replay", d], "not UTF-8", capsys)


def test_an_empty_directory_never_becomes_a_file_and_a_full_disk_is_one_line(tmp_path, capsys, monkeypatch):
    """Issue 12: `--out EMPTYDIR` replaced the directory with a file (atomic_path renamed over
    it); an OSError such as ENOSPC at a write ended in a traceback."""
    import errno

    import hippoloc.csvio as csvio
    from hippoloc.cli import main

    d = tmp_path / "empty"
    d.mkdir()
    assert main(["track", "circle", "--revolutions", "0.05", "--out", str(d)]) == 2
    assert "is a directory" in capsys.readouterr().err and d.is_dir()
    out = tmp_path / "est.csv"
    out.write_text("previous\n")

    def full_disk(path, rows, hpl_m, states):
        with csvio.atomic_path(path) as tmp:
            tmp.write_text("half a fi")
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
    monkeypatch.setattr(csvio, "write_estimates", full_disk)
    ds = __import__("conftest").REPO / "datasets" / "em-rectangle-inside"
    assert main(["replay", str(ds), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0]
    assert out.read_text() == "previous\n" and [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_the_default_burst_is_the_recommended_one(tmp_path, example_tank):
    """Issue 19: `hippoloc burst --write burst.wav` wrote a 60 ms burst of seed 0 while the docs
    and the example tank recommend 30 ms of seed 7: the default is now the example tank's."""
    from hippoloc.acoustic.bursts import load_burst_file, make_burst
    from hippoloc.config import load_tank_config

    out = tmp_path / "burst.wav"
    assert main(["burst", "--write", str(out)]) == 0
    sched = load_tank_config(example_tank).acoustic.schedule
    want = make_burst(sched.burst, 117e3, sched.burst_duration_s, sched.burst_seed)
    got = load_burst_file(out, 117e3)
    assert got.size == want.size and np.corrcoef(got, want)[0, 1] > 0.999


def test_numeric_warnings_are_held_back_one_line_each_or_dropped_with_an_error(monkeypatch, capsys):
    """numpy's RuntimeWarnings (with their source line) no longer come before a command's one
    error line (issue 21); a command that succeeds says each once, with its count, at the end."""
    import warnings

    import hippoloc.commandline as commandline
    from hippoloc.errors import HippolocError

    tank = str(Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "tank.toml")

    def overflow():
        with warnings.catch_warnings():
            warnings.simplefilter("always")       # as a fresh process sees each place's first
            for _ in range(3):
                np.float64(1e300) * np.float64(1e300)

    def fails(args):
        overflow()
        raise HippolocError("the one line")

    def succeeds(args):
        overflow()
        print("done")
        return 0

    monkeypatch.setattr(commandline, "_check", fails)
    assert main(["check", tank]) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == ["hippoloc: error: the one line"]
    monkeypatch.setattr(commandline, "_check", succeeds)
    assert main(["check", tank]) == 0
    out, err = capsys.readouterr()
    assert out == "done\n"
    assert len(err.splitlines()) == 1 and err.startswith("hippoloc: warning: numeric: overflow encountered")
    assert "3 times" in err


def test_an_error_quoting_a_huge_or_multiline_value_is_still_one_short_line(tmp_path, capsys):
    """Issue 21: a 200 kB mission value was echoed whole; a value with a newline made two lines."""
    from hippoloc.cli import ERROR_MAX_CHARS

    examples = Path(__file__).resolve().parents[1] / "hippoloc" / "examples"
    (tmp_path / "tank.toml").write_text((examples / "tank.toml").read_text())
    text = (examples / "mission.toml").read_text()
    for value in ("Y" * 200_000, "hold\\nExecStart=x"):
        (tmp_path / "m.toml").write_text(text.replace('action = "hold"', f'action = "{value}"', 1))
        assert main(["command", str(tmp_path / "m.toml"), "--dry-run"]) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and len(err) < ERROR_MAX_CHARS + 100, err[:300]
        assert "step[3].action" in err


@pytest.mark.parametrize("speed, ok", [(343.0, False), (1480.0, True)])
def test_crlb_checks_the_calibrations_sound_speed_against_water(tmp_path, capsys, example_tank, speed, ok):
    """`crlb --sensor acoustic` took a water calibration's 343 m/s (air) and reported a bound 4x
    too good; replay refused the same file (issue 32). The bound is for the tank's water: the
    calibration's speed is checked as replay checks it, and a water speed still passes."""
    cal = tmp_path / "cal.toml"
    cal.write_text(f"format_version = 1\n\n[acoustic]\nsound_speed_m_per_s = {speed}\n")
    args = ["crlb", example_tank, "--sensor", "acoustic", "--calibration", cal, "--resolution", "0.1"]
    if ok:
        assert main([str(a) for a in args]) == 0
        assert "sqrt(trace CRLB)" in capsys.readouterr().out
    else:
        _expect_error(args, "cal.toml", capsys)


def test_a_missing_extra_is_one_line_naming_it(tmp_path, monkeypatch, capsys, tank_text):
    """python-can or dask not installed: `calibrate --sweep --gantry sim` and `explore campaign`
    were tracebacks (issue 32); now one line with the extra to install, and nothing made."""
    import sys as _sys

    (tmp_path / "tank.toml").write_text(tank_text)
    (tmp_path / "grid.toml").write_text('format_version = 1\ntank = "tank.toml"\ndwell_s = 0.4\n\n'
                                        '[grid]\npoints_m = [[1.0, 1.0], [2.0, 1.0]]\n')
    monkeypatch.setitem(_sys.modules, "can", None)          # import can -> ModuleNotFoundError
    out = tmp_path / "swc"
    _expect_error(["calibrate", "--sweep", tmp_path / "grid.toml", "--gantry", "sim", "--simulate-rf", "--out", out],
                  "pip install 'hippoloc[can]'", capsys)
    assert not out.exists()
    for name in ("dask", "dask.distributed", "distributed"):
        monkeypatch.setitem(_sys.modules, name, None)
    camp = tmp_path / "camp"
    scenario = Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"
    _expect_error(["explore", "campaign", scenario, "--runs", "2", "--out", camp],
                  "campaign needs dask, which is not installed: pip install 'hippoloc[campaign]'", capsys)
    assert not camp.exists()


def test_a_missing_module_that_is_no_extra_is_not_hidden(monkeypatch):
    """The other side: a module no extra provides is a fault of hippoloc's own and keeps its
    traceback (not dressed up as an install hint)."""
    import hippoloc.cli as cli

    def broken(args):
        raise ModuleNotFoundError("No module named 'hippoloc_internal_x'", name="hippoloc_internal_x")

    monkeypatch.setattr(cli, "parser", lambda: type("P", (), {"parse_args": lambda self, a: type(
        "A", (), {"func": staticmethod(broken), "command": "x", "_path_options": ((), ())})()})())
    with pytest.raises(ModuleNotFoundError):
        cli.main(["x"])


def test_ctrl_c_while_the_modules_import_is_one_line():
    """Ctrl-C in the first seconds (the commands' modules importing) printed a traceback: the
    entry guards the import itself (hippoloc/launch.py). The SIGINT comes as hippoloc.cli
    starts to import."""
    code = """
import builtins, os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)   # as a terminal's (a background job ignores it)
real = builtins.__import__
def hook(name, globals=None, locals=None, fromlist=(), level=0):
    if name == "cli" and level == 1:
        os.kill(os.getpid(), signal.SIGINT)
    return real(name, globals, locals, fromlist, level)
builtins.__import__ = hook
from hippoloc.launch import main
sys.exit(main())
"""
    r = subprocess.run([sys.executable, "-c", code, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 130, (r.returncode, r.stderr)
    assert r.stderr.strip() == "hippoloc: interrupted", r.stderr


def test_out_of_memory_names_the_processs_limit_when_there_is_one(monkeypatch, capsys):
    """Under a memory limit the message blamed the machine (issue 32): with an address-space
    limit set it names that limit; without any limit, the machine."""
    import resource

    import hippoloc.cli as cli

    def hungry(args):
        raise MemoryError

    fake_args = type("A", (), {"func": staticmethod(hungry), "command": "x", "_path_options": ((), ())})()
    monkeypatch.setattr(cli, "parser", lambda: type("P", (), {"parse_args": lambda self, a: fake_args})())
    monkeypatch.setattr(resource, "getrlimit", lambda what: (512 * 2 ** 20, resource.RLIM_INFINITY))
    assert cli.main(["x"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "hippoloc: error: out of memory (this process may use 512 MiB of address space (ulimit -v); raise the limit)"
    monkeypatch.setattr(resource, "getrlimit", lambda what: (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    real_open = open

    def no_cgroup_limit(path, *a, **k):
        if str(path).endswith("memory.max"):
            import io
            return io.StringIO("max\n")
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", no_cgroup_limit)
    assert cli.main(["x"]) == 2
    assert "far larger than this machine holds" in capsys.readouterr().err
