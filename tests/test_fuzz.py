"""Issue 12's fuzzing suite, fast subset: every input kind, six seeds each, through the
mutator and judge of tests/fuzzing.py (one error line, or complete finite outputs, and the
inputs untouched; never a traceback, a hang or a silent NaN). The long run is
`python studies/fuzz.py --seeds 40`."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fuzzing  # noqa: E402

SEEDS = range(6)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    fuzzing.environment()
    return fuzzing.make_base(tmp_path_factory.mktemp("fuzz"))


@pytest.mark.parametrize("kind", fuzzing.KINDS)
def test_every_mutated_input_is_one_clean_line_or_a_sane_result(base, tmp_path, kind):
    findings = []
    for seed in SEEDS:
        out = fuzzing.run_case(fuzzing.make_case(base, tmp_path / "case", kind, seed), timeout_s=60)
        if out.finding:
            findings.append(f"seed {seed} {out.result}: {out.case.mutation}\n  {' '.join(out.case.argv)}\n"
                            f"  {out.detail[:2000]}")
    assert not findings, "\n".join(findings)


def test_the_judge_catches_what_it_must(base, tmp_path, monkeypatch):
    """The judge itself: a traceback, a hang, two error lines and a NaN output are findings."""
    import time

    import hippoloc.commandline as cli              # where the check command's code lives

    case = fuzzing.make_case(base, tmp_path / "c", "tank", 1)      # `hippoloc check TANK`
    assert case.argv[0] == "check"
    case.argv = ["replay", "--no-such-option-and", "no dataset"]
    assert fuzzing.run_case(case).result == "error"                 # argparse: one line now
    case.argv = ["check", str(base / "files" / "tank.toml")]
    monkeypatch.setattr(cli, "_check", lambda args: 1 / 0)
    assert fuzzing.run_case(case).result == "traceback"
    monkeypatch.setattr(cli, "_check", lambda args: time.sleep(5))
    assert fuzzing.run_case(case, timeout_s=0.2).result == "hang"

    def two_lines(args):
        print("hippoloc: error: one", file=sys.stderr)
        raise cli.HippolocError("two")
    monkeypatch.setattr(cli, "_check", two_lines)
    assert fuzzing.run_case(case).result == "not one line"
    nan_out = case.outputs = [tmp_path / "x.csv"]
    nan_out[0].write_text("t_s,x_m\n0,nan\n")
    assert fuzzing._output_problem(nan_out[0]) == "x.csv: NaN or infinite values"
    (tmp_path / "y.json").write_text('{"a": [1, Infinity]}')
    assert "NaN or infinite" in fuzzing._output_problem(tmp_path / "y.json")


@pytest.mark.parametrize("kind", [k for k in fuzzing.KINDS if k != "cli"])
def test_the_unmutated_base_inputs_succeed(base, tmp_path, kind):
    """Else a kind would only ever test one early error (a missing file) and not its reader."""
    # the commands differ by seed for these kinds (replay, check, crlb ...); one for the rest
    for seed in range({"tank": 3, "manifest": 4, "sigmf_meta": 3, "iq_data": 2}.get(kind, 1)):
        out = fuzzing.run_case(fuzzing.make_case(base, tmp_path / "case", kind, seed, mutate=False))
        assert out.result == "ok", (seed, out.case.argv, out.result, out.detail[:1500])


def test_the_plausibility_tables_edges(base, tmp_path):
    """Cases made from hippoloc/plausible.py's table: every field it names, just outside each
    edge, is one error naming the field; on the edge, not refused for it (the scenario's edges
    inside run whole missions: the long run, studies/fuzz.py, does those)."""
    findings = []
    for edge in fuzzing.edge_cases(inside=True):
        if edge.inside and edge.kind == "scenario":
            continue
        # a refusal comes at once, when the file is read: an edge value that is taken may run
        # on (a path at 0.01 m/s for hours) and is stopped after 5 s, judged not refused
        out = fuzzing.run_case(fuzzing.make_edge_case(base, tmp_path / "edge", edge), timeout_s=5 if edge.inside else 30)
        problem = fuzzing.judge_edge(edge, out)
        if problem:
            findings.append(f"{out.case.mutation}: {problem}\n  {' '.join(out.case.argv)}")
    assert not findings, "\n".join(findings)


def test_the_fuzzer_finds_each_plausibility_check_when_it_is_taken_out(base, tmp_path, monkeypatch):
    """The fuzzer's own mutation test: with the table's check re-introducing the defects (it
    passes every value), every edge case outside a range is a finding (accepted, a traceback
    or a hang), none slips through as a clean error naming its field."""
    import hippoloc.plausible as plausible

    monkeypatch.setattr(plausible, "check", lambda value, kind, field: value)
    missed = []
    for edge in fuzzing.edge_cases(inside=False)[::2]:          # one edge of each field: above its range
        if edge.kind == "scenario" and edge.key.endswith("diffusion_m2_s") and edge.value > 1:
            continue        # 1.001 m^2/s without the check is a mission of ~15 s: run by studies/fuzz.py
        out = fuzzing.run_case(fuzzing.make_edge_case(base, tmp_path / "edge", edge), timeout_s=5)
        if fuzzing.judge_edge(edge, out) is None:
            missed.append(f"{out.case.mutation}: {out.result} {out.detail[:200]}")
    assert not missed, "\n".join(missed)


def test_the_fuzzer_finds_numpy_warnings_before_the_error_line(base, tmp_path, monkeypatch):
    """Issue 21's messy error: numpy's RuntimeWarning and its source line printed before the
    one error line. A vehicle with damping 1e300 (the table's check taken out, so that the
    dynamics overflow before the divergence error): with hippoloc.cli holding numeric warnings
    back it is one error line; with the hold taken out (the defect re-introduced) the fuzzer's
    judge finds "not one line"."""
    import contextlib

    import hippoloc.cli as cli
    import hippoloc.plausible as plausible

    monkeypatch.setattr(plausible, "check", lambda value, kind, field: value)
    edge = fuzzing.EdgeCase("damping_translation", "vehicle", "damping.quadratic_translation.0", 1e300, False)
    held = fuzzing.run_case(fuzzing.make_edge_case(base, tmp_path / "a", edge), timeout_s=30)
    assert held.result == "error" and "diverged" in held.detail, (held.result, held.detail)
    monkeypatch.setattr(cli, "numeric_warnings_held", contextlib.nullcontext)
    loose = fuzzing.run_case(fuzzing.make_edge_case(base, tmp_path / "b", edge), timeout_s=30)
    assert loose.result == "not one line" and "RuntimeWarning" in loose.detail, (loose.result, loose.detail)


def _alias_seeds(bases, targets):
    """The alias cases' seeds for these bases (indices of ALIAS_BASES) and targets."""
    nb = len(fuzzing.ALIAS_BASES)
    return [fuzzing.ALIAS_TARGETS.index(t) * nb + b for t in targets for b in bases]


def _alias_results(base, tmp_path, seeds):
    results = []
    for seed in seeds:
        alias = fuzzing.make_alias_case(base, tmp_path / "alias", seed)
        if alias is not None:
            out, problem = fuzzing.run_alias_case(alias, timeout_s=60)
            results.append((alias.case.mutation, problem))
    return results


# replay (a dataset, two outputs), follow (a path file naming a tank), localize (the live writer)
ALIAS_BASES_TESTED = [0, 8, 10]


def test_outputs_aliased_to_inputs_and_special_files_are_refused_or_written_in_place(base, tmp_path):
    """Issue 21's output policy as the fuzzer sees it: every output of three commands pointed at
    each of its inputs (the file, a symbolic link, a hard link, a dataset's file), at another
    output, a read-only file, a socket, a device and a FIFO."""
    results = _alias_results(base, tmp_path, _alias_seeds(ALIAS_BASES_TESTED, fuzzing.ALIAS_TARGETS))
    assert len(results) >= 20
    assert {m.split(" -> ")[1].split()[0] for m, _ in results} >= set(fuzzing.ALIAS_TARGETS) - {"device"}
    findings = [f"{m}: {p}" for m, p in results if p]
    assert not findings, "\n".join(findings)


def test_the_fuzzer_finds_outputs_replacing_inputs_when_the_policy_is_taken_out(base, tmp_path, monkeypatch):
    """Mutation test: the output policy taken out, the defects of issue 21 come back
    (`follow path.toml --out path.toml` replaced the path, also through a link, `localize
    --out DS/truth.csv` the truth, two outputs on one file, a read-only file replaced); the
    alias cases find each. Two defences are taken out: the one test of "the same file" that
    every aliasing check goes through (commandline.same_file), and main()'s pre-flight
    (check_declared_outputs, which alone refuses a read-only output)."""
    import hippoloc.cli as cli
    import hippoloc.commandline as commandline

    monkeypatch.setattr(commandline, "same_file", lambda a, b: False)
    results = _alias_results(base, tmp_path, _alias_seeds([8], ["input", "symlink", "hardlink"])
                             + _alias_seeds([0], ["dataset_file"]))
    monkeypatch.setattr(cli, "check_declared_outputs", lambda args: None)
    results += _alias_results(base, tmp_path, _alias_seeds([8], ["readonly"]) + _alias_seeds([0], ["other_output"]))
    assert len(results) == 6
    missed = [m for m, p in results if p is None]
    assert not missed, f"not found without the policy: {missed}"


def test_the_fuzzer_finds_special_files_replaced_when_their_handling_is_taken_out(base, tmp_path, monkeypatch):
    """Mutation test: outputs written through a rename whatever has their name (issue 21: as
    root `--out /dev/null` turned /dev/null into a file, a FIFO was replaced, a socket
    taken): the alias cases find each."""
    import os

    import hippoloc.atomic as atomic

    monkeypatch.setattr(atomic, "check_special_output", lambda final: None)
    targets = ["fifo", "socket"] + (["device"] if os.geteuid() == 0 else [])
    results = _alias_results(base, tmp_path, _alias_seeds([0, 8], targets))
    assert len(results) == 2 * len(targets)
    missed = [m for m, p in results if p is None]
    assert not missed, f"not found without the special-file handling: {missed}"


@pytest.mark.parametrize("seed", [0])          # idle connections; every mode: studies/fuzz.py
def test_a_flooded_live_view_leaves_the_run_as_it_was(base, tmp_path, seed):
    """Issue 21: a flood of the live view under a service's descriptor limit; the run ends
    with exit 0, a complete CSV, and no accept tracebacks. (The long run floods it in each
    of FLOOD_MODES twice: 10 of 10 ok on 2026-12-23.)"""
    for duration_s in (3, 10):      # a loaded machine's flood is slower: once more, longer
        case, mode, n, port = fuzzing.make_flood_case(base, tmp_path / "flood", seed, duration_s=duration_s)
        out = fuzzing.run_flood_case(case, mode, n, port)
        if out.result != "no flood":
            break
    assert out.result == "ok", (mode, out.result, out.detail)


def test_the_fuzzer_finds_a_flood_taking_the_runs_descriptors_when_the_bound_is_taken_out(base, tmp_path, monkeypatch):
    """Mutation test: the view's bound on connections and its small accept backlog taken out
    (the defect of issue 21: accept tracebacks, then the run's next open failed with "Too many
    open files"); the flood case finds it."""
    import hippoloc.ops.webview as webview

    monkeypatch.setattr(webview, "connection_limit", lambda most: 10 ** 6)
    monkeypatch.setattr(webview, "ACCEPT_BACKLOG", 128)
    case, mode, n, port = fuzzing.make_flood_case(base, tmp_path / "flood", 0, duration_s=3)
    out = fuzzing.run_flood_case(case, mode, n, port)
    assert out.finding, (out.result, out.detail)


def test_float_extremes_on_the_command_line(base, tmp_path):
    """A seeded eighth of the float extremes (subnormals, the largest double, -0.0) on every
    numeric option of CLI_NUMBERS; the long run (studies/fuzz.py) takes them all."""
    findings = []
    for command, flag, value in fuzzing.extreme_cases()[::8]:
        out = fuzzing.run_case(fuzzing.make_cli_case(base, tmp_path / "x", command, flag, value), timeout_s=60)
        if out.finding:
            findings.append(f"{' '.join(out.case.argv)}: {out.result} {out.detail[:300]}")
    assert not findings, "\n".join(findings)


def _without_in_range(monkeypatch):
    """Every command's check of its numbers taken out (commandline.in_range, where each
    commands module imported it)."""
    import importlib

    for name in ("commandline", "ops.commands", "acoustic.commands", "em.commands", "control.commands",
                 "localization.commands", "simulation.commands"):
        monkeypatch.setattr(importlib.import_module(f"hippoloc.{name}"), "in_range", lambda *a, **k: None)


def _widen_campaign_runs(monkeypatch):
    import dataclasses

    import hippoloc.plausible as plausible

    table = dict(plausible.TABLE)
    table["campaign_runs"] = dataclasses.replace(table["campaign_runs"], hi=1e30)
    monkeypatch.setattr(plausible, "TABLE", table)


# issue 21's command-line defects: (what re-introduces it, the command of CLI_NUMBERS, the
# option and its value, what the fuzzer must then see)
# (burst --duration/--fs 1e-320 is not here: its zero-sample burst is refused twice, by the
# range and by the count of samples; the extremes' cases keep both.)
CLI_DEFECTS = [
    (_without_in_range, "follow", "--wait", "inf", {"hang"}),
    (_without_in_range, "track", "--wait", "1e300", {"hang"}),
    (_without_in_range, "localize", "--depth", "inf", {"traceback", "not one line", "silent"}),
    (_widen_campaign_runs, "explore", "--runs", "99999999999999999999", {"hang", "traceback", "not one line"}),
]


@pytest.mark.parametrize("defect, command, flag, value, seen", CLI_DEFECTS,
                         ids=[f"{c}{f}={v}" for _, c, f, v, _ in CLI_DEFECTS])
def test_the_fuzzer_finds_each_command_line_defect_when_it_is_put_back(base, tmp_path, monkeypatch,
                                                                       defect, command, flag, value, seen):
    """Mutation test: each command-line defect of issue 21 (a traceback at 1e-320, a wait or a
    campaign without end, localize --depth inf) put back; the case the fuzzer makes from
    CLI_NUMBERS with that value is a finding of the expected kind. With the defence in place
    the same case is one error line."""
    argv = next(c for c, flags in fuzzing.CLI_NUMBERS if c[0] == command and flag in flags)
    case = fuzzing.make_cli_case(base, tmp_path / "defended", argv, flag, value)
    assert fuzzing.run_case(case, timeout_s=30).result == "error"
    defect(monkeypatch)
    # a wait without end is a hang after 2 s: the defended case ends at once
    out = fuzzing.run_case(fuzzing.make_cli_case(base, tmp_path / "defect", argv, flag, value), timeout_s=2)
    assert out.result in seen, (out.result, out.detail[:500])


def _service_findings(base, tmp_path):
    findings = []
    for seed in range(len(fuzzing.SERVICE_STRINGS) * len(fuzzing.SERVICE_OPTIONS)):
        case, value = fuzzing.make_service_case(base, tmp_path / "svc", seed)
        problem = fuzzing.judge_service(case, value, fuzzing.run_case(case, timeout_s=30))
        if problem:
            findings.append(f"{case.mutation}: {problem}")
    return findings


def test_install_service_takes_hostile_strings_as_one_argument_or_refuses_them(base, tmp_path):
    """Issue 21: a newline in --record-root became a directive of its own. Every hostile
    string (control characters, %-specifiers, quotes, shell characters, long names) in the
    record root, the output and the tank's folder: refused in one line, or one argument of
    ExecStart= in a unit with no directive a clean one lacks."""
    findings = _service_findings(base, tmp_path)
    assert not findings, "\n".join(findings)


def test_the_fuzzer_finds_a_directive_smuggled_into_the_unit_when_the_check_is_taken_out(base, tmp_path, monkeypatch):
    """Mutation test: install-service without its check of the unit's arguments; the service
    cases find the newline and carriage-return strings in each of the three places."""
    import hippoloc.ops.service as service

    monkeypatch.setattr(service, "check_unit_argument", lambda arg: None)
    findings = _service_findings(base, tmp_path)
    assert len(findings) == 6 and all("directives not of a clean unit" in f for f in findings), findings


def test_the_issues_absurd_inputs_are_each_one_error_line(base, tmp_path):
    findings = []
    for k in range(len(fuzzing.ABSURD)):
        case, said = fuzzing.make_absurd_case(base, tmp_path / "absurd", k)
        problem = fuzzing.judge_absurd(said, fuzzing.run_case(case, timeout_s=60))
        if problem:
            findings.append(f"{case.mutation}: {problem}")
    assert not findings, "\n".join(findings)


# each absurd case's defence, put back as it was before issue 21: (module, function, the check's
# text, what it becomes)
ABSURD_DEFECTS = {
    "CSV number with an underscore": ("hippoloc.csvio", "read_numeric_csv", 'if "_" in text:', "if False:"),
    "trajectory above the water": ("hippoloc.control.trajectories", "load_trajectory_csv", "if vals[3] < 0:", "if False:"),
    "plane 100 m deep in a 1.2 m tank": ("hippoloc.dataset", "_estimation_section",
                                         "if plane is not None and not 0.0 <= plane <= depth:", "if False:"),
    "cu8 start_s of 1e300": ("hippoloc.dataset", "_start_s", "if not abs(start) <= 1e6:", "if False:"),
    "float WAV with a NaN sample": ("hippoloc.acoustic.audio", "AudioRecording.iter_blocks",
                                    "elif not np.isfinite(x).all():", "elif False:"),
    "scenario with no plumes": ("hippoloc.explore.scenario", "_plumes",
                                "if isinstance(raw, list) and not raw and not empty_ok:", "if False:"),
    "a 200 kB mission value": ("hippoloc.cli", "one_line", "if len(message) <= ERROR_MAX_CHARS:", "if True:"),
    "--start-near nan nan": ("hippoloc.commandline", "check_start_near",
                             "if not all(math.isfinite(v) for v in near) or not", "if False and not"),
    "track --localization noise:1e6": ("hippoloc.control.closed_loop", "Sensing.parse",
                                       "if not np.isfinite(sigma) or sigma <= 0 or sigma > 10:", "if False:"),
}


@pytest.mark.parametrize("k", range(len(fuzzing.ABSURD)), ids=[a[0] for a in fuzzing.ABSURD])
def test_the_fuzzer_finds_each_absurd_input_defect_when_it_is_put_back(base, tmp_path, monkeypatch, k):
    """Mutation test: each absurd input of issue 21 with its defence put back (the check's
    condition made false in the function's source); the absurd case is then a finding."""
    name = fuzzing.ABSURD[k][0]
    fuzzing.put_back(monkeypatch, *ABSURD_DEFECTS[name])
    case, said = fuzzing.make_absurd_case(base, tmp_path / "absurd", k)
    out = fuzzing.run_case(case, timeout_s=10)
    assert fuzzing.judge_absurd(said, out) is not None, (name, out.result, out.detail[:300])


# -- issue 32's classes: each seeded round finds nothing, each mutation test finds its defect ------
def test_fake_inputs_datasets_are_not_outputs(base, tmp_path):
    for seed in (0, 1):                           # --fake-sdr, --fake-mic
        out = fuzzing.run_case(fuzzing.make_fake_alias_case(base, tmp_path / "c", seed))
        assert out.result == "error" and "a file of the --fake" in out.detail, (seed, out.result, out.detail)


def test_the_fuzzer_finds_a_fake_inputs_dataset_replaced_when_the_check_is_taken_out(base, tmp_path, monkeypatch):
    import hippoloc.localization.commands as commands

    monkeypatch.setattr(commands, "check_fake_inputs", lambda args: None)
    out = fuzzing.run_case(fuzzing.make_fake_alias_case(base, tmp_path / "c", 0))
    assert out.finding and out.result == "touched", (out.result, out.detail)


def test_legal_long_output_names_are_written(base, tmp_path):
    for seed in (0, 34, 42):                      # 200, 250 and 255 bytes
        out = fuzzing.run_case(fuzzing.make_long_name_case(base, tmp_path / "c", seed))
        assert fuzzing.judge_long_name(out) is None, (seed, out.result, out.detail)


def test_the_fuzzer_finds_long_names_failing_when_the_temporarys_cut_is_taken_out(base, tmp_path, monkeypatch):
    import hippoloc.atomic as atomic

    monkeypatch.setattr(atomic, "_temporary_prefix", lambda final: f".{final.name}.")
    out = fuzzing.run_case(fuzzing.make_long_name_case(base, tmp_path / "c", 34))
    assert fuzzing.judge_long_name(out) is not None, (out.result, out.detail)


@pytest.mark.parametrize("k", range(len(fuzzing.ABSENT_EXTRAS)))
def test_an_absent_extra_is_one_line_naming_it(base, tmp_path, k):
    case, modules, extra = fuzzing.make_absent_extra_case(base, tmp_path / "c", k)
    out, problem = fuzzing.run_absent_extra_case(case, modules, extra)
    assert problem is None, problem


@pytest.mark.parametrize("k", [0, 1])             # python-can, dask (pymavlink's driver says it itself)
def test_the_fuzzer_finds_an_absent_extras_traceback_when_the_mapping_is_taken_out(base, tmp_path, monkeypatch, k):
    import hippoloc.cli as cli

    monkeypatch.setattr(cli, "EXTRAS", {})
    case, modules, extra = fuzzing.make_absent_extra_case(base, tmp_path / "c", k)
    out, problem = fuzzing.run_absent_extra_case(case, modules, extra)
    assert problem is not None and out.result == "traceback", (out.result, problem)


@pytest.mark.parametrize("seed", [0, 3])          # hippoloc.cli itself; a command's module
def test_ctrl_c_while_importing_is_one_line(seed):
    where, problem = fuzzing.run_import_signal_case(seed)
    assert problem is None, (where, problem)


def test_the_fuzzer_finds_the_import_traceback_with_the_old_entry():
    """The defect: the `hippoloc` script running hippoloc.cli:main, which imports its modules
    before any guard (the entry before hippoloc/launch.py)."""
    where, problem = fuzzing.run_import_signal_case(1, entry="cli")
    assert problem is not None and "KeyboardInterrupt" in problem, (where, problem)


def test_acknowledgements_from_strangers_are_not_the_autopilots():
    pytest.importorskip("pymavlink")
    for seed in (2, 3):
        assert fuzzing.run_stranger_ack_case(seed) is None, seed


def test_the_fuzzer_finds_a_strangers_acknowledgement_taken_when_the_filter_is_taken_out(monkeypatch):
    pytest.importorskip("pymavlink")
    fuzzing.put_back(monkeypatch, "hippoloc.drivers.mavlink_link", "MavlinkLink._read",
                     'if kind in AUTOPILOT_STATE and not self._from_autopilot(msg):',
                     'if kind in AUTOPILOT_STATE - {"COMMAND_ACK"} and not self._from_autopilot(msg):')
    found = [fuzzing.run_stranger_ack_case(seed) for seed in (2, 3)]
    assert all(found), found


def test_two_campaigns_into_one_folder(base, tmp_path):
    assert fuzzing.run_concurrent_campaigns_case(base / "files" / "scenario.toml", tmp_path / "c", 0) is None


def test_the_fuzzer_finds_runs_recorded_twice_when_the_lock_is_taken_out(base, tmp_path, monkeypatch):
    import contextlib

    import hippoloc.ops.writer_lock as writer_lock

    monkeypatch.setattr(writer_lock, "one_writer", lambda folder, what: contextlib.nullcontext())
    problem = fuzzing.run_concurrent_campaigns_case(base / "files" / "scenario.toml", tmp_path / "c", 0)
    assert problem is not None and ("runs.jsonl holds seeds" in problem or "at once" in problem), problem
